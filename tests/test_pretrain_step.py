"""The sharded train step on the 8 fake CPU devices: learning, device-count independence, one
compilation per task, mesh errors, parameter sharding rules, and LXMERT initialisation."""

from __future__ import annotations

import re
from pathlib import Path

import jax
import numpy as np
import pytest
from flax import traverse_util
from jax.sharding import PartitionSpec as P

from bevbert_jax import convert, parallel, testing
from bevbert_jax.config import checks as config_checks
from bevbert_jax.config import load as config_lib
from bevbert_jax.errors import ConfigError, DataError
from bevbert_jax.models import bevbert as M
from bevbert_jax.pretrain import step as S
from bevbert_jax.train import state as state_lib
from bevbert_jax.train.optim import OptimSpec, lr_schedule

TASKS = ("mlm", "hsap", "msi")
DATA = Path(__file__).parent / "data"


def _cfg(*overrides):
    # dropout on, so that the step's rng handling is exercised; a rate that stays high for the
    # 20 steps of the learning test (tiny's 1e-3 over 20 steps moves MLM only ~8%)
    return config_lib.load_config(
        "tiny",
        [
            "model.dropout=0.1",
            "model.attention_dropout=0.1",
            "optim.lr=0.003",
            "schedule.total_steps=40",
            *overrides,
        ],
    )


@pytest.fixture(scope="module")
def run8():
    assert jax.device_count() == 8, "tests/conftest.py fakes 8 CPU devices"
    cfg = _cfg()
    model = M.from_config(cfg)
    mesh = parallel.make_mesh(cfg)
    steps = S.TrainSteps(cfg, model, mesh)
    state = steps.init(jax.random.key(0))
    batch = testing.dummy_batch(cfg, int(cfg.batch_size), 0)
    return dict(
        cfg=cfg, model=model, mesh=mesh, steps=steps, init=jax.device_get(state), batch=batch
    )


def _place(run, state_host):
    return jax.device_put(state_host, run["steps"].shardings)


def _flat(tree):
    return {"/".join(k): np.asarray(v) for k, v in traverse_util.flatten_dict(tree).items()}


def test_mesh_and_shardings(run8):
    mesh = run8["mesh"]
    assert dict(mesh.shape) == {"data": 8, "model": 1}
    assert set(mesh.devices.flat) == set(jax.devices())
    state = _place(run8, run8["init"])
    leaf = state.params["text"]["layer_0"]["attn"]["query"]["kernel"]
    assert leaf.sharding.spec == P() and leaf.sharding.is_fully_replicated
    batch = jax.device_put(run8["batch"], parallel.batch_sharding(mesh))
    ids = batch["txt_ids"]
    assert ids.sharding.spec == P("data")
    assert {s.data.shape[0] for s in ids.addressable_shards} == {1}  # 8 rows over 8 devices


# steps of the learning test: MLM falls slowest (seen after 10 / 20 steps, last 3 over first 2:
# mlm 0.90 / 0.78, hsap 0.64 / 0.35, msi 0.72 / 0.53)
FALL_STEPS = {"mlm": 20, "hsap": 10, "msi": 10}


# hsap and msi are slow-marked to keep the default suite in CI's 10 minutes: their learning on
# built maps stays in test_blocks_integration.py (test_builder_output_feeds_the_model_and_it_learns)
@pytest.mark.parametrize(
    "task", [t if t == "mlm" else pytest.param(t, marks=pytest.mark.slow) for t in TASKS]
)
def test_loss_falls_on_a_fixed_batch(run8, task):
    state = _place(run8, run8["init"])
    batch = jax.device_put(run8["batch"], parallel.batch_sharding(run8["mesh"]))
    rng = jax.random.key(1)
    losses, lrs = [], []
    n = FALL_STEPS[task]
    for _ in range(n):
        state, m = run8["steps"](task, state, batch, rng)
        m = jax.device_get(m)
        assert np.isfinite(m["loss"]) and np.isfinite(m["grad_norm"]) and m["grad_norm"] > 0
        losses.append(float(m["loss"]))
        lrs.append(float(m["lr"]))
    assert int(state.step) == n
    sched = lr_schedule(OptimSpec.from_config(run8["cfg"]))
    np.testing.assert_allclose(lrs, [float(sched(k)) for k in range(n)], rtol=1e-5)
    # seen: mlm 10.3 (chance ln 30522 = 10.33) -> 8.0 in 20 steps
    first, last = np.mean(losses[:2]), np.mean(losses[-3:])
    assert last < 0.85 * first, (task, losses)


