"""Checkpoints (sharded save/restore, retention, iterator state, config), the resume order and
params-only exports, on small hand-made trees over the 8 fake CPU devices."""

from __future__ import annotations

import json
import math
import os

import jax
import ml_dtypes
import numpy as np
import pytest
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from bevbert_jax import checkpoint as ck
from bevbert_jax import export as export_lib
from bevbert_jax import main as cli
from bevbert_jax.config import load as config_lib
from bevbert_jax.errors import ConfigError, DataError
from bevbert_jax.train import start

# hand-counted: dense kernel 4*3 + bias 3 + emb 16*2
STATE_PARAM_COUNT = 12 + 3 + 32


def make_cfg(**overrides):
    return config_lib.load_config("tiny", {"ckpt.async_save": True, **overrides})


@pytest.fixture(scope="module")
def mesh():
    assert jax.device_count() == 8
    return Mesh(np.array(jax.devices()), ("data",))


def specs():
    """The partition spec of every state leaf: all replicated except ``emb`` (over 'data')."""
    return {
        "params": {"dense": {"kernel": P(), "bias": P()}, "emb": P("data")},
        "opt_state": {
            "mu": {"dense": {"kernel": P(), "bias": P()}, "emb": P("data")},
            "count": P(),
        },
        "step": P(),
    }


def make_state(mesh, seed=0, step=5):
    rng = np.random.default_rng(seed)
    params = {
        "dense": {
            "kernel": rng.normal(size=(4, 3)).astype(np.float32),
            "bias": rng.normal(size=(3,)).astype(np.float32),
        },
        "emb": rng.normal(size=(16, 2)).astype(np.float32),
    }
    host = {
        "params": params,
        "opt_state": {"mu": jax.tree.map(lambda x: x * 0.5 + 1.0, params), "count": np.int32(step)},
        "step": np.int32(step),
    }
    return jax.tree.map(lambda x, s: jax.device_put(x, NamedSharding(mesh, s)), host, specs())


def abstract_of(mesh, state, spec_tree=None):
    """``jax.eval_shape`` of the state with the shardings of ``spec_tree`` attached."""
    shapes = jax.eval_shape(lambda s: s, state)
    return jax.tree.map(
        lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=NamedSharding(mesh, s)),
        shapes,
        spec_tree or specs(),
    )


def save(workdir, cfg, state, steps, data=None):
    with ck.Checkpoints(ck.checkpoint_dir(workdir), cfg) as c:
        for s in steps:
            assert c.save(s, state, data or {"epoch": 0, "index": s}, force=True)


def test_save_restore_sharded_values_and_shardings(tmp_path, mesh):
    cfg = make_cfg()
    state = make_state(mesh)
    assert state["params"]["emb"].addressable_shards[0].data.shape == (2, 2)  # really sharded
    save(tmp_path, cfg, state, [10])
    with ck.Checkpoints(ck.checkpoint_dir(tmp_path)) as c:
        r = c.restore(abstract_of(mesh, state))
    assert r.step == 10
    flat_in = jax.tree_util.tree_leaves_with_path(state)
    flat_out = jax.tree_util.tree_leaves_with_path(r.state)
    assert [k for k, _ in flat_in] == [k for k, _ in flat_out]
    for (path, a), (_, b) in zip(flat_in, flat_out):
        np.testing.assert_array_equal(np.asarray(b), np.asarray(a), err_msg=str(path))
        assert b.dtype == a.dtype, path
        assert b.sharding == a.sharding, path
    assert r.state["params"]["emb"].addressable_shards[0].data.shape == (2, 2)

    # the target's shardings win over the saved ones: emb saved sharded, restored replicated
    other = specs()
    other["params"]["emb"] = P()
    with ck.Checkpoints(ck.checkpoint_dir(tmp_path)) as c:
        r = c.restore(abstract_of(mesh, state, other))
    assert r.state["params"]["emb"].sharding == NamedSharding(mesh, P())
    assert r.state["params"]["emb"].addressable_shards[0].data.shape == (16, 2)
    assert r.state["opt_state"]["mu"]["emb"].addressable_shards[0].data.shape == (2, 2)
    np.testing.assert_array_equal(
        np.asarray(r.state["params"]["emb"]), np.asarray(state["params"]["emb"])
    )


