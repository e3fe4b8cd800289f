"""The name table between our Flax parameters and the reference's PyTorch state-dict names.

Canonical PyTorch names are those of the authors' ``GlocalTextPathNavCMT`` / the encoder part of
``GlocalTextPathCMTPreTraining`` without the ``bert.`` / ``vln_bert.`` prefix, e.g.
``lang_encoder.layer.3.attention.self.query.weight`` or ``global_encoder.encoder.x_layers.0.
visual_attention.att.key.bias``; heads keep their reference names (``global_sap_head.net.0``,
``local_sem_head`` = our MSI head, ``obj_classifier`` = our MRC head, ``mlm_head.predictions``).

Each of our modules maps to one PyTorch module prefix and a kind:

- ``dense``: ``kernel [in, out]`` <-> ``weight [out, in]`` (transposed), ``bias``;
- ``ln``: ``scale`` <-> ``weight``, ``bias``;
- ``embed``: ``embedding`` <-> ``weight``;
- ``inproj_q|k|v``: a slice of ``nn.MultiheadAttention``'s packed ``in_proj_weight`` /
  ``in_proj_bias`` (rows ``[0, D)``, ``[D, 2D)``, ``[2D, 3D)``);
- ``param``: a bare parameter (the MLM output bias).
"""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class Entry:
    """One of our parameter leaves and where it lives in a PyTorch state dict."""

    path: tuple[str, ...]  # our flat param path
    torch_name: str  # canonical PyTorch name
    kind: str  # dense_w | bias | ln_w | embed | inproj_w | inproj_b | param
    part: int = -1  # q/k/v slice index for inproj kinds


def _attn(t: dict, ours: tuple, torch: str, inner: str) -> None:
    for n in ("query", "key", "value"):
        t[ours + (n,)] = (f"{torch}.{inner}.{n}", "dense")
    t[ours + ("out",)] = (f"{torch}.output.dense", "dense")
    t[ours + ("ln",)] = (f"{torch}.output.LayerNorm", "ln")


def _ffn(t: dict, ours: tuple, inter: str, out: str) -> None:
    t[ours + ("inter",)] = (f"{inter}.dense", "dense")
    t[ours + ("out",)] = (f"{out}.dense", "dense")
    t[ours + ("ln",)] = (f"{out}.LayerNorm", "ln")


def _cross_layer(t: dict, ours: tuple, torch: str) -> None:
    _attn(t, ours + ("cross",), f"{torch}.visual_attention", "att")
    _attn(t, ours + ("visn_attn",), f"{torch}.visn_self_att", "self")
    _ffn(t, ours + ("visn_ffn",), f"{torch}.visn_inter", f"{torch}.visn_output")
    _attn(t, ours + ("lang_attn",), f"{torch}.lang_self_att", "self")
    _ffn(t, ours + ("lang_ffn",), f"{torch}.lang_inter", f"{torch}.lang_output")


def _head(t: dict, ours: str, torch: str) -> None:
    t[(ours, "dense")] = (f"{torch}.net.0", "dense")
    t[(ours, "ln")] = (f"{torch}.net.2", "ln")
    t[(ours, "out")] = (f"{torch}.net.3", "dense")


def module_table(max_layers: int = 16) -> dict[tuple, tuple[str, str]]:
    """Our module path -> (PyTorch module prefix, kind), for up to ``max_layers`` per stack."""
    t: dict[tuple, tuple[str, str]] = {}
    e = ("text", "embeddings")
    t[e + ("word_embeddings",)] = ("embeddings.word_embeddings", "embed")
    t[e + ("position_embeddings",)] = ("embeddings.position_embeddings", "embed")
    t[e + ("token_type_embeddings",)] = ("embeddings.token_type_embeddings", "embed")
    t[e + ("ln",)] = ("embeddings.LayerNorm", "ln")
    for i in range(max_layers):
        o, p = ("text", f"layer_{i}"), f"lang_encoder.layer.{i}"
        _attn(t, o + ("attn",), f"{p}.attention", "self")
        _ffn(t, o + ("ffn",), f"{p}.intermediate", f"{p}.output")
    t[("pano", "img_embed", "dense")] = ("img_embeddings.img_linear", "dense")
    t[("pano", "img_embed", "ln")] = ("img_embeddings.img_layer_norm", "ln")
    t[("pano", "obj_embed", "dense")] = ("img_embeddings.obj_linear", "dense")
    t[("pano", "obj_embed", "ln")] = ("img_embeddings.obj_layer_norm", "ln")
    t[("pano", "loc_embed", "dense")] = ("img_embeddings.loc_linear", "dense")
    t[("pano", "loc_embed", "ln")] = ("img_embeddings.loc_layer_norm", "ln")
    t[("pano", "nav_type_embeddings")] = ("img_embeddings.nav_type_embedding", "embed")
    t[("pano", "ln")] = ("img_embeddings.layer_norm", "ln")
    t[("pano", "final_ln")] = ("img_embeddings.pano_encoder.norm", "ln")
    for i in range(max_layers):
        o, p = ("pano", f"layer_{i}"), f"img_embeddings.pano_encoder.layers.{i}"
        for k, n in enumerate(("query", "key", "value")):
            t[o + (n,)] = (f"{p}.self_attn", f"inproj{k}")
        t[o + ("out",)] = (f"{p}.self_attn.out_proj", "dense")
        t[o + ("ln1",)] = (f"{p}.norm1", "ln")
        t[o + ("ln2",)] = (f"{p}.norm2", "ln")
        t[o + ("inter",)] = (f"{p}.linear1", "dense")
        t[o + ("ffn_out",)] = (f"{p}.linear2", "dense")
    t[("topo", "pos_embed", "dense")] = ("global_encoder.gmap_pos_embeddings.0", "dense")
    t[("topo", "pos_embed", "ln")] = ("global_encoder.gmap_pos_embeddings.1", "ln")
    t[("topo", "step_embeddings")] = ("global_encoder.gmap_step_embeddings", "embed")
    t[("topo", "gasa")] = ("global_encoder.sprel_linear", "dense")
    t[("metric", "fts_embed", "dense")] = ("local_encoder.bev_fts_embeddings.0", "dense")
    t[("metric", "fts_embed", "ln")] = ("local_encoder.bev_fts_embeddings.1", "ln")
    t[("metric", "pos_embed", "dense")] = ("local_encoder.bev_pos_embeddings.0", "dense")
    t[("metric", "pos_embed", "ln")] = ("local_encoder.bev_pos_embeddings.1", "ln")
    t[("metric", "nav_embeddings")] = ("local_encoder.nav_type_embedding", "embed")
    for i in range(max_layers):
        _cross_layer(t, ("topo", f"layer_{i}"), f"global_encoder.encoder.x_layers.{i}")
        _cross_layer(t, ("metric", f"layer_{i}"), f"local_encoder.encoder.x_layers.{i}")
    _head(t, "global_sap", "global_sap_head")
    _head(t, "local_sap", "local_sap_head")
    _head(t, "sap_fuse", "sap_fuse_linear")
    _head(t, "og_head", "og_head")
    _head(t, "msi_head", "local_sem_head")
    _head(t, "mrc_head", "obj_classifier")
    t[("mlm_head", "transform")] = ("mlm_head.predictions.transform.dense", "dense")
    t[("mlm_head", "ln")] = ("mlm_head.predictions.transform.LayerNorm", "ln")
    t[("mlm_head",)] = ("mlm_head.predictions", "param")
    return t