def test_dropout_is_active_and_folds_in_the_step(run8):
    batch = jax.device_put(run8["batch"], parallel.batch_sharding(run8["mesh"]))
    init = run8["init"]

    def loss(rng, step=0):
        state = _place(run8, init.replace(step=np.int32(step)))
        return float(run8["steps"]("hsap", state, batch, rng)[1]["loss"])

    a = loss(jax.random.key(1))
    assert a == loss(jax.random.key(1))  # deterministic given (rng, step)
    assert a != loss(jax.random.key(2))  # dropout draws from the rng...
    assert a != loss(jax.random.key(1), step=1)  # ...folded with the step


@pytest.mark.slow  # ~50 s on 2 cores; test_sharding checks the 8-device gradients by default
def test_eight_devices_give_the_one_device_result(run8):
    """The same global batch and rng on a 1-device mesh: same losses and params."""
    cfg, model = run8["cfg"], run8["model"]
    mesh1 = parallel.make_mesh(cfg, jax.devices()[:1])
    assert dict(mesh1.shape) == {"data": 1, "model": 1}
    steps1 = S.TrainSteps(cfg, model, mesh1)
    state1 = steps1.init(jax.random.key(0))
    init1 = _flat(jax.device_get(state1.params))
    init8 = _flat(run8["init"].params)
    assert all(np.array_equal(init1[k], init8[k]) for k in init8)  # same init
    state8 = _place(run8, run8["init"])
    rng = jax.random.key(3)
    b8 = jax.device_put(run8["batch"], parallel.batch_sharding(run8["mesh"]))
    b1 = jax.device_put(run8["batch"], parallel.batch_sharding(mesh1))
    for _ in range(3):
        state8, m8 = run8["steps"]("hsap", state8, b8, rng)
        state1, m1 = steps1("hsap", state1, b1, rng)
        for k in ("loss", "grad_norm", "lr"):
            np.testing.assert_allclose(float(m8[k]), float(m1[k]), rtol=2e-5, err_msg=k)
    p8, p1 = _flat(jax.device_get(state8.params)), _flat(jax.device_get(state1.params))
    moved = 0
    for k in p8:
        np.testing.assert_allclose(p8[k], p1[k], rtol=1e-4, atol=1e-6, err_msg=k)
        moved += not np.array_equal(p8[k], init8[k])
    assert moved > len(p8) // 2  # the steps did change the params being compared


def test_one_compilation_per_task_over_a_mixed_run(run8):
    steps = run8["steps"]
    state = _place(run8, run8["init"])
    batch = jax.device_put(run8["batch"], parallel.batch_sharding(run8["mesh"]))
    rng = jax.random.key(4)
    order = np.random.default_rng(0).choice(len(TASKS), 14, p=[5 / 11, 5 / 11, 1 / 11])
    order = [TASKS[i] for i in order] + list(TASKS)  # every task at least once
    for task in order:
        state, _ = steps(task, state, batch, rng)
    assert int(state.step) == len(order)
    assert dict(steps.traces) == {t: 1 for t in TASKS}
    assert steps.get("sap") is steps.get("hsap")  # aliases share the compiled step
    # the counter does see a retrace: another batch size is a new trace (traced, not compiled)
    bigger = testing.dummy_batch(run8["cfg"], 16, 1)
    steps.get("hsap").trace(state, bigger, rng)
    assert steps.traces["hsap"] == 2