def test_max_to_keep_keeps_the_newest(tmp_path, mesh):
    cfg = make_cfg(**{"ckpt.max_to_keep": 2, "ckpt.every": 1})
    save(tmp_path, cfg, make_state(mesh), [1, 2, 3, 4])
    with ck.Checkpoints(ck.checkpoint_dir(tmp_path)) as c:
        assert c.all_steps() == [3, 4]
        assert c.latest_step() == 4
    on_disk = sorted(int(n) for n in os.listdir(ck.checkpoint_dir(tmp_path)) if n.isdigit())
    assert on_disk == [3, 4]


def test_save_follows_ckpt_every_unless_forced(tmp_path, mesh):
    cfg = make_cfg(**{"ckpt.every": 5, "ckpt.max_to_keep": 0})  # 0: keep all
    state = make_state(mesh)
    with ck.Checkpoints(ck.checkpoint_dir(tmp_path), cfg) as c:
        saved = [s for s in range(1, 12) if c.save(s, state, {"i": s})]
        assert c.save(12, state, {"i": 12}, force=True)
    assert saved == [5, 10]
    with ck.Checkpoints(ck.checkpoint_dir(tmp_path)) as c:
        assert c.all_steps() == [5, 10, 12]


def test_iterator_state_and_config_round_trip(tmp_path, mesh):
    cfg = make_cfg(**{"optim.lr": 0.0025})
    state = make_state(mesh)
    data = {"epoch": 2, "index": 37, "order": [3, 1, 2], "worker": {"count": 0}}
    save(tmp_path, cfg, state, [7], data=data)
    with ck.Checkpoints(ck.checkpoint_dir(tmp_path)) as c:
        r = c.restore(abstract_of(mesh, state))
        saved_cfg = c.restore_config()
    assert r.data_state == data
    assert r.config == saved_cfg
    assert r.config == json.loads(json.dumps(config_lib.to_json_dict(cfg)))
    assert r.config["optim"]["lr"] == 0.0025
    assert config_lib.from_json_dict(r.config).maps.map_scale == 7


def test_data_state_must_be_json(tmp_path, mesh):
    with ck.Checkpoints(ck.checkpoint_dir(tmp_path), make_cfg()) as c:
        with pytest.raises(TypeError, match="iterator state"):
            c.save(1, make_state(mesh), {"rng": np.random.default_rng(0)}, force=True)


def test_different_config_is_refused_naming_the_key(tmp_path, mesh):
    save(tmp_path, make_cfg(), make_state(mesh), [3])
    with ck.Checkpoints(ck.checkpoint_dir(tmp_path)) as c:
        saved = c.restore_config()
    changed = make_cfg(**{"optim.lr": 0.002, "schedule.total_steps": 40})
    with pytest.raises(ConfigError) as e:
        ck.check_same_config(saved, changed)
    msg = str(e.value)
    assert "optim.lr: 0.001 -> 0.002" in msg
    assert "schedule.total_steps" not in msg.split("keys that may change")[0]

    # allowed keys: accepted and reported
    allowed = make_cfg(**{"schedule.total_steps": 40, "log.every": 1, "eval.every": 3})
    diffs = ck.check_same_config(saved, allowed)
    assert diffs == [("eval.every", 10, 3), ("log.every", 5, 1), ("schedule.total_steps", 20, 40)]
    assert ck.check_same_config(saved, make_cfg()) == []
    # a key the saved config lacks is a difference too
    saved_less = json.loads(json.dumps(saved))
    del saved_less["model"]["gasa"]
    with pytest.raises(ConfigError, match=r"model.gasa: <absent> -> true"):
        ck.check_same_config(saved_less, make_cfg())


