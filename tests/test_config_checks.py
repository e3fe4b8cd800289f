"""Config checks that cannot be skipped or lie: every sweep run validates, no check is
skipped by a missing key, the model-only checks run at `config` time, tied values conflict,
and the registry's task table matches what the model's forwards can run."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import jax
import pytest

from bevbert_jax.config import checks as config_checks
from bevbert_jax.config import load as config_lib
from bevbert_jax.config import names as registry
from bevbert_jax.errors import ConfigError
from bevbert_jax.main import main

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = sorted(
    p
    for p in (ROOT / "bevbert_jax" / "configs").glob("*.py")
    if not p.name.startswith("_") and p.stem != "common"
)


def _sweep_module():
    spec = importlib.util.spec_from_file_location("_sweep", ROOT / "launch" / "sweep.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


# ---- 1. every run of every shipped sweep ------------------------------------------------------
@pytest.mark.parametrize(
    "path", [p for p in SHIPPED if "def sweep(" in p.read_text()], ids=lambda p: p.stem
)
def test_every_sweep_run_loads_validates_and_builds_its_model(path):
    from bevbert_jax.models import bevbert

    sweep = _sweep_module()
    cmds = sweep.expand(str(path), "pretrain", "runs/x", [])
    module, _ = config_lib.load_module(str(path))
    runs = []
    module.sweep(lambda **kw: runs.append(kw))
    assert len(cmds) == len(runs) > 0
    for kw in runs:  # and independently of expand: the run's full config and its model
        cfg = config_lib.load_config(str(path), {k: sweep._text(v) for k, v in kw.items()})
        model = bevbert.from_config(cfg)
        runnable = registry.runnable_tasks(model.map_variant, model.has_objects)
        assert set(registry.canonical_tasks(cfg.tasks.names)) <= set(runnable), kw


def test_sweep_fails_before_running_and_names_the_run(tmp_path):
    cfg = tmp_path / "sw.py"
    cfg.write_text(
        "from bevbert_jax.configs import tiny\n"
        "def get_config(arg=None):\n    return tiny.get_config(arg)\n"
        "def sweep(add):\n"
        "    add(**{'maps.kappa': 2})\n"
        "    add(**{'model.map_variant': 'topo'})\n"
    )  # tiny's tasks have msi
    sweep = _sweep_module()
    with pytest.raises(ConfigError) as e:
        sweep.expand(str(cfg), "pretrain", "runs/x", [])
    msg = str(e.value)
    assert "run 2/2 map_variant=topo" in msg and "msi" in msg and "run 1/2" not in msg
    # the extra overrides are part of each run's full config: without msi both runs are valid
    cmds = sweep.expand(
        str(cfg),
        "pretrain",
        "runs/x",
        ["config.tasks.names=('mlm','hsap')", "config.tasks.ratios=(1,1)"],
    )
    assert len(cmds) == 2 and all("--config.tasks.ratios=(1,1)" in c for c in cmds)
    with pytest.raises(ConfigError, match="max_kappa_nodes=0"):
        sweep.expand(str(cfg), "pretrain", "runs/x", ["config.maps.max_kappa_nodes=0"])
    with pytest.raises(ConfigError, match="set maps.kappa, which this run sweeps"):
        sweep.expand(str(cfg), "pretrain", "runs/x", ["config.maps.kappa=1"])
    with pytest.raises(ConfigError, match="contradictory"):
        sweep.expand(
            str(cfg), "pretrain", "runs/x", ["config.model.map_scale=5", "config.maps.map_scale=9"]
        )
    assert sweep.main(["--config", str(cfg), "--workdir", str(tmp_path / "w"), "--run"]) == 2
    assert not (tmp_path / "w").exists()  # nothing ran


# ---- 2. no check can be skipped -----------------------------------------------------------------
def _unlocked_tiny():
    cfg = config_lib.load_config("tiny")
    cfg.unlock()
    return cfg


def test_a_deleted_key_is_reported_not_skipped():
    cfg = _unlocked_tiny()
    del cfg.maps["max_kappa_nodes"]
    cfg.maps.gasa_distances = "bogus"
    with pytest.raises(ConfigError, match="maps.max_kappa_nodes"):
        config_lib.validate(cfg)


def test_a_missing_group_is_one_clear_message():
    cfg = _unlocked_tiny()
    del cfg["world"]
    with pytest.raises(ConfigError) as e:
        config_lib.validate(cfg)
    assert str(e.value).count("\n") == 0 and "no 'world' group" in str(e.value)


def test_a_bug_in_a_check_raises(monkeypatch):
    def buggy(c):
        yield from ()
        raise AttributeError("typo in a check")

    monkeypatch.setitem(config_checks.CHECKS, "maps", buggy)
    with pytest.raises(AttributeError, match="typo"):
        config_lib.validate(config_lib.load_config("tiny", validate_config=False))


@pytest.mark.parametrize(
    "override,needle",
    [
        ("model.num_heads=0", "model.num_heads=0 must be >= 1"),
        ("model.vocab_size=0", "model.vocab_size=0 must be >= 1"),
        ("model.pad_token_id=40000", "pad_token_id"),
        ("model.fusion=mean", "model.fusion='mean'"),
        ("model.hsap_fusion_rule=x", "hsap_fusion_rule"),
        ("model.angle_feat_dim=6", "multiple of 4"),
        ("model.text_position_offset=500", "text_position_offset"),
        ("maps.max_steps=16", "model.max_action_steps=16"),
        ("maps.gasa_distances=bogus", "gasa_distances"),
        ("maps.view_angle_frame=cam", "view_angle_frame"),
        ("world.rooms_min=1", "world.rooms_min=1"),
        ("tasks.names=('nav','masksem','sapp')", "['sapp']"),
    ],
)
def test_config_command_rejects_what_the_model_rejects(override, needle, capsys):
    with pytest.raises(ConfigError) as e:
        config_lib.load_config("tiny", [override])
    msg = str(e.value)
    assert "\n" not in msg and needle in msg, msg  # one line, no crash
    assert main(["config", "--config", "tiny", f"--config.{override}"]) == 2
    assert needle in capsys.readouterr().err


def test_model_checks_live_in_config_checks():
    """from_config runs config_checks' model checks: an exported (un-tied) config whose
    map scales disagree is rejected by both."""
    from bevbert_jax.models import bevbert

    d = config_lib.to_json_dict(config_lib.load_config("tiny"))
    d["model"]["map_scale"] = 9
    cfg = config_lib.from_json_dict(d)
    with pytest.raises(ConfigError, match="model.map_scale=9 != maps.map_scale=7"):
        config_lib.validate(cfg)
    with pytest.raises(ConfigError, match="model.map_scale=9 != maps.map_scale=7"):
        bevbert.from_config(cfg)
    with pytest.raises(ConfigError, match="has og, which needs .*objects"):
        bevbert.from_config(
            config_lib.load_config("tiny", ["model.map_variant=metric"]), tasks=("hsap", "og")
        )


def test_tied_overrides_conflict_unless_equal():
    with pytest.raises(ConfigError) as e:
        config_lib.load_config("tiny", ["model.map_scale=11", "maps.map_scale=31"])
    assert "model.map_scale=11" in str(e.value) and "maps.map_scale=31" in str(e.value)
    c = config_lib.load_config("tiny", ["model.map_scale=11", "maps.map_scale=11"])
    assert c.model.map_scale == c.maps.map_scale == 11
    with pytest.raises(ConfigError, match="model.max_text_len=20.*data.max_instr"):
        config_lib.load_config("tiny", ["model.max_text_len=20", "data.max_instr_len=22"])
    # the same key twice: the later value wins, and a later unrelated key does not trip
    c = config_lib.load_config(
        "tiny", ["maps.map_scale=9", "maps.map_scale=11", "maps.cell_size=1"]
    )
    assert c.model.map_scale == 11


# ---- one owner per fact: the task table matches the model's forwards ---------------------------
@pytest.mark.parametrize("variant", registry.MAP_VARIANTS)
@pytest.mark.parametrize("objects", [False, True])
def test_runnable_tasks_match_the_model(variant, objects):
    from bevbert_jax.models import bevbert

    over = {"model.map_variant": variant}
    if objects:
        over.update({"model.obj_feat_dim": 8, "model.obj_prob_size": 5})
    runnable = registry.runnable_tasks(variant, objects)
    cfg = config_lib.load_config("tiny", over, validate_config=False)
    model = bevbert.from_config(cfg, tasks=runnable)
    shapes = bevbert.param_shapes(model, cfg)
    example = jax.eval_shape(lambda: bevbert.init_batch(cfg, 1, tasks=registry.TASKS))
    for task in registry.TASKS:
        run = lambda p, x, t=task: model.apply({"params": p}, x, t)
        if task in runnable:
            jax.eval_shape(run, shapes, example)
        else:
            with pytest.raises(ValueError):
                jax.eval_shape(run, shapes, example)
    for alias, task in registry.TASK_ALIASES.items():
        assert registry.canonical_task(alias) == task


def test_a_training_stage_reads_one_train_split():
    cfg = config_lib.load_config("tiny")
    assert config_checks.one_train_split(cfg, "pre-training") == str(cfg.data.train_splits[0])
    for splits in ((), ("train", "aug")):
        cfg.data.train_splits = splits
        with pytest.raises(ConfigError, match=r"train_splits=.*fine-tuning reads one training"):
            config_checks.one_train_split(cfg, "fine-tuning")
