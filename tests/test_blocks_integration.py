"""The blocks fit together: synthetic world -> offline maps -> model forward -> a learning step.

This is the path pre-training will take: every field the builder writes must be what the model
reads, every expert action must be choosable by the model's HSAP head, and a few optimiser steps
on one batch must lower the HSAP loss.
"""

import numpy as np
import pytest

jax = pytest.importorskip("jax")
import flax.linen as nn  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import optax  # noqa: E402

from bevbert_jax import batch as batch_lib  # noqa: E402
from bevbert_jax import synthetic, testing  # noqa: E402
from bevbert_jax.config import load as config_lib  # noqa: E402
from bevbert_jax.maps import build, dataset  # noqa: E402
from bevbert_jax.models import bevbert  # noqa: E402
from bevbert_jax.models.layers import key_bias  # noqa: E402
from bevbert_jax.pretrain.losses import reduce_loss, task_losses  # noqa: E402

WORLD = list(testing.TINY_WORLD)


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    root = tmp_path_factory.mktemp("blocks")
    cfg = config_lib.load_config(
        "tiny",
        [*WORLD, f"data.root={root / 'world'}", "tasks.names=('hsap','msi')", "tasks.ratios=(1,1)"],
    )
    synthetic.make_world(cfg, root / "world", progress=False, log=None)
    build.build_maps(cfg, root / "maps" / "train", split="train", progress=False)
    return cfg, dataset.open_maps(root / "maps", split="train")


def _stack(ds, idx, spec):
    xs = [ds[int(i)] for i in idx]
    out = {k: np.stack([x[k] for x in xs]) for k in xs[0]}
    b = len(idx)
    for k, v in spec.items():  # fields the task builders add (random masks)
        if k not in out:
            out[k] = np.zeros((b,) + v.shape, v.dtype)
    return out


def test_builder_output_feeds_the_model_and_it_learns(built):
    cfg, ds = built
    spec = batch_lib.batch_spec(cfg, tasks=("hsap", "msi"))
    rng = np.random.default_rng(0)
    idx = rng.choice(len(ds), size=8, replace=False)
    x = _stack(ds, idx, spec)
    for k, v in spec.items():
        assert x[k].shape[1:] == v.shape and x[k].dtype == v.dtype, k
    model = bevbert.from_config(cfg)
    params = jax.jit(lambda k: bevbert.init_params(model, cfg, k))(jax.random.key(0))
    out = jax.jit(lambda p, b: model.apply({"params": p}, b, "hsap"))(params, x)
    fused = np.asarray(out["fused_logits"])
    tgt = x["hsap_target"]
    # the expert's next node is always choosable, visited nodes never are
    assert np.all(fused[np.arange(8), tgt] > -1e8)
    assert np.all(fused[x["node_visited"]] < -1e8)
    gate = np.asarray(out["gate"])
    assert np.all((gate > 0) & (gate < 1))

    opt = optax.adam(3e-3)
    state = opt.init(params)

    def loss_fn(p):  # the pre-training HSAP loss: global + local + fused cross-entropy
        return reduce_loss(*task_losses("hsap", model.apply({"params": p}, x, "hsap"), x))

    @jax.jit
    def step(p, s):
        loss, g = jax.value_and_grad(loss_fn)(p)
        u, s = opt.update(g, s, p)
        return optax.apply_updates(p, u), s, loss

    losses = []
    for _ in range(12):
        params, state, loss = step(params, state)
        losses.append(float(loss))
    assert np.isfinite(losses).all()
    assert losses[-1] < 0.5 * losses[0], losses