def test_resumable_keys_name_real_config_keys():
    flat = ck._flatten(config_lib.to_json_dict(make_cfg()))
    for pattern in ck.RESUMABLE_KEYS:
        prefix = pattern[:-2] + "." if pattern.endswith(".*") else None
        assert (pattern in flat) if prefix is None else any(k.startswith(prefix) for k in flat), (
            pattern
        )


def test_resume_order(tmp_path, mesh):
    state = make_state(mesh)
    workdir, other = tmp_path / "run", tmp_path / "other"
    export_dir, state_dict = tmp_path / "export", tmp_path / "lxmert.npz"
    np.savez(state_dict, w=np.zeros(2))
    cfg0 = make_cfg()
    export_lib.export(state, export_dir, cfg0)

    # 4. scratch
    assert start.resume_source(workdir, cfg0) == start.ResumeSource("scratch")
    # 3. params-only init: an export, or a state-dict file
    src = start.resume_source(workdir, make_cfg(**{"ckpt.init": str(export_dir)}))
    assert (src.kind, src.path, src.format) == ("init", export_dir, "export")
    src = start.resume_source(workdir, make_cfg(**{"ckpt.init": str(state_dict)}))
    assert (src.kind, src.path, src.format) == ("init", state_dict, "state_dict")
    # 2. a named full checkpoint beats the init
    save(other, cfg0, state, [4, 8])
    both = make_cfg(**{"ckpt.init": str(export_dir), "ckpt.resume": str(other)})
    src = start.resume_source(workdir, both)
    assert (src.kind, src.path, src.step) == ("checkpoint", ck.checkpoint_dir(other), 8)
    one_step = make_cfg(**{"ckpt.resume": str(ck.checkpoint_dir(other) / "4")})
    assert start.resume_source(workdir, one_step).step == 4
    # 1. the workdir's own latest checkpoint beats everything
    save(workdir, cfg0, state, [2, 3])
    src = start.resume_source(workdir, both)
    assert (src.kind, src.path, src.step) == ("workdir", ck.checkpoint_dir(workdir), 3)


def test_named_sources_that_do_not_exist_are_errors(tmp_path):
    with pytest.raises(DataError, match="ckpt.resume"):
        start.resume_source(tmp_path / "w", make_cfg(**{"ckpt.resume": str(tmp_path / "nope")}))
    with pytest.raises(DataError, match="ckpt.init"):
        start.resume_source(tmp_path / "w", make_cfg(**{"ckpt.init": str(tmp_path / "x.pth")}))
    (tmp_path / "folder").mkdir()
    with pytest.raises(DataError, match="manifest.json"):
        start.resume_source(tmp_path / "w", make_cfg(**{"ckpt.init": str(tmp_path / "folder")}))


def test_export_params_only_fp32_round_trip(tmp_path, mesh):
    cfg = make_cfg()
    state = make_state(mesh, step=9)
    out = export_lib.export(state, tmp_path / "e", cfg)
    assert sorted(os.listdir(out)) == ["config.json", "manifest.json", "params"]
    params, cfg2, manifest = export_lib.load_export(out)
    assert jax.tree.structure(params) == jax.tree.structure(jax.device_get(state["params"]))
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(state["params"])):
        assert isinstance(a, np.ndarray) and a.dtype == np.float32
        np.testing.assert_array_equal(a, np.asarray(b))
    assert manifest["format"] == export_lib.EXPORT_FORMAT
    assert (manifest["step"], manifest["dtype"]) == (9, "float32")
    assert manifest["param_count"] == STATE_PARAM_COUNT
    assert set(manifest["versions"]) >= {"jax", "flax", "orbax-checkpoint", "numpy", "bevbert-jax"}
    assert config_lib.to_json_dict(cfg2) == json.loads(json.dumps(config_lib.to_json_dict(cfg)))

    # restored straight into a sharded target
    target = abstract_of(mesh, state)["params"]
    sharded, _, _ = export_lib.load_export(out, target=target)
    assert sharded["emb"].sharding == NamedSharding(mesh, P("data"))
    np.testing.assert_array_equal(np.asarray(sharded["emb"]), params["emb"])


