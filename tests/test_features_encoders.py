"""The image encoders: against a numpy ViT written from the torch names, and (``-m torch``)
against open_clip's and timm's modules at random weights."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bevbert_jax.convert import vit as convert_vit
from bevbert_jax.errors import DataError
from bevbert_jax.models import vit

TINY = dict(image=32, patch=16, width=32, layers=2, heads=4, mlp=64)


def _random_state(cfg, rng, family):
    d, p, g2 = cfg.width, cfg.patch, cfg.grid**2
    n = lambda *s: rng.standard_normal(s).astype(np.float32) * 0.3  # noqa: E731
    if family == "clip":
        sd = {
            "visual.conv1.weight": n(d, 3, p, p),
            "visual.class_embedding": n(d),
            "visual.positional_embedding": n(1 + g2, d),
            "visual.ln_pre.weight": 1 + n(d),
            "visual.ln_pre.bias": n(d),
            "visual.ln_post.weight": 1 + n(d),
            "visual.ln_post.bias": n(d),
            "visual.proj": n(d, cfg.proj_dim),
            "token_embedding.weight": n(10, d),  # the text tower: ignored
            "transformer.resblocks.0.ln_1.weight": n(d),
        }
        for i in range(cfg.layers):
            b = f"visual.transformer.resblocks.{i}."
            sd.update({
                b + "ln_1.weight": 1 + n(d), b + "ln_1.bias": n(d),
                b + "attn.in_proj_weight": n(3 * d, d), b + "attn.in_proj_bias": n(3 * d),
                b + "attn.out_proj.weight": n(d, d), b + "attn.out_proj.bias": n(d),
                b + "ln_2.weight": 1 + n(d), b + "ln_2.bias": n(d),
                b + "mlp.c_fc.weight": n(cfg.mlp, d), b + "mlp.c_fc.bias": n(cfg.mlp),
                b + "mlp.c_proj.weight": n(d, cfg.mlp), b + "mlp.c_proj.bias": n(d),
            })  # fmt: skip
        return sd
    sd = {
        "patch_embed.proj.weight": n(d, 3, p, p),
        "patch_embed.proj.bias": n(d),
        "cls_token": n(1, 1, d),
        "pos_embed": n(1, 1 + g2, d),
        "norm.weight": 1 + n(d),
        "norm.bias": n(d),
        "head.weight": n(cfg.num_classes, d),
        "head.bias": n(cfg.num_classes),
    }
    for i in range(cfg.layers):
        b = f"blocks.{i}."
        sd.update({
            b + "norm1.weight": 1 + n(d), b + "norm1.bias": n(d),
            b + "attn.qkv.weight": n(3 * d, d), b + "attn.qkv.bias": n(3 * d),
            b + "attn.proj.weight": n(d, d), b + "attn.proj.bias": n(d),
            b + "norm2.weight": 1 + n(d), b + "norm2.bias": n(d),
            b + "mlp.fc1.weight": n(cfg.mlp, d), b + "mlp.fc1.bias": n(cfg.mlp),
            b + "mlp.fc2.weight": n(d, cfg.mlp), b + "mlp.fc2.bias": n(d),
        })  # fmt: skip
    return sd


def _np_ln(x, w, b, eps):
    m = x.mean(-1, keepdims=True)
    v = ((x - m) ** 2).mean(-1, keepdims=True)
    return (x - m) / np.sqrt(v + eps) * w + b


def _np_vit(sd, cfg, images):
    """ViT forward in float64 numpy, straight from the torch parameter names."""
    s = {k.removeprefix("visual."): v.astype(np.float64) for k, v in sd.items()}
    clip = cfg.family == "clip"
    w = s["conv1.weight" if clip else "patch_embed.proj.weight"]
    n, hh, ww, _ = images.shape
    p, g = cfg.patch, cfg.grid
    patches = images.reshape(n, g, p, g, p, 3).transpose(0, 1, 3, 5, 2, 4).reshape(n, g * g, -1)
    x = patches @ w.reshape(w.shape[0], -1).T  # [N, G^2, D], patches in (c, ky, kx) order
    if not clip:
        x = x + s["patch_embed.proj.bias"]
    cls = (s["class_embedding"] if clip else s["cls_token"]).reshape(-1)
    x = np.concatenate([np.broadcast_to(cls, (n, 1, cfg.width)), x], 1)
    x = x + (s["positional_embedding"] if clip else s["pos_embed"][0])
    eps = cfg.ln_eps
    if clip:
        x = _np_ln(x, s["ln_pre.weight"], s["ln_pre.bias"], eps)
    act = (
        (lambda t: t / (1 + np.exp(-1.702 * t)))
        if cfg.act == "quick_gelu"
        else (lambda t: 0.5 * t * (1 + np.vectorize(__import__("math").erf)(t / np.sqrt(2))))
    )
    for i in range(cfg.layers):
        if clip:
            b = f"transformer.resblocks.{i}."
            names = ("ln_1", "attn.in_proj_weight", "attn.in_proj_bias", "attn.out_proj", "ln_2",
                     "mlp.c_fc", "mlp.c_proj")  # fmt: skip
        else:
            b = f"blocks.{i}."
            names = ("norm1", "attn.qkv.weight", "attn.qkv.bias", "attn.proj", "norm2",
                     "mlp.fc1", "mlp.fc2")  # fmt: skip
        ln1, wqkv, bqkv, proj, ln2, fc1, fc2 = names
        h = _np_ln(x, s[b + ln1 + ".weight"], s[b + ln1 + ".bias"], eps)
        q, k, v = np.split(h @ s[b + wqkv].T + s[b + bqkv], 3, -1)
        dh = cfg.width // cfg.heads
        sp = lambda t, dh=dh: t.reshape(n, -1, cfg.heads, dh).transpose(0, 2, 1, 3)  # noqa: E731
        a = sp(q) @ sp(k).transpose(0, 1, 3, 2) / np.sqrt(dh)
        a = np.exp(a - a.max(-1, keepdims=True))
        a = (a / a.sum(-1, keepdims=True)) @ sp(v)
        a = a.transpose(0, 2, 1, 3).reshape(n, -1, cfg.width)
        x = x + a @ s[b + proj + ".weight"].T + s[b + proj + ".bias"]
        h = _np_ln(x, s[b + ln2 + ".weight"], s[b + ln2 + ".bias"], eps)
        h = act(h @ s[b + fc1 + ".weight"].T + s[b + fc1 + ".bias"])
        x = x + h @ s[b + fc2 + ".weight"].T + s[b + fc2 + ".bias"]
    if clip:
        emb = _np_ln(x[:, 0], s["ln_post.weight"], s["ln_post.bias"], eps) @ s["proj"]
        return {"patch_tokens": x[:, 1:], "embed": emb}
    x = _np_ln(x, s["norm.weight"], s["norm.bias"], eps)
    return {
        "patch_tokens": x[:, 1:],
        "embed": x[:, 0],
        "logits": x[:, 0] @ s["head.weight"].T + s["head.bias"],
    }


def _flax(cfg, sd):
    model = vit.ViT(cfg)
    shapes = jax.eval_shape(model.init, jax.random.key(0), jnp.zeros((1, cfg.image, cfg.image, 3)))
    params = convert_vit.from_torch(sd, cfg, shapes["params"], where="test")
    return model, params, shapes["params"]


@pytest.mark.parametrize(
    "base",
    [vit.CLIP_B16, vit.OPEN_CLIP_B16, dataclasses.replace(vit.IMAGENET_B16, num_classes=7)],
    ids=["clip-quickgelu", "clip-gelu", "timm"],
)
def test_vit_matches_a_numpy_vit_from_the_torch_names(base):
    cfg = dataclasses.replace(base, **TINY, proj_dim=base.proj_dim and 16)
    rng = np.random.default_rng(0)
    sd = _random_state(cfg, rng, cfg.family)
    model, params, _ = _flax(cfg, sd)
    images = rng.standard_normal((3, 32, 32, 3)).astype(np.float32)
    got = model.apply({"params": params}, images)
    want = _np_vit(sd, cfg, images.astype(np.float64))
    assert set(got) == set(want)
    for k in want:
        np.testing.assert_allclose(np.asarray(got[k]), want[k], rtol=1e-4, atol=1e-4, err_msg=k)


def test_converter_names_what_is_wrong():
    cfg = dataclasses.replace(vit.IMAGENET_B16, **TINY, num_classes=7)
    sd = _random_state(cfg, np.random.default_rng(1), "timm")
    model = vit.ViT(cfg)
    shapes = jax.eval_shape(model.init, jax.random.key(0), jnp.zeros((1, 32, 32, 3)))["params"]
    bad = dict(sd)
    del bad["blocks.1.mlp.fc2.bias"]
    with pytest.raises(DataError, match=r"blocks\.1\.mlp\.fc2\.bias is missing"):
        convert_vit.from_torch(bad, cfg, shapes)
    bad = {**sd, "blocks.2.norm1.weight": sd["blocks.0.norm1.weight"]}
    with pytest.raises(DataError, match="does not have.*3 blocks, the config 2"):
        convert_vit.from_torch(bad, cfg, shapes)
    bad = {**sd, "pos_embed": sd["pos_embed"][:, :3]}
    with pytest.raises(DataError, match="pos_embed has shape"):
        convert_vit.from_torch(bad, cfg, shapes)
    with pytest.raises(DataError, match="no CLIP image encoder"):
        convert_vit.from_torch(sd, dataclasses.replace(cfg, family="clip"), shapes)


def _randomise(module, seed):
    import torch

    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in module.named_parameters():
            scale = 0.02 if p.ndim > 1 else 0.1
            base = 1.0 if name.endswith(("ln_1.weight", "ln_2.weight", "norm1.weight",
                                         "norm2.weight", "norm.weight", "ln_pre.weight",
                                         "ln_post.weight")) else 0.0  # fmt: skip
            p.copy_(base + scale * torch.randn(p.shape, generator=g))


@pytest.mark.torch
@pytest.mark.parametrize("name", ["ViT-B-16-quickgelu", "ViT-B-16", "timm"])
def test_vit_b16_matches_open_clip_and_timm_at_random_weights(name):
    torch = pytest.importorskip("torch")
    if name == "timm":
        timm = pytest.importorskip("timm")
        tm = timm.create_model("vit_base_patch16_224", pretrained=False).eval()
        cfg = vit.IMAGENET_B16
    else:
        open_clip = pytest.importorskip("open_clip")
        tm = open_clip.create_model(name, pretrained=None).visual.eval()
        cfg = vit.CLIP_B16 if "quickgelu" in name else vit.OPEN_CLIP_B16
    _randomise(tm, 0)
    sd = {k: v.detach().numpy() for k, v in tm.state_dict().items()}
    model, params, _ = _flax(cfg, sd)
    x = torch.randn(2, 3, 224, 224, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        if name == "timm":
            feats = tm.forward_features(x)  # after the final norm
            want = {"patch_tokens": feats[:, 1:], "embed": feats[:, 0],
                    "logits": tm.forward_head(feats)}  # fmt: skip
        else:
            seen = {}
            hook = tm.transformer.register_forward_hook(lambda m, i, o: seen.update(t=o))
            emb = tm(x)
            hook.remove()
            t = seen["t"]
            t = t if t.shape[0] == 2 else t.permute(1, 0, 2)  # batch-first or not
            want = {"patch_tokens": t[:, 1:], "embed": emb}
    got = model.apply({"params": params}, jnp.asarray(x.numpy().transpose(0, 2, 3, 1)))
    for k, v in want.items():
        v = v.numpy()
        err = np.abs(np.asarray(got[k]) - v).max() / np.abs(v).max()
        assert err < 1e-5, (k, err)


@pytest.mark.torch
def test_a_torchscript_clip_archive_loads_as_openai_ships_it(tmp_path):
    """OpenAI's ViT-B-16.pt is a TorchScript archive of the whole CLIP model."""
    torch = pytest.importorskip("torch")
    open_clip = pytest.importorskip("open_clip")
    from bevbert_jax.features import encode

    model = open_clip.create_model("ViT-B-16-quickgelu", pretrained=None).eval()
    _randomise(model.visual, 3)
    image = torch.randn(1, 3, 224, 224, generator=torch.Generator().manual_seed(2))
    traced = torch.jit.trace(model.visual, image)
    path = tmp_path / "ViT-B-16.pt"
    traced.save(str(path))
    enc = encode.Encoder("clip-vit-b16", path)
    assert enc.cfg == vit.CLIP_B16
    with torch.no_grad():
        want = model.visual(image).numpy()
    got = enc.model.apply({"params": enc.params}, jnp.asarray(image.numpy().transpose(0, 2, 3, 1)))
    assert np.abs(np.asarray(got["embed"]) - want).max() / np.abs(want).max() < 1e-5


def test_weight_files_that_cannot_be_read_say_why(tmp_path):
    import importlib.util
    import zipfile

    from bevbert_jax.features import encode

    with pytest.raises(DataError, match="not found"):
        encode.load_state(tmp_path / "missing.pt")
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(DataError, match="not a readable .npz"):
        encode.load_state(tmp_path / "bad.npz")
    if importlib.util.find_spec("torch") is None:  # a torch file without torch installed
        with zipfile.ZipFile(tmp_path / "w.pt", "w") as z:
            z.writestr("archive/data.pkl", b"")
        with pytest.raises(DataError, match=r"needs torch"):
            encode.load_state(tmp_path / "w.pt")
        with zipfile.ZipFile(tmp_path / "ViT-B-16.pt", "w") as z:
            z.writestr("archive/constants.pkl", b"")
        with pytest.raises(DataError, match=r"TorchScript files needs torch"):
            encode.load_state(tmp_path / "ViT-B-16.pt")