def test_mesh_or_batch_mismatch_is_a_config_error_naming_the_keys():
    cfg = _cfg("mesh.data=2", "mesh.model=2")  # valid alone; 4 != 8 devices
    with pytest.raises(ConfigError) as e:
        parallel.make_mesh(cfg)
    msg = str(e.value)
    assert "mesh.data=2" in msg and "mesh.model=2" in msg and "8 devices" in msg
    cfg = _cfg("batch_size=12")  # data=-1 -> 8 devices; 12 % 8
    with pytest.raises(ConfigError, match=r"batch_size=12 .*mesh\.data=-1 -> 8"):
        parallel.make_mesh(cfg)
    cfg = _cfg("mesh.model=3")  # 8 devices do not split into model axis 3
    with pytest.raises(ConfigError, match="mesh.model=3"):
        parallel.make_mesh(cfg)
    # a fixed data axis that does not divide the batch is caught before any device is known
    with pytest.raises(
        ConfigError,
        match=r"batch_size=8 is not divisible by "
        r"mesh\.data=3",
    ):
        _cfg("mesh.data=3")
    with pytest.raises(ConfigError, match="at most one axis may be -1"):
        _cfg("mesh.model=-1")
    with pytest.raises(ConfigError, match=r"param_rules\[0\].*names axis 'fsdp'"):
        _cfg("mesh.param_rules=(('.*', ('fsdp',)),)")
    assert not config_checks.mesh_problems(_cfg("mesh.data=4", "mesh.model=2"), 8)


def run8_ref_loss(run8):
    """The first hsap loss of the fixture's init on the 8 x 1 mesh (rng key 3)."""
    state = _place(run8, run8["init"])
    b = jax.device_put(run8["batch"], parallel.batch_sharding(run8["mesh"]))
    return float(run8["steps"]("hsap", state, b, jax.random.key(3))[1]["loss"])