def test_msi_labels_and_logits_line_up(built):
    """Cell (r, c), class k of the labels is cell (r, c), class k of what the model predicts.

    Builder side: the synthetic world's grid feature of a point is its class's prototype row
    (``VisualEncoder.cls[k + 1]``, label k = mpcat40 index k + 1) plus other terms, so a cell's
    averaged feature projects onto the prototypes of the classes present there; that is known
    without the builder's code. Model side: with the attention outputs zeroed, cells do not
    mix, so changing one cell's features changes the MSI logits of that cell only.
    """
    from bevbert_jax.synthetic import render as synthetic_render

    cfg, ds = built
    spec = batch_lib.batch_spec(cfg, tasks=("hsap", "msi"))
    x = _stack(ds, np.arange(len(ds)), spec)
    s, c = cfg.maps.map_scale, cfg.model.num_sem_classes
    assert np.all(x["msi_labels"][~x["map_mask"]] == 0)  # labels only where points fell
    w = cfg.world
    proto = synthetic_render.VisualEncoder(
        w.seed, w.grid_feat_dim, w.view_feat_dim, w.feature_noise
    ).cls[1 : c + 1]  # [C, D]
    obs = x["map_mask"]
    feats, labels = x["map_feats"][obs], x["msi_labels"][obs] > 0  # [cells, D], [cells, C]
    assert labels.sum() > 50
    top = np.argmax(feats @ proto.T / np.sum(proto**2, axis=1), axis=1)  # best prototype
    hit = lambda lab: float(np.mean(lab[np.arange(len(lab)), top]))
    # cells hold ~2 of 40 classes; the best-fitting prototype is one of them in most cells,
    # but not when the labels are read one class off or from the transposed map
    lab_t = np.swapaxes(x["msi_labels"], 1, 2)[obs] > 0
    rates = hit(labels), hit(np.roll(labels, 1, axis=1)), hit(lab_t)
    assert rates[0] > 0.7 and rates[1] < 0.15 and rates[2] < 0.6, rates

    model = bevbert.from_config(cfg)
    params = jax.jit(lambda k: bevbert.init_params(model, cfg, k))(jax.random.key(1))
    layer = params["metric"]["layer_0"]
    for block in ("cross", "visn_attn"):
        layer[block]["out"] = jax.tree_util.tree_map(jnp.zeros_like, layer[block]["out"])

    def every_cell(mdl, b):  # the MSI forward with the head on every cell (it scores the masked)
        txt = mdl.encode_text(b["txt_ids"], b["txt_mask"], True)
        feats = jnp.where(b["msi_cells"][..., None], 0.0, b["map_feats"])
        cells, mask = mdl._cell_tokens(
            feats, b["map_nav"], b["map_mask"], b["map_start_loc_fts"], None, None
        )
        enc = mdl.metric(txt, key_bias(b["txt_mask"]), cells, mask, True)
        return mdl.msi_head(enc).reshape(b["map_feats"].shape[:3] + (-1,))

    f = jax.jit(lambda p, b: nn.apply(every_cell, model)({"params": p}, b))
    x = {k: v[:4] for k, v in x.items()}
    x["msi_cells"] = np.zeros_like(x["map_mask"])
    x["msi_cells"][:, 0, 0] = True  # a masked cell: its own features are not read
    ref = np.asarray(f(params, x))
    assert ref.shape == (4, s, s, c)
    scored = x["map_mask"].copy()  # the model's own MSI forward scores these
    for one in scored:
        one.flat[np.flatnonzero(one)[model.msi_slots :]] = False  # as many as it scores
    assert scored.sum() > 20
    y = dict(x, msi_cells=scored)
    got = np.asarray(model.apply({"params": params}, y, "msi")["msi_logits"])
    np.testing.assert_allclose(got[scored], np.asarray(f(params, y))[scored], rtol=1e-5, atol=1e-5)
    for r, col in ((1, 5), (5, 1), (3, 3), (0, 0)):
        pert = dict(x)
        pert["map_feats"] = x["map_feats"].copy()
        pert["map_feats"][:, r, col] += 2.0
        changed = np.abs(np.asarray(f(params, pert)) - ref).max(-1) > 1e-5  # [B, S, S]
        want = np.zeros((4, s, s), bool)
        if (r, col) != (0, 0):
            want[:, r, col] = True
        np.testing.assert_array_equal(changed, want, err_msg=str((r, col)))