TIED_DECODER = "mlm_head.predictions.decoder.weight"  # = word embeddings (tied, not a param)
HEAD_PREFIXES = (
    "global_sap_head.",
    "local_sap_head.",
    "sap_fuse_linear.",
    "og_head.",
    "local_sem_head.",
    "obj_classifier.",
    "mlm_head.",
)


def entries(flat_params: dict[tuple, object]) -> list[Entry]:
    """The table entry of each of our flat parameter paths (raises KeyError if unmapped)."""
    table = module_table()
    out = []
    for path in flat_params:
        mod, leaf = path[:-1], path[-1]
        if mod not in table:
            raise KeyError(
                f"parameter {'/'.join(path)} has no PyTorch name (update convert/mapping.py)"
            )
        prefix, kind = table[mod]
        if kind == "dense":
            out.append(
                Entry(
                    path,
                    f"{prefix}.weight" if leaf == "kernel" else f"{prefix}.bias",
                    "dense_w" if leaf == "kernel" else "bias",
                )
            )
        elif kind == "ln":
            out.append(
                Entry(
                    path,
                    f"{prefix}.weight" if leaf == "scale" else f"{prefix}.bias",
                    "ln_w" if leaf == "scale" else "bias",
                )
            )
        elif kind == "embed":
            out.append(Entry(path, f"{prefix}.weight", "embed"))
        elif kind.startswith("inproj"):
            part = int(kind[-1])
            if leaf == "kernel":
                out.append(Entry(path, f"{prefix}.in_proj_weight", "inproj_w", part))
            else:
                out.append(Entry(path, f"{prefix}.in_proj_bias", "inproj_b", part))
        elif kind == "param":
            out.append(Entry(path, f"{prefix}.{leaf}", "param"))
        else:  # pragma: no cover - table kinds are fixed above
            raise AssertionError(kind)
    return out


def to_ours(entry: Entry, value: np.ndarray, hidden: int) -> np.ndarray:
    """A PyTorch tensor (numpy) -> our leaf for ``entry``."""
    v = np.asarray(value)
    if entry.kind == "dense_w":
        return v.T
    if entry.kind == "inproj_w":
        return v[entry.part * hidden : (entry.part + 1) * hidden].T
    if entry.kind == "inproj_b":
        return v[entry.part * hidden : (entry.part + 1) * hidden]
    return v


def torch_shape(entry: Entry, ours_shape: tuple[int, ...], hidden: int) -> tuple[int, ...]:
    """The PyTorch tensor shape that maps onto a leaf of ``ours_shape``."""
    if entry.kind == "dense_w":
        return tuple(reversed(ours_shape))
    if entry.kind == "inproj_w":
        return (3 * hidden, ours_shape[0])
    if entry.kind == "inproj_b":
        return (3 * hidden,)
    return tuple(ours_shape)


MSI_OUT = (("msi_head", "out", "kernel"), ("msi_head", "out", "bias"))


def permute_msi_rows(flat: dict[tuple, np.ndarray], to_ours: bool) -> None:
    """Permutes the MSI head's output rows between the authors' label order and ours (in place).

    Theirs: row ``j`` = mpcat40 class ``j`` for ``j`` >= 1 and misc (40) for ``j = 0``. Ours:
    row ``l`` = class ``l + 1`` (misc last). So ``ours[l] = theirs[(l + 1) % C]`` and back.
    """
    for path in MSI_OUT:
        if path not in flat:
            continue
        c = flat[path].shape[-1]
        shift = 1 if to_ours else -1
        flat[path] = np.ascontiguousarray(flat[path][..., (np.arange(c) + shift) % c])
