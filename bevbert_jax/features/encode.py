"""The image encoders as the feature scripts use them: weights from the files users have, the
originals' preprocessing, and one jitted function from images to features.

Weights: OpenAI's ``ViT-B-16.pt`` (TorchScript), open_clip / timm ``.pt``/``.pth``/``.bin``
state dicts and ``.safetensors`` (these need torch / safetensors), or an ``.npz`` of the same
names (no torch needed). Sizes (width, blocks, MLP, patch, image, projection, classes) are read
from the weights; the encoder name fixes the family, activation and preprocessing
(:data:`bevbert_jax.models.vit.ENCODERS`).
"""

from __future__ import annotations

import dataclasses
import os
import re
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from bevbert_jax.convert import vit as convert_vit
from bevbert_jax.errors import DataError
from bevbert_jax.models import vit


def load_state(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """``{name: array}`` from an ``.npz``, ``.safetensors`` or PyTorch file."""
    p = Path(path)
    if not p.is_file():
        raise DataError(f"{p}: encoder weights not found; give the path of the weights file")
    if p.suffix == ".npz":
        try:
            with np.load(p) as z:
                return {k: z[k] for k in z.files}
        except (OSError, ValueError) as e:
            raise DataError(f"{p} is not a readable .npz ({e})") from None
    if p.suffix == ".safetensors":
        try:
            from safetensors.numpy import load_file
        except ImportError:
            raise DataError(f"{p}: reading .safetensors needs pip install safetensors") from None
        return load_file(str(p))
    from bevbert_jax.convert import torch_io

    try:
        return torch_io.load_torch_file(p)[0]
    except DataError:
        import zipfile

        if not (zipfile.is_zipfile(p) and any(n.endswith("constants.pkl") for n in
                                              zipfile.ZipFile(p).namelist())):  # fmt: skip
            raise
    try:
        import torch  # a TorchScript archive (OpenAI's CLIP releases): its state dict
    except ImportError:
        raise DataError(
            f"{p}: reading TorchScript files needs torch (pip install -e '.[torch]')"
        ) from None
    try:
        sd = torch.jit.load(str(p), map_location="cpu").state_dict()
    except Exception as e:  # re-raised with the file named
        raise DataError(f"{p}: torch.jit.load failed ({type(e).__name__}: {e})") from None
    return {k: torch_io.to_numpy(v) for k, v in sd.items()}


def config_from_state(state: dict[str, np.ndarray], name: str) -> vit.ViTConfig:
    """The encoder ``name``'s config with the sizes of the weights ``state``."""
    if name not in vit.ENCODERS:
        raise DataError(f"unknown encoder {name!r}; use one of {', '.join(vit.ENCODERS)}")
    base = vit.ENCODERS[name]
    clip = base.family == "clip"
    s = {k.removeprefix("module.").removeprefix("visual."): v for k, v in state.items()}
    conv = s.get("conv1.weight" if clip else "patch_embed.proj.weight")
    if conv is None:
        want = "visual.conv1.weight" if clip else "patch_embed.proj.weight"
        raise DataError(f"the weights have no {want}: they are not a {name} encoder")
    width, patch = int(conv.shape[0]), int(conv.shape[-1])
    pos = s["positional_embedding" if clip else "pos_embed"]
    grid = int(round((pos.shape[-2] - 1) ** 0.5))
    pat = r"transformer\.resblocks\.(\d+)\." if clip else r"blocks\.(\d+)\."
    layers = 1 + max(int(m.group(1)) for k in s if (m := re.match(pat, k)))
    fc1 = s["transformer.resblocks.0.mlp.c_fc.weight" if clip else "blocks.0.mlp.fc1.weight"]
    return dataclasses.replace(
        base,
        image=grid * patch,
        patch=patch,
        width=width,
        layers=layers,
        heads=max(1, width // 64),  # both families: 64-wide heads
        mlp=int(fc1.shape[0]),
        proj_dim=int(s["proj"].shape[1]) if clip and "proj" in s else 0,
        num_classes=int(s["head.weight"].shape[0]) if not clip and "head.weight" in s else 0,
        resize=round(base.resize * grid * patch / base.image),
    )


def preprocess(images: jax.Array, cfg: vit.ViTConfig) -> jax.Array:
    """[N, H, W, 3] 0..255 -> normalised [N, image, image, 3]: the short side resized to
    ``cfg.resize`` (bicubic, antialiased as PIL), the centre ``image`` crop (torchvision's
    rounding), ``(x / 255 - mean) / std``."""
    n, h, w, _ = images.shape
    short, long_ = (h, w) if h <= w else (w, h)
    new_long = int(cfg.resize * long_ / short)  # torchvision truncates
    nh, nw = (cfg.resize, new_long) if h <= w else (new_long, cfg.resize)
    x = images.astype(jnp.float32)
    if (nh, nw) != (h, w):
        x = jax.image.resize(x, (n, nh, nw, 3), "bicubic", antialias=True)
        x = jnp.clip(jnp.round(x), 0, 255)  # PIL resizes 8-bit images
    top, left = int(round((nh - cfg.image) / 2.0)), int(round((nw - cfg.image) / 2.0))
    x = x[:, top : top + cfg.image, left : left + cfg.image]
    mean, std = jnp.asarray(cfg.mean), jnp.asarray(cfg.std)
    return (x / 255.0 - mean) / std


class Encoder:
    """An image encoder with its weights: ``encoder(images 0..255) -> dict`` (ViT outputs)."""

    def __init__(self, name: str, weights: str | os.PathLike, dtype=jnp.float32):
        state = load_state(weights)
        self.name, self.cfg = name, config_from_state(state, name)
        self.model = vit.ViT(self.cfg, dtype=dtype)
        x = jnp.zeros((1, self.cfg.image, self.cfg.image, 3))
        shapes = jax.eval_shape(self.model.init, jax.random.key(0), x)["params"]
        self.params = jax.tree.map(
            jnp.asarray, convert_vit.from_torch(state, self.cfg, shapes, where=str(weights))
        )

    @property
    def view_dim(self) -> int:
        """Size of a view feature: CLIP's embedding, or timm's class token + logits (DUET)."""
        c = self.cfg
        return c.proj_dim or c.width if c.family == "clip" else c.width + c.num_classes

    def apply(self, params, images: jax.Array) -> dict[str, jax.Array]:
        return self.model.apply({"params": params}, preprocess(images, self.cfg))

    def view_features(self, params, images: jax.Array) -> jax.Array:
        out = self.apply(params, images)
        if "logits" in out:
            return jnp.concatenate([out["embed"], out["logits"]], -1)
        return out["embed"]
