"""The panorama encoder: view (and object) tokens of every walked step -> contextual tokens.

Each token = LN(LN(W_img f) + LN(W_loc [angle ; box]) + E_nav[type] + E_type[1]) (dropout),
then ``num_layers`` pre-LN transformer layers per panorama and a final LayerNorm (the
reference's ImageEmbeddings + pano_encoder). Views use the box feature [1, 1, 1]; REVERIE objects
are appended after the views of the same step with navigation type 2 and their box feature.
Node features are built from these tokens (:func:`gather_nodes`).
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from bevbert_jax.models.layers import (
    Dropout,
    Dtype,
    EmbedLN,
    PreLNLayer,
    key_bias,
    layer_norm,
    maybe_remat,
)
from bevbert_jax.models.text import embed

NAV_OTHER, NAV_CANDIDATE, NAV_OBJECT = 0, 1, 2


class PanoEncoder(nn.Module):
    """Contextual panorama tokens. Params: ``img_embed`` (dense, ln), ``obj_embed`` (only when
    objects have their own projection), ``loc_embed``, ``nav_type_embeddings`` [3, D], ``ln``,
    ``layer_{i}`` (pre-LN), ``final_ln``."""

    hidden: int
    num_heads: int
    intermediate: int
    num_layers: int
    obj_separate_linear: bool = False  # objects use their own projection (obj dim != view dim)
    use_objects: bool = False
    dropout: float = 0.1
    eps: float = 1e-12
    dtype: Dtype = jnp.float32
    remat: bool = False

    def setup(self):
        self.img_embed = EmbedLN(self.hidden, self.eps, self.dtype)
        if self.use_objects and self.obj_separate_linear:
            self.obj_embed = EmbedLN(self.hidden, self.eps, self.dtype)
        self.loc_embed = EmbedLN(self.hidden, self.eps, self.dtype)
        self.nav_type_embeddings = embed(3, self.hidden, self.dtype, "nav_type_embeddings")
        self.ln = layer_norm(self.eps, self.dtype, "ln")
        self.drop = Dropout(self.dropout)
        layer = maybe_remat(PreLNLayer, self.remat, 3)
        self.layers = [
            layer(
                self.hidden,
                self.num_heads,
                self.intermediate,
                self.dropout,
                dtype=self.dtype,
                name=f"layer_{i}",
            )
            for i in range(self.num_layers)
        ]
        self.final_ln = layer_norm(self.eps, self.dtype, "final_ln")

    def __call__(
        self,
        view_feats: jax.Array,
        view_angles: jax.Array,
        nav_types: jax.Array,
        view_mask: jax.Array,
        type_embed: jax.Array,
        obj_feats: jax.Array | None = None,
        obj_angles: jax.Array | None = None,
        obj_boxes: jax.Array | None = None,
        obj_mask: jax.Array | None = None,
        deterministic: bool = True,
    ):
        """Encodes every step's panorama.

        Args:
          view_feats: [B, T, V, F] view features.
          view_angles: [B, T, V, A] view angle features.
          nav_types: [B, T, V] int32, 0 other view, 1 navigable candidate.
          view_mask: [B, T, V] bool.
          type_embed: [D] the token-type embedding added to every token (type 1).
          obj_feats, obj_angles, obj_boxes, obj_mask: [B, T, O, ...] REVERIE objects or None.
          deterministic: no dropout.

        Returns:
          (tokens [B, T, V + O, D], mask [B, T, V + O]).
        """
        b, t, v = view_mask.shape
        img = self.img_embed(view_feats)  # [B, T, V, D]
        box = jnp.ones(view_angles.shape[:-1] + (3,), view_angles.dtype)
        loc = jnp.concatenate([view_angles, box], -1)
        types = nav_types
        mask = view_mask
        if self.use_objects and obj_feats is not None:
            obj_proj = self.obj_embed if self.obj_separate_linear else self.img_embed
            img = jnp.concatenate([img, obj_proj(obj_feats)], axis=2)
            loc = jnp.concatenate([loc, jnp.concatenate([obj_angles, obj_boxes], -1)], axis=2)
            types = jnp.concatenate([types, jnp.full(obj_mask.shape, NAV_OBJECT, jnp.int32)], 2)
            mask = jnp.concatenate([mask, obj_mask], axis=2)
        x = img + self.loc_embed(loc) + self.nav_type_embeddings(types) + type_embed
        x = self.drop(self.ln(x), deterministic=deterministic)  # [B, T, V + O, D]
        n_tok = x.shape[2]
        x = x.reshape(b * t, n_tok, self.hidden)
        bias = key_bias(mask.reshape(b * t, n_tok))  # [B*T, 1, 1, V + O]
        for layer in self.layers:
            x = layer(x, bias, deterministic)
        if self.num_layers:
            x = self.final_ln(x)
        return x.reshape(b, t, n_tok, self.hidden), mask


def gather_nodes(tokens: jax.Array, node_view_idx: jax.Array, node_view_w: jax.Array) -> jax.Array:
    """Node features as weighted sums of contextual pano tokens.

    Args:
      tokens: [B, T, V + O, D] from :class:`PanoEncoder`.
      node_view_idx: [B, N, K] int32 indices into the flattened T * (V + O) tokens.
      node_view_w: [B, N, K] float32 weights (0 for unused slots; all 0 for the stop node).

    Returns:
      [B, N, D] node features (zero for the stop node and padding).
    """
    b, t, v, d = tokens.shape
    flat = tokens.reshape(b, t * v, d)
    n, k = node_view_idx.shape[1:]
    picked = jnp.take_along_axis(flat, node_view_idx.reshape(b, n * k, 1), axis=1)
    picked = picked.reshape(b, n, k, d)  # [B, N, K, D]
    return jnp.einsum("bnk,bnkd->bnd", node_view_w.astype(tokens.dtype), picked)
