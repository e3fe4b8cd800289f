"""Image encoders for making features: the ViT-B/16 of OpenAI's CLIP and of timm's ImageNet
``vit_base_patch16_224`` (Flax linen, pre-LN blocks).

One module, two families (:class:`ViTConfig`): CLIP has a bias-free patch convolution, a
LayerNorm before the blocks (``ln_pre``), QuickGELU (OpenAI's weights) and ``ln_post`` + a
projection on the class token; timm's has a biased patch convolution, exact GELU, a final norm
on every token and a 1000-way head. Outputs (:meth:`ViT.__call__`):

- ``patch_tokens`` [N, 196, D]: CLIP's are the blocks' output before ``ln_post`` (what the
  authors' ``grid_mp3d_clip.py`` hooks), timm's are after the final norm;
- ``embed``: CLIP's image embedding [N, 512] (``ln_post`` of the class token, projected), timm's
  normed class token [N, 768];
- ``logits`` [N, 1000]: timm's head (absent for CLIP).

Inputs are normalised images [N, 224, 224, 3] (:func:`bevbert_jax.features.encode.preprocess`).
"""

from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp

from bevbert_jax.models import ops
from bevbert_jax.models.layers import Dtype, layer_norm


@dataclasses.dataclass(frozen=True)
class ViTConfig:
    family: str  # "clip" or "timm"
    image: int = 224
    patch: int = 16
    width: int = 768
    layers: int = 12
    heads: int = 12
    mlp: int = 3072
    act: str = "quick_gelu"  # or "gelu" (exact)
    ln_eps: float = 1e-5
    proj_dim: int = 512  # CLIP's embedding size (0: none)
    num_classes: int = 0  # timm's head (0: none)
    # preprocessing: resize the short side (bicubic), centre-crop ``image``, normalise
    resize: int = 224
    mean: tuple[float, float, float] = (0.48145466, 0.4578275, 0.40821073)
    std: tuple[float, float, float] = (0.26862954, 0.26130258, 0.27577711)

    @property
    def grid(self) -> int:
        return self.image // self.patch


CLIP_B16 = ViTConfig("clip")  # OpenAI ViT-B-16.pt
OPEN_CLIP_B16 = dataclasses.replace(CLIP_B16, act="gelu")  # open_clip's ViT-B-16 (not -quickgelu)
IMAGENET_B16 = ViTConfig(  # timm vit_base_patch16_224 (its pretrained config: crop 0.9)
    "timm",
    act="gelu",
    ln_eps=1e-6,
    proj_dim=0,
    num_classes=1000,
    resize=248,
    mean=(0.5, 0.5, 0.5),
    std=(0.5, 0.5, 0.5),
)
ENCODERS = {
    "clip-vit-b16": CLIP_B16,
    "open-clip-vit-b16": OPEN_CLIP_B16,
    "imagenet-vit-b16": IMAGENET_B16,
}


def _act(name: str):
    if name == "quick_gelu":
        return lambda x: x * jax.nn.sigmoid(1.702 * x)
    if name == "gelu":
        return lambda x: jax.nn.gelu(x, approximate=False)
    raise ValueError(f"unknown ViT activation {name!r}; use quick_gelu or gelu")


class Block(nn.Module):
    """Pre-LN block: ``x + Attn(LN1 x)``, then ``x + MLP(LN2 x)``; one fused ``qkv`` projection."""

    cfg: ViTConfig
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        c = self.cfg
        dense = lambda n, name: nn.Dense(n, dtype=self.dtype, param_dtype=jnp.float32, name=name)  # noqa: E731
        h = layer_norm(c.ln_eps, self.dtype, "ln1")(x)
        q, k, v = jnp.split(dense(3 * c.width, "qkv")(h), 3, axis=-1)
        a = ops.attention(q, k, v, None, c.heads, 0.0, True, self, fused=True)
        x = x + dense(c.width, "out")(a)
        h = layer_norm(c.ln_eps, self.dtype, "ln2")(x)
        return x + dense(c.width, "fc2")(_act(c.act)(dense(c.mlp, "fc1")(h)))


class ViT(nn.Module):
    """Params: ``patch_embed`` (conv, HWIO), ``cls`` [D], ``pos`` [1 + G^2, D], ``ln_pre``
    (CLIP), ``block_{i}``, ``ln_final`` (CLIP's ``ln_post``, timm's ``norm``), ``proj`` [D, P]
    (CLIP), ``head`` (timm)."""

    cfg: ViTConfig
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, images: jax.Array) -> dict[str, jax.Array]:
        c = self.cfg
        n = images.shape[0]
        x = nn.Conv(
            c.width,
            (c.patch, c.patch),
            strides=(c.patch, c.patch),
            padding="VALID",
            use_bias=c.family == "timm",
            dtype=self.dtype,
            param_dtype=jnp.float32,
            name="patch_embed",
        )(images.astype(self.dtype))
        x = x.reshape(n, -1, c.width)  # row-major patches: index = grid * row + col
        init = nn.initializers.normal(0.02)
        cls = self.param("cls", init, (c.width,), jnp.float32)
        pos = self.param("pos", init, (1 + c.grid**2, c.width), jnp.float32)
        x = jnp.concatenate([jnp.broadcast_to(cls, (n, 1, c.width)).astype(x.dtype), x], 1)
        x = x + pos.astype(x.dtype)
        if c.family == "clip":
            x = layer_norm(c.ln_eps, self.dtype, "ln_pre")(x)
        for i in range(c.layers):
            x = Block(c, self.dtype, name=f"block_{i}")(x)
        ln = layer_norm(c.ln_eps, self.dtype, "ln_final")
        if c.family == "clip":
            out = {"patch_tokens": x[:, 1:], "embed": ln(x[:, 0])}
            if c.proj_dim:
                proj = self.param("proj", init, (c.width, c.proj_dim), jnp.float32)
                out["embed"] = out["embed"] @ proj.astype(x.dtype)
            return out
        x = ln(x)
        out = {"patch_tokens": x[:, 1:], "embed": x[:, 0]}
        if c.num_classes:
            out["logits"] = nn.Dense(
                c.num_classes, dtype=self.dtype, param_dtype=jnp.float32, name="head"
            )(x[:, 0])
        return out