@pytest.mark.slow  # 8 fake devices, sharded and replicated tiny-model runs: 25-50 s (2 cores)
def test_param_rules_shard_a_matching_param_over_model(run8):
    rule = r"text/layer_\d+/ffn/inter/kernel"
    cfg = _cfg(
        "mesh.data=4",
        "mesh.model=2",
        f"mesh.param_rules=((r'{rule}', (None, 'model')), ('.*', ()))",
    )
    model = M.from_config(cfg)
    mesh = parallel.make_mesh(cfg)
    assert dict(mesh.shape) == {"data": 4, "model": 2}
    sh = state_lib.state_shardings(cfg, model, mesh)  # eval_shape only: nothing allocated
    flat = {"/".join(k): v for k, v in traverse_util.flatten_dict(sh.params).items()}
    name = "text/layer_0/ffn/inter/kernel"
    assert flat[name].spec == P(None, "model")
    assert all(v.spec == P() for k, v in flat.items() if k != name)
    # the optimiser's moments of that param follow it; step counters stay replicated
    mom = [
        s
        for p, s in jax.tree_util.tree_leaves_with_path(sh.opt_state)
        if parallel._path_name(p) == name
    ]
    assert len(mom) == 2 and all(s.spec == P(None, "model") for s in mom)
    assert sh.step.spec == P()
    shapes = M.param_shapes(model, cfg)
    shape = tuple(shapes["text"]["layer_0"]["ffn"]["inter"]["kernel"].shape)  # (32, 64)
    x = jax.device_put(np.zeros(shape, np.float32), flat[name])
    assert {s.data.shape for s in x.addressable_shards} == {(shape[0], shape[1] // 2)}
    # a real step keeps the param sharded and gives the replicated 8 x 1 result
    steps = S.TrainSteps(cfg, model, mesh)
    state = steps.init(jax.random.key(0))
    b = jax.device_put(testing.dummy_batch(cfg, 8, 0), parallel.batch_sharding(mesh))
    state, m = steps("hsap", state, b, jax.random.key(3))
    kernel = state.params["text"]["layer_0"]["ffn"]["inter"]["kernel"]
    assert kernel.sharding.spec == P(None, "model") and not kernel.sharding.is_fully_replicated
    np.testing.assert_allclose(float(m["loss"]), run8_ref_loss(run8), rtol=2e-5)
    with pytest.raises(ConfigError, match="does not divide"):
        parallel.param_shardings(
            mesh, {"w": jax.ShapeDtypeStruct((3, 5), np.float32)}, ((".*", (None, "model")),)
        )
    with pytest.raises(ConfigError, match="match no rule for w"):
        parallel.param_shardings(mesh, {"w": jax.ShapeDtypeStruct((4,), np.float32)}, (("v", ()),))


@pytest.mark.slow  # 8 fake devices, sharded and replicated tiny-model runs: 25-50 s (2 cores)
def test_fsdp_rules_shard_params_and_moments_and_keep_the_losses(run8):
    """``tiny:sharding=fsdp`` on the 8 x 1 mesh: each param of >= 512 elements split over
    ``data`` along its largest dimension that 8 divides, the rest replicated; three steps of
    each task give the replicated run's losses."""
    cfg = config_lib.load_config(
        "tiny:sharding=fsdp",
        [
            "model.dropout=0.1",
            "model.attention_dropout=0.1",
            "optim.lr=0.003",
            "schedule.total_steps=40",
            "mesh.fsdp_min_size=512",
        ],
    )
    assert tuple(map(tuple, cfg.mesh.param_rules)) == ((".*", "fsdp"),)
    model, mesh = M.from_config(cfg), run8["mesh"]
    steps = S.TrainSteps(cfg, model, mesh)
    flat = {"/".join(k): v for k, v in traverse_util.flatten_dict(steps.shardings.params).items()}
    # by hand from the tiny sizes (hidden 32, ffn 64, vocab 30522 = 8 * 3815 + 2)
    want = {
        "text/layer_0/ffn/inter/kernel": P(None, "data"),  # (32, 64): 64 is the larger
        "text/layer_0/ffn/out/kernel": P("data", None),  # (64, 32)
        "text/layer_0/attn/query/kernel": P("data", None),  # (32, 32): the first of equals
        "text/embeddings/word_embeddings/embedding": P(None, "data"),  # 30522 % 8 = 2
        "text/layer_0/ffn/inter/bias": P(),  # 64 < 512 elements
        "mlm_head/bias": P(),  # 30522 elements, but 8 does not divide it
    }
    for name, spec in want.items():
        assert flat[name].spec == spec, name
    state = _place(dict(steps=steps), run8["init"])  # the replicated run's init, now split
    kernel = state.params["text"]["layer_0"]["ffn"]["inter"]["kernel"]
    assert {s.data.shape for s in kernel.addressable_shards} == {(32, 8)}
    mu = [
        x
        for p, x in jax.tree_util.tree_leaves_with_path(state.opt_state)
        if parallel._path_name(p) == "text/layer_0/ffn/inter/kernel"
    ]
    assert len(mu) == 2 and all(x.sharding.spec == P(None, "data") for x in mu)
    ref = _place(run8, run8["init"])
    batch = jax.device_put(run8["batch"], parallel.batch_sharding(mesh))
    rng = jax.random.key(7)
    for task in ("mlm", "hsap", "msi", "mlm", "hsap", "msi", "mlm", "hsap", "msi"):
        ref, m_ref = run8["steps"](task, ref, batch, rng)
        state, m = steps(task, state, batch, rng)
        for k in ("loss", "grad_norm"):
            np.testing.assert_allclose(float(m[k]), float(m_ref[k]), rtol=1e-5, err_msg=k)
    kernel = state.params["text"]["layer_0"]["ffn"]["inter"]["kernel"]
    assert kernel.sharding.spec == P(None, "data") and not kernel.sharding.is_fully_replicated
    got, exp = _flat(jax.device_get(state.params)), _flat(jax.device_get(ref.params))
    # Adam divides by sqrt(v): where a gradient is ~0 the other reduction order can move a
    # parameter by a few 1e-6 (seen: 3 of 1,024 in one kernel); 1e-5 is 1/300 of one step's lr
    for k in exp:
        np.testing.assert_allclose(got[k], exp[k], rtol=1e-4, atol=1e-5, err_msg=k)
    # a fresh sharded init places its params by the same rules
    fresh = steps.init(jax.random.key(0))
    emb = fresh.params["text"]["embeddings"]["word_embeddings"]["embedding"]
    assert emb.sharding.spec == P(None, "data")
    assert {s.data.shape for s in emb.addressable_shards} == {(30522, 4)}


@pytest.mark.slow  # 25 s on 2 cores: out of the default suite for CI's 10 minutes
def test_fsdp_rules_split_the_full_model_over_8_devices():
    """configs/r2r_pretrain.py:sharding=fsdp at full size, by eval_shape only: the big tables
    and kernels split 8 ways, what stays whole (biases, LayerNorms, small tables) is under
    0.2% of the parameters."""
    cfg = config_lib.load_config("configs/r2r_pretrain.py:sharding=fsdp")
    model = M.from_config(cfg)
    mesh = parallel.make_mesh(cfg)
    shapes = traverse_util.flatten_dict(M.param_shapes(model, cfg), sep="/")
    sh = traverse_util.flatten_dict(state_lib.state_shardings(cfg, model, mesh).params, sep="/")
    want = {
        "text/embeddings/word_embeddings/embedding": P(None, "data"),  # (30522, 768)
        "text/embeddings/position_embeddings/embedding": P(None, "data"),  # (512, 768)
        "text/layer_0/ffn/inter/kernel": P(None, "data"),  # (768, 3072)
        "pano/img_embed/dense/kernel": P(None, "data"),  # (512, 768)
        "topo/step_embeddings/embedding": P(None, "data"),  # (100, 768): 8 does not divide 100
        "topo/pos_embed/dense/kernel": P(),  # (7, 768): 5,376 < 65,536 elements
        "mlm_head/bias": P(),  # (30522,)
    }
    for name, spec in want.items():
        assert sh[name].spec == spec, name
    whole = sum(int(np.prod(shapes[k].shape)) for k in shapes if sh[k].spec == P())
    total = sum(int(np.prod(v.shape)) for v in shapes.values())
    assert total == 238_831_719 and whole < 2e-3 * total, whole  # seen: 421,479


# ---- ckpt.init: a state dict with the real LXMERT key names and the tiny config's shapes ----
_TO_LXMERT = (
    ("embeddings.", "module.bert.embeddings."),
    ("lang_encoder.layer.", "module.bert.encoder.layer."),
    ("global_encoder.encoder.x_layers.", "module.bert.encoder.x_layers."),
    ("mlm_head.predictions.", "module.cls.predictions."),
)


def _lxmert_like(cfg, model, seed):
    """Random params -> the authors' names -> LXMERT's (model_LXRT.pth) names, plus two keys
    LXMERT has and we do not use. Every name is checked against the frozen real key list."""
    rng = np.random.default_rng(seed)
    shapes = traverse_util.flatten_dict(M.param_shapes(model, cfg))
    donor = traverse_util.unflatten_dict(
        {k: rng.standard_normal(v.shape).astype(np.float32) for k, v in shapes.items()}
    )
    sd = {}
    for name, value in convert.to_torch(donor, layout="canonical").items():
        for ours, theirs in _TO_LXMERT:
            if name.startswith(ours):
                sd[theirs + name[len(ours) :]] = value
    sd["module.bert.pooler.dense.weight"] = rng.standard_normal((32, 32)).astype(np.float32)
    sd["module.answer_head.logit_fc.0.bias"] = np.zeros(64, np.float32)
    real = {
        line.split()[0]
        for line in (DATA / "lxmert_keys.txt").read_text().splitlines()
        if line.strip() and not line.startswith("#")
    }
    assert set(sd) <= real, sorted(set(sd) - real)[:5]
    assert any(".x_layers.0.visual_attention.att.query.weight" in k for k in sd)
    return donor, sd


@pytest.fixture(scope="module")
def lxmert_init(run8, tmp_path_factory):
    """The train state made with ``ckpt.init`` = an LXMERT-layout ``.npz``, and its source."""
    cfg = run8["cfg"]
    donor, sd = _lxmert_like(cfg, run8["model"], 5)
    path = tmp_path_factory.mktemp("lxmert") / "model_LXRT.npz"
    np.savez(path, **sd)
    with cfg.unlocked():
        cfg.ckpt.init = str(path)
    try:
        state = state_lib.init_train_state(
            cfg,
            run8["model"],
            run8["mesh"],
            jax.random.key(0),
            run8["steps"].tx,
            run8["steps"].shardings,
        )
    finally:
        with cfg.unlocked():
            cfg.ckpt.init = ""
    return state, _flat(donor)


def test_ckpt_init_converts_an_lxmert_state_dict(run8, lxmert_init):
    state, want = lxmert_init
    got, fresh = _flat(jax.device_get(state.params)), _flat(run8["init"].params)
    loaded = [k for k in got if k.startswith(("text/", "mlm_head/"))]
    assert len(loaded) > 20
    for k in loaded:  # language side and MLM head from the file
        np.testing.assert_array_equal(got[k], want[k], err_msg=k)
    crossed = 0
    for k in got:  # LXMERT's cross-modal layers fill the layers of BOTH map encoders
        if re.match(r"(topo|metric)/layer_0/(cross|lang_attn|visn_attn|lang_ffn|visn_ffn)/", k):
            np.testing.assert_array_equal(got[k], want["topo/" + k.split("/", 1)[1]], err_msg=k)
            crossed += 1
    assert crossed == 2 * 42  # 42 tensors per cross-modal layer, as LXMERT's x_layers
    kept = [
        k
        for k in got
        if (k.startswith(("pano/", "global_sap/", "msi_head/", "sap_fuse/")) or "/pos_embed/" in k)
        and not k.startswith("msi_head/out/")
    ]
    assert len(kept) > 20
    for k in kept:  # what LXMERT lacks stays at the fresh init
        np.testing.assert_array_equal(got[k], fresh[k], err_msg=k)
    assert int(state.step) == 0
    moments = jax.tree.leaves(jax.tree.map(np.asarray, state.opt_state))
    assert all(not np.any(x) for x in moments if x.ndim)  # a fresh optimiser state
    leaf = state.params["text"]["layer_0"]["attn"]["query"]["kernel"]
    assert (
        leaf.sharding
        == run8["steps"].shardings.params["text"]["layer_0"]["attn"]["query"]["kernel"]
    )


def test_ckpt_init_keeps_the_fresh_msi_head(run8, lxmert_init):
    got, fresh = _flat(jax.device_get(lxmert_init[0].params)), _flat(run8["init"].params)
    for k in ("msi_head/out/kernel", "msi_head/out/bias"):
        np.testing.assert_array_equal(got[k], fresh[k], err_msg=k)


def test_ckpt_init_missing_file_fails_first(run8, tmp_path):
    cfg = _cfg(f"ckpt.init={tmp_path / 'absent.npz'}")
    with pytest.raises(DataError, match="ckpt.init=.*absent.npz.*not found"):
        state_lib.init_train_state(
            cfg,
            run8["model"],
            run8["mesh"],
            jax.random.key(0),
            run8["steps"].tx,
            run8["steps"].shardings,
        )