def test_export_bf16_within_rounding(tmp_path, mesh):
    state = make_state(mesh)
    out = export_lib.export(state, tmp_path / "e", make_cfg(), dtype="bfloat16")
    params, _, manifest = export_lib.load_export(out)
    assert manifest["dtype"] == "bfloat16"
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(state["params"])):
        assert a.dtype == ml_dtypes.bfloat16
        b = np.asarray(b)
        # round to nearest with an 8-bit significand: relative error at most 2**-8
        err = np.abs(a.astype(np.float32) - b)
        assert np.all(err <= 2.0**-8 * np.abs(b)), err.max()
        assert np.any(err > 0)  # it was really cast


def test_export_from_workdir_tiny_model_params_only(tmp_path, mesh):
    from flax import traverse_util

    from bevbert_jax.models import bevbert

    cfg = make_cfg()
    shapes = bevbert.param_shapes(bevbert.from_config(cfg), cfg)
    rng = np.random.default_rng(1)
    params = jax.tree.map(lambda s: rng.normal(size=s.shape).astype(s.dtype), shapes)
    rep = NamedSharding(mesh, P())
    state = jax.device_put(
        {
            "params": params,
            "opt_state": ({"mu": params, "nu": params}, {"count": np.int32(3)}),
            "step": np.int32(3),
        },
        rep,
    )
    save(tmp_path / "w", cfg, state, [3])
    out = export_lib.export(str(tmp_path / "w"), tmp_path / "e")
    loaded, _, manifest = export_lib.load_export(out)
    expected = sum(math.prod(v.shape) for v in traverse_util.flatten_dict(params).values())
    assert manifest["param_count"] == expected
    assert manifest["step"] == 3 and manifest["source"].endswith(os.path.join("checkpoints", "3"))
    flat = traverse_util.flatten_dict(loaded)
    assert set(flat) == set(traverse_util.flatten_dict(params))  # no optimiser state
    k = next(iter(flat))
    np.testing.assert_array_equal(flat[k], traverse_util.flatten_dict(params)[k])
    # nothing of the optimiser is written: the params folder is about the params' size
    size = sum(f.stat().st_size for f in (out / "params").rglob("*") if f.is_file())
    assert size < 1.5 * 4 * expected


def test_an_export_loads_from_a_relative_path(tmp_path, mesh, monkeypatch):
    from flax import traverse_util

    # the demo's default workdir is relative (workdirs/demo); orbax alone finds no metadata there
    save(tmp_path / "w", make_cfg(), make_state(mesh), [3])
    out = export_lib.export(str(tmp_path / "w"), tmp_path / "e")
    monkeypatch.chdir(tmp_path)
    loaded, _, _ = export_lib.load_export("e")
    ref, _, _ = export_lib.load_export(out)
    a, b = traverse_util.flatten_dict(loaded), traverse_util.flatten_dict(ref)
    assert set(a) == set(b) and all(np.array_equal(a[k], b[k]) for k in a)


def test_export_refuses_a_folder_it_did_not_write(tmp_path, mesh):
    state = make_state(mesh)
    out = tmp_path / "e"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    with pytest.raises(DataError, match="not written by bevbert-jax export"):
        export_lib.export(state, out, make_cfg())
    with pytest.raises(DataError, match="not written by bevbert-jax export"):
        export_lib.export(state, out, make_cfg(), overwrite=True)
    assert os.listdir(out) == ["notes.txt"] and (out / "notes.txt").read_text() == "mine"

    # an earlier export: refused without overwrite, replaced with it
    (tmp_path / "e2").mkdir()  # empty folder: fine
    export_lib.export(make_state(mesh, step=1), tmp_path / "e2", make_cfg())
    with pytest.raises(DataError, match="--overwrite"):
        export_lib.export(make_state(mesh, step=2), tmp_path / "e2", make_cfg())
    export_lib.export(make_state(mesh, seed=3, step=2), tmp_path / "e2", make_cfg(), overwrite=True)
    params, _, manifest = export_lib.load_export(tmp_path / "e2")
    assert manifest["step"] == 2
    np.testing.assert_array_equal(
        params["emb"], np.asarray(make_state(mesh, seed=3)["params"]["emb"])
    )
    assert sorted(os.listdir(tmp_path)) == ["e", "e2"]  # no temporary folders left


