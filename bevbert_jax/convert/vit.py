"""PyTorch image-encoder state dicts -> :class:`bevbert_jax.models.vit.ViT` params.

Sources: OpenAI's CLIP (``ViT-B-16.pt``, keys under ``visual.``), open_clip's (the same names,
under ``visual.`` in a full model), and timm's ``vit_base_patch16_224`` (``patch_embed.proj``,
``blocks.{i}``, ``norm``, ``head``). Every tensor of the encoder is used exactly once; anything
missing, left over or of the wrong shape is a :class:`DataError` naming it.
"""

from __future__ import annotations

import re
from collections.abc import Mapping

import numpy as np

from bevbert_jax.errors import DataError
from bevbert_jax.models.vit import ViTConfig

_CLIP_BLOCK = {
    "ln_1.weight": ("ln1", "scale"),
    "ln_1.bias": ("ln1", "bias"),
    "attn.in_proj_weight": ("qkv", "kernel"),
    "attn.in_proj_bias": ("qkv", "bias"),
    "attn.out_proj.weight": ("out", "kernel"),
    "attn.out_proj.bias": ("out", "bias"),
    "ln_2.weight": ("ln2", "scale"),
    "ln_2.bias": ("ln2", "bias"),
    "mlp.c_fc.weight": ("fc1", "kernel"),
    "mlp.c_fc.bias": ("fc1", "bias"),
    "mlp.c_proj.weight": ("fc2", "kernel"),
    "mlp.c_proj.bias": ("fc2", "bias"),
}
_TIMM_BLOCK = {
    "norm1.weight": ("ln1", "scale"),
    "norm1.bias": ("ln1", "bias"),
    "attn.qkv.weight": ("qkv", "kernel"),
    "attn.qkv.bias": ("qkv", "bias"),
    "attn.proj.weight": ("out", "kernel"),
    "attn.proj.bias": ("out", "bias"),
    "norm2.weight": ("ln2", "scale"),
    "norm2.bias": ("ln2", "bias"),
    "mlp.fc1.weight": ("fc1", "kernel"),
    "mlp.fc1.bias": ("fc1", "bias"),
    "mlp.fc2.weight": ("fc2", "kernel"),
    "mlp.fc2.bias": ("fc2", "bias"),
}
_CLIP_TOP = {
    "conv1.weight": ("patch_embed", "kernel"),
    "class_embedding": ("cls",),
    "positional_embedding": ("pos",),
    "ln_pre.weight": ("ln_pre", "scale"),
    "ln_pre.bias": ("ln_pre", "bias"),
    "ln_post.weight": ("ln_final", "scale"),
    "ln_post.bias": ("ln_final", "bias"),
    "proj": ("proj",),
}
_TIMM_TOP = {
    "patch_embed.proj.weight": ("patch_embed", "kernel"),
    "patch_embed.proj.bias": ("patch_embed", "bias"),
    "cls_token": ("cls",),
    "pos_embed": ("pos",),
    "norm.weight": ("ln_final", "scale"),
    "norm.bias": ("ln_final", "bias"),
    "head.weight": ("head", "kernel"),
    "head.bias": ("head", "bias"),
}


def _encoder_keys(state: Mapping[str, np.ndarray], family: str, where: str) -> dict:
    """The image encoder's tensors, prefixes (``visual.``, ``module.``) removed."""
    if family == "clip":
        state = {k.removeprefix("module."): v for k, v in state.items()}
        visual = {k[len("visual.") :]: v for k, v in state.items() if k.startswith("visual.")}
        out = visual or dict(state)  # a full CLIP model, or its image encoder alone
        if "conv1.weight" not in out:
            raise DataError(
                f"{where}: no CLIP image encoder here (no visual.conv1.weight / conv1.weight); "
                "give OpenAI's ViT-B-16.pt or an open_clip ViT-B-16 state dict"
            )
        return out
    out = {k.removeprefix("module.").removeprefix("model."): v for k, v in state.items()}
    if "patch_embed.proj.weight" not in out:
        raise DataError(
            f"{where}: no timm ViT here (no patch_embed.proj.weight); give the state dict of "
            "timm.create_model('vit_base_patch16_224')"
        )
    return out


def _to_flax(ours: tuple, v: np.ndarray) -> np.ndarray:
    if ours[-1] == "kernel" and ours[0] == "patch_embed":
        return v.transpose(2, 3, 1, 0)  # [D, C, P, P] -> [P, P, C, D]
    if ours[-1] == "kernel":
        return v.T  # torch Linear [out, in] -> [in, out]
    if ours[0] in ("cls", "pos"):
        return v.reshape(v.shape[-2:]) if ours[0] == "pos" else v.reshape(-1)
    return v


def from_torch(
    state: Mapping[str, np.ndarray], cfg: ViTConfig, shapes: Mapping, where: str = "state dict"
) -> dict:
    """Params for ``ViT(cfg)`` from a torch state dict.

    Args:
      state: ``{name: array}`` (:func:`bevbert_jax.convert.torch_io.load_torch_file`).
      cfg: the encoder's config (its family picks the key names).
      shapes: the params' shapes, ``jax.eval_shape(ViT(cfg).init, ...)["params"]``.
      where: the file, for messages.
    """
    enc = _encoder_keys(state, cfg.family, where)
    top, block = (_CLIP_TOP, _CLIP_BLOCK) if cfg.family == "clip" else (_TIMM_TOP, _TIMM_BLOCK)
    prefix = "transformer.resblocks." if cfg.family == "clip" else "blocks."
    table: dict[str, tuple] = {k: v for k, v in top.items()}
    for i in range(cfg.layers):
        for k, v in block.items():
            table[f"{prefix}{i}.{k}"] = (f"block_{i}", *v)
    extra = sorted(set(enc) - set(table))
    layers_there = {
        int(m.group(1)) for k in enc if (m := re.match(re.escape(prefix) + r"(\d+)\.", k))
    }
    if extra:
        raise DataError(
            f"{where}: {len(extra)} tensors this {cfg.family} ViT does not have, e.g. "
            f"{', '.join(extra[:4])} (the file has {len(layers_there)} blocks, the config "
            f"{cfg.layers}); is it the encoder the command names?"
        )
    params: dict = {}
    for torch_name, ours in table.items():
        node = shapes
        for part in ours:
            if not isinstance(node, Mapping) or part not in node:
                node = None
                break
            node = node[part]
        if node is None:
            continue  # not in this config (e.g. no head)
        if torch_name not in enc:
            raise DataError(f"{where}: {torch_name} is missing (needed for {'/'.join(ours)})")
        v = _to_flax(ours, np.asarray(enc[torch_name], np.float32))
        if tuple(v.shape) != tuple(node.shape):
            raise DataError(
                f"{where}: {torch_name} has shape {tuple(enc[torch_name].shape)}, which gives "
                f"{tuple(v.shape)} for {'/'.join(ours)}; the config wants {tuple(node.shape)}"
            )
        d = params
        for part in ours[:-1]:
            d = d.setdefault(part, {})
        d[ours[-1]] = v
    want = {"/".join(str(getattr(k, "key", k)) for k in p) for p, _ in _leaves(shapes)}
    got = {"/".join(p) for p, _ in _leaves(params)}
    if want - got:
        raise DataError(f"{where}: no tensor for {', '.join(sorted(want - got)[:4])}")
    return params


def _leaves(tree, prefix=()):
    for k, v in tree.items():
        if isinstance(v, Mapping):
            yield from _leaves(v, (*prefix, k))
        else:
            yield (*prefix, k), v
