"""The pre-training optimiser against hand-computed values: schedule, AdamW with its decay mask,
global-norm clipping, and the config's reference values."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import traverse_util

from bevbert_jax.config import load as config_lib
from bevbert_jax.config import overlays as common
from bevbert_jax.models import bevbert as M
from bevbert_jax.train import optim


def test_the_spec_reads_the_optim_and_schedule_groups():
    cfg = config_lib.load_config(
        "tiny", ["optim.lr=0.003", "schedule.warmup_steps=7", "schedule.decay=cosine"]
    )
    spec = optim.OptimSpec.from_config(cfg)
    assert (spec.lr, spec.warmup_steps, spec.decay) == (0.003, 7, "cosine")
    assert spec.total_steps == int(cfg.schedule.total_steps)
    assert (spec.b1, spec.b2, spec.eps, spec.weight_decay, spec.grad_clip) == (
        0.9,
        0.98,
        1e-6,
        0.01,
        5.0,
    )
    with pytest.raises(ValueError, match="schedule.decay='step'"):
        optim.OptimSpec(lr=1e-3, total_steps=10, decay="step")
    with pytest.raises(ValueError, match="only adamw"):
        optim.OptimSpec(lr=1e-3, total_steps=10, name="sgd")


def test_base_config_has_the_reference_values():
    o = common.base_config().optim
    assert (o.b1, o.b2, o.eps, o.weight_decay, o.grad_clip) == (0.9, 0.98, 1e-6, 0.01, 5.0)


def test_linear_schedule_at_hand_computed_steps():
    sched = optim.lr_schedule(optim.OptimSpec(lr=0.001, warmup_steps=4, total_steps=10))
    # update k uses the reference's global_step s = k + 1: s / 4 up to s = 4, then (10 - s) / 6
    want = {
        0: 0.25e-3,
        1: 0.5e-3,
        2: 0.75e-3,
        3: 1e-3,
        4: 1e-3 * 5 / 6,
        6: 0.5e-3,
        8: 1e-3 / 6,
        9: 0.0,
        15: 0.0,
    }
    for k, lr in want.items():
        assert float(sched(k)) == pytest.approx(lr, abs=1e-9), k
    jitted = jax.jit(sched)(jnp.asarray(6, jnp.int32))  # traceable with an array step
    assert float(jitted) == pytest.approx(0.5e-3)


def test_cosine_and_no_warmup():
    sched = optim.lr_schedule(
        optim.OptimSpec(lr=0.001, warmup_steps=4, total_steps=10, decay="cosine")
    )
    assert float(sched(4)) == pytest.approx(1e-3 * 0.5 * (1 + np.cos(np.pi / 6)))
    flat = optim.lr_schedule(optim.OptimSpec(lr=0.001, warmup_steps=0, total_steps=10))
    assert float(flat(0)) == pytest.approx(0.9e-3) and float(flat(4)) == pytest.approx(0.5e-3)


def _toy():
    params = {
        "dense": {"kernel": jnp.array([[1.0, -2.0], [3.0, 0.5]]), "bias": jnp.array([0.5, -0.5])},
        "attn": {"ln": {"scale": jnp.array([1.0, 2.0]), "bias": jnp.array([0.1, 0.2])}},
        "pano": {"final_ln": {"scale": jnp.array([1.5, -1.0])}},
        "emb": {"embedding": jnp.array([[2.0, 1.0]])},
    }
    return params


def _adamw_by_hand(p, grads_seq, lr_seq, b1, b2, eps, wd, decays):
    """Plain AdamW, element by element in float64."""
    p = np.asarray(p, np.float64)
    m = np.zeros_like(p)
    v = np.zeros_like(p)
    for t, (g, lr) in enumerate(zip(grads_seq, lr_seq), start=1):
        g = np.asarray(g, np.float64)
        m = b1 * m + (1 - b1) * g
        v = b2 * v + (1 - b2) * g * g
        step = (m / (1 - b1**t)) / (np.sqrt(v / (1 - b2**t)) + eps)
        p = p - lr * (step + (wd * p if decays else 0.0))
    return p


def test_decay_mask_by_param_path():
    mask = traverse_util.flatten_dict(optim.decay_mask(_toy()), sep="/")
    assert mask == {
        "dense/kernel": True,
        "dense/bias": False,
        "attn/ln/scale": False,
        "attn/ln/bias": False,
        "pano/final_ln/scale": False,
        "emb/embedding": True,
    }
    cfg = config_lib.load_config("tiny")
    shapes = M.param_shapes(M.from_config(cfg), cfg)
    flat = traverse_util.flatten_dict(optim.decay_mask(shapes), sep="/")
    no_decay = sorted(k for k, d in flat.items() if not d)
    assert all(k.endswith("/bias") or k.endswith("/scale") for k in no_decay)
    assert all(flat[k] for k in flat if k.endswith(("/kernel", "/embedding")))
    # every LayerNorm scale of the real model (ln, ln1, ln2, final_ln modules) is excluded
    assert {k.split("/")[-2] for k in no_decay if k.endswith("/scale")} == {
        "ln",
        "ln1",
        "ln2",
        "final_ln",
    }
    assert len(no_decay) == sum(k.endswith(("/bias", "/scale")) for k in flat)


def test_two_adamw_steps_match_the_hand_computed_update():
    """Weight decay on the kernel and embedding, none on biases and LayerNorm scales; the
    second step makes b2 (0.98) and the bias corrections count."""
    tx = optim.make_optimizer(optim.OptimSpec(lr=0.01, total_steps=10, weight_decay=0.1))
    params = _toy()
    g1 = jax.tree.map(
        lambda x: (
            0.1
            * jnp.arange(1, x.size + 1, dtype=jnp.float32).reshape(x.shape)
            * (-1) ** jnp.arange(x.size).reshape(x.shape)
        ),
        params,
    )
    g2 = jax.tree.map(lambda x: 0.05 * jnp.ones_like(x) - 0.02 * x, params)
    assert float(optax.tree.norm(g1)) < 5.0 and float(optax.tree.norm(g2)) < 5.0
    state = tx.init(params)
    p = params
    for g in (g1, g2):
        upd, state = tx.update(g, state, p)
        p = optax.apply_updates(p, upd)
    lrs = [0.01 * 0.9, 0.01 * 0.8]
    flat_p0 = traverse_util.flatten_dict(params, sep="/")
    flat_g1 = traverse_util.flatten_dict(g1, sep="/")
    flat_g2 = traverse_util.flatten_dict(g2, sep="/")
    got = traverse_util.flatten_dict(p, sep="/")
    decays = {"dense/kernel", "emb/embedding"}
    for k, p0 in flat_p0.items():
        want = _adamw_by_hand(p0, [flat_g1[k], flat_g2[k]], lrs, 0.9, 0.98, 1e-6, 0.1, k in decays)
        np.testing.assert_allclose(np.asarray(got[k]), want, rtol=1e-6, atol=1e-7, err_msg=k)
        without = _adamw_by_hand(
            p0, [flat_g1[k], flat_g2[k]], lrs, 0.9, 0.98, 1e-6, 0.1, k not in decays
        )
        assert not np.allclose(want, without, rtol=1e-6, atol=1e-7), k  # the mask matters


def test_gradients_clipped_to_global_norm_5():
    tx = optim.make_optimizer(optim.OptimSpec(lr=0.01, total_steps=10, weight_decay=0.0))
    params = {"w": jnp.zeros(2), "u": {"kernel": jnp.zeros((1, 1))}}
    big = {"w": jnp.array([6.0, 0.0]), "u": {"kernel": jnp.array([[8.0]])}}  # norm 10
    state = tx.init(params)
    _, state = tx.update(big, state, params)
    mu = optax.tree_utils.tree_get(state, "mu")
    # the first moment saw the gradient scaled to norm 5: (1 - b1) * g * 5 / 10
    np.testing.assert_allclose(mu["w"], [0.3, 0.0], rtol=1e-6)
    np.testing.assert_allclose(mu["u"]["kernel"], [[0.4]], rtol=1e-6)
    small = {"w": jnp.array([0.6, 0.0]), "u": {"kernel": jnp.array([[0.8]])}}  # norm 1: as is
    state = tx.init(params)
    _, state = tx.update(small, state, params)
    np.testing.assert_allclose(optax.tree_utils.tree_get(state, "mu")["w"], [0.06, 0.0], rtol=1e-6)


def test_constant_schedule_is_the_rate_after_warmup():
    """schedule.decay='constant' (the reference's fine-tuning): lr / W ramps up over the
    warm-up, then lr itself at every later step, the last one included."""
    lr = 2e-4
    f = optim.lr_schedule(optim.OptimSpec(lr=lr, warmup_steps=4, total_steps=10, decay="constant"))
    got = [float(f(k)) for k in range(12)]
    want = [lr * (k + 1) / 4 for k in range(3)] + [lr] * 9
    np.testing.assert_allclose(got, want, rtol=1e-6)