def test_load_export_errors_name_the_file(tmp_path, mesh):
    out = export_lib.export(make_state(mesh), tmp_path / "e", make_cfg())
    with pytest.raises(DataError, match="not found"):
        export_lib.load_export(tmp_path / "missing")
    m = out / "manifest.json"
    good = m.read_text()
    m.write_text("{not json")
    with pytest.raises(DataError, match=f"{m}.*corrupt"):
        export_lib.load_export(out)
    m.write_text(json.dumps({**json.loads(good), "param_count": 1}))
    with pytest.raises(DataError, match=r"holds 47 parameters but .* says 1"):
        export_lib.load_export(out)
    m.write_text(good)
    (out / "config.json").write_text("")
    with pytest.raises(DataError, match="config.json"):
        export_lib.load_export(out)
    m.unlink()
    with pytest.raises(DataError, match=f"{m} is missing"):
        export_lib.load_export(out)


def test_cli_export(tmp_path, mesh, capsys):
    rc = cli.main(["export", "--workdir", str(tmp_path / "empty"), "--export", str(tmp_path / "e")])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.count("\n") == 1 and "no checkpoint to export" in err, err
    assert not (tmp_path / "e").exists()

    save(tmp_path / "w", make_cfg(), make_state(mesh, step=4), [4])
    rc = cli.main(
        ["export", "--workdir", str(tmp_path / "w"), "--export", str(tmp_path / "e"), "--bf16"]
    )
    assert rc == 0, capsys.readouterr().err
    assert "exported step 4" in capsys.readouterr().out
    params, _, manifest = export_lib.load_export(tmp_path / "e")
    assert manifest["dtype"] == "bfloat16" and params["emb"].dtype == ml_dtypes.bfloat16


def test_a_config_saved_before_a_key_existed_still_loads_and_resumes():
    """An older version's saved config lacks keys added since (agent.blind, the demo group):
    from_json_dict gives them their defaults without changing a saved value, and resuming is
    not refused for them while they keep the default (it is for any other value)."""
    cfg = config_lib.load_config("tiny", ["optim.lr=0.125"])
    old = config_lib.to_json_dict(cfg)
    del old["demo"]
    del old["agent"]["blind"]
    back = config_lib.from_json_dict(old)
    assert back.demo.seeds == 3 and back.agent.blind is False and back.optim.lr == 0.125
    assert ck.check_same_config(old, cfg) == []
    changed = config_lib.load_config("tiny", ["optim.lr=0.125", "agent.blind=True"])
    with pytest.raises(ConfigError, match="agent.blind: <absent> -> true"):
        ck.check_same_config(old, changed)


def test_a_run_from_before_the_reading_keys_resumes():
    """tasks.hsap_text_repeat and world.val_instructions_per_path, added later, at their
    defaults; eval.max_samples may change on resume (it picks validation rows only)."""
    cfg = config_lib.load_config("configs/synthetic.py", [])
    old = config_lib.to_json_dict(cfg)
    del old["tasks"]["hsap_text_repeat"]
    del old["world"]["val_instructions_per_path"]
    del old["eval"]["max_samples"]
    diffs = ck.check_same_config(old, cfg)
    assert diffs == [("eval.max_samples", None, 2048)]
    changed = config_lib.load_config("configs/synthetic.py", ["tasks.hsap_text_repeat=4"])
    with pytest.raises(ConfigError, match="tasks.hsap_text_repeat: <absent> -> 4"):
        ck.check_same_config(old, changed)
