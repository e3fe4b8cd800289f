"""Config loading: variants, overrides, locking, validation, JSON round trip, sweeps."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from bevbert_jax import testing
from bevbert_jax.config import load as config_lib
from bevbert_jax.errors import ConfigError
from bevbert_jax.main import main

ROOT = Path(__file__).resolve().parents[1]


def test_variant_and_override_and_references():
    c = config_lib.load_config(
        "configs/tiny.py:kappa=2", ["model.hidden_size=64", "maps.map_scale=9"]
    )
    assert c.maps.kappa == 2
    assert c.model.hidden_size == 64
    # map scale is one fact: the model sees the maps' value
    assert c.model.map_scale == 9
    assert c.data.max_instr_len == c.model.max_text_len == 24


def test_packaged_name_resolves_like_path():
    a = config_lib.to_json_dict(config_lib.load_config("tiny"))
    b = config_lib.to_json_dict(config_lib.load_config("configs/tiny.py"))
    assert a == b


def test_unknown_key_lists_valid_keys():
    with pytest.raises(ConfigError) as e:
        config_lib.load_config("tiny", ["maps.kapa=1"])
    assert "maps.kapa" in str(e.value) and "maps.kappa" in str(e.value)


def test_locked_against_new_attributes():
    c = config_lib.load_config("tiny")
    with pytest.raises(AttributeError):
        c.maps.new_field = 3


def test_types_are_kept():
    c = config_lib.load_config(
        "tiny",
        [
            "maps.cell_size=1",
            "model.remat=true",
            "tasks.names=('mlm','hsap')",
            "tasks.ratios=(1,1)",
        ],
    )
    assert isinstance(c.maps.cell_size, float) and c.maps.cell_size == 1.0
    assert c.model.remat is True
    assert tuple(c.tasks.names) == ("mlm", "hsap")
    with pytest.raises(ConfigError, match="integer"):
        config_lib.load_config("tiny", ["maps.kappa=one"])


def test_a_sequence_field_takes_a_sequence_or_one_bare_entry():
    # one bare entry is the one-entry tuple, as a bare name is
    c = config_lib.load_config("tiny", ["tasks.names=hsap", "tasks.ratios=3"])
    assert c.tasks.names == ("hsap",) and c.tasks.ratios == (3,)
    # a mapping or a boolean is not a sequence: one ConfigError naming the flag (was a TypeError)
    for bad in ("tasks.names={'a': 1}", "tasks.ratios=True", "tasks.ratios=None"):
        with pytest.raises(ConfigError, match=r"--config\.tasks\.\w+: expected a sequence"):
            config_lib.load_config("tiny", [bad])


@pytest.mark.parametrize(
    "override,needle",
    [
        ("maps.map_scale=8", "odd"),
        ("model.num_heads=3", "divisible"),
        ("tasks.ratios=(1,)", "one entry per task"),
        ("tasks.names=('mlm','bogus','hsap')", "unknown tasks"),
        ("model.map_variant=grid", "map_variant"),
    ],
)
def test_validation_messages(override, needle):
    with pytest.raises(ConfigError, match=needle):
        config_lib.load_config("tiny", [override])


def test_validation_reports_every_problem():
    with pytest.raises(ConfigError) as e:
        config_lib.load_config("tiny", ["maps.map_scale=8", "maps.kappa=-1"])
    assert "map_scale" in str(e.value) and "kappa" in str(e.value)


def test_missing_config_file_names_choices():
    with pytest.raises(ConfigError, match="synthetic"):
        config_lib.load_config("configs/nope.py")


def test_a_config_json_is_refused_as_not_a_python_config(tmp_path):
    path = config_lib.write_config(config_lib.load_config("tiny"), tmp_path / "wd")
    with pytest.raises(ConfigError, match="is not a Python config") as e:
        config_lib.load_config(str(path))
    assert "not found" not in str(e.value)


def test_write_config_json(tmp_path):
    c = config_lib.load_config("tiny")
    path = config_lib.write_config(c, tmp_path / "wd")
    d = json.loads(path.read_text())
    assert d["maps"]["map_scale"] == 7 and d["model"]["hidden_size"] == 32
    assert config_lib.to_json_dict(config_lib.from_json_dict(d)) == d


def test_cli_config_command(tmp_path, capsys):
    assert (
        main(
            [
                "config",
                "--config",
                "configs/tiny.py",
                "--config.maps.kappa=2",
                "--workdir",
                str(tmp_path),
            ]
        )
        == 0
    )
    assert json.loads((tmp_path / "config.json").read_text())["maps"]["kappa"] == 2
    assert main(["config", "--config", "tiny", "--config.maps.bogus=1"]) == 2
    assert "unknown config key" in capsys.readouterr().err


def test_sweep_expands_one_command_per_run():
    out = subprocess.run(
        [
            sys.executable,
            "launch/sweep.py",
            "--config",
            "configs/synthetic.py",
            "--workdir",
            "runs/x",
            "--config.seed=3",
        ],
        capture_output=True,
        text=True,
        check=True,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    ).stdout.splitlines()
    module, _ = config_lib.load_module("configs/synthetic.py")
    runs = []
    module.sweep(lambda **kw: runs.append(kw))
    assert len(out) == len(runs)
    assert all("--config.seed=3" in line and "--workdir runs/x/" in line for line in out)
    assert len({line.split("--workdir ")[1].split()[0] for line in out}) == len(out)


@pytest.mark.parametrize("name", ["r2r_finetune", "rxr_finetune", "reverie_finetune"])
def test_every_finetune_config_has_the_references_finetuning_settings(name):
    """map_nav_src/scripts/run_*.sh: lr 1e-5, feat_dropout 0.4; online GASA on the seen graph."""
    c = config_lib.load_config(f"configs/{name}.py")
    assert c.optim.lr == 1e-5 and c.schedule.warmup_steps == 0
    assert c.model.feat_dropout == 0.4
    assert c.maps.gasa_distances == "partial"
    assert "hsap" in c.tasks.names


# ---- the default config, written down: base_config's blocks must give exactly these ----------

# every key of config/defaults.py's base_config() and its default, as to_json_dict gives them
BASE_CONFIG = {
    "agent.blind": False,
    "agent.eval_episodes": 0,
    "agent.expert": "goal",
    "agent.max_steps": 15,
    "agent.og_weight": 1.0,
    "agent.stop_at_best": True,
    "agent.oracle_stop": True,
    "agent.student": "sample",
    "agent.teacher_weight": 0.2,
    "batch_size": 8,
    "ckpt.async_save": True,
    "ckpt.every": 2000,
    "ckpt.init": "",
    "ckpt.max_to_keep": 3,
    "ckpt.resume": "",
    "data.annotations": "",
    "data.augmentation": "",
    "data.connectivity_dir": "",
    "data.dataset": "synthetic",
    "data.grid_feat_dim": 768,
    "data.make_world": False,
    "data.maps_dir": "",
    "data.max_instr_len": 80,
    "data.num_sem_classes": 40,
    "data.num_workers": 0,
    "data.objects": "",
    "data.observations": "",
    "data.root": "workdirs/world",
    "data.train_splits": ["train"],
    "data.val_splits": ["val_seen", "val_unseen"],
    "data.view_feat_dim": 768,
    "data.vocab": "",
    "demo.baseline_agents": True,
    "demo.episodes_shown": 4,
    "demo.seeds": 3,
    "eval.best_metric": "eval/val_unseen/hsap/fused_acc",
    "eval.best_mode": "max",
    "eval.every": 2000,
    "eval.max_samples": 0,
    "eval.spl": "shortest",
    "eval.splits": ["val_seen", "val_unseen"],
    "log.every": 100,
    "log.progress": True,
    "maps.cell_size": 0.5,
    "maps.gasa_distances": "full",
    "maps.height_threshold": 0.5,
    "maps.kappa": 1,
    "maps.map_scale": 21,
    "maps.max_cands": 16,
    "maps.max_kappa_nodes": 8,
    "maps.max_nodes": 50,
    "maps.max_steps": 16,
    "maps.max_views": 37,
    "maps.view_angle_frame": "agent",
    "maps.metric_in_records": True,
    "mesh.data": -1,
    "mesh.fsdp_min_size": 65536,
    "mesh.model": 1,
    "mesh.param_rules": [[".*", []]],
    "model.angle_feat_dim": 4,
    "model.attention_dropout": 0.1,
    "model.dropout": 0.1,
    "model.dtype": "float32",
    "model.feat_dropout": 0.0,
    "model.fusion": "dynamic",
    "model.gasa": True,
    "model.gasa_max_dist": 30.0,
    "model.grid_feat_dim": 768,
    "model.hidden_size": 768,
    "model.hsap_fusion_rule": "paper",
    "model.intermediate_size": 3072,
    "model.kernels": "auto",
    "model.layer_norm_eps": 1e-12,
    "model.map_scale": 21,
    "model.map_variant": "hybrid",
    "model.mask_unobserved_cells": False,
    "model.max_action_steps": 100,
    "model.max_mlm_predictions": 20,
    "model.max_objects": 20,
    "model.max_position_embeddings": 512,
    "model.max_text_len": 80,
    "model.metric_layers": 4,
    "model.num_heads": 12,
    "model.num_sem_classes": 40,
    "model.obj_feat_dim": 0,
    "model.obj_prob_size": 1000,
    "model.pad_token_id": 0,
    "model.pano_layers": 2,
    "model.remat": False,
    "model.text_layers": 9,
    "model.text_position_offset": 0,
    "model.topo_layers": 4,
    "model.type_vocab_size": 2,
    "model.view_feat_dim": 768,
    "model.vocab_size": 30522,
    "optim.b1": 0.9,
    "optim.b2": 0.98,
    "optim.eps": 1e-06,
    "optim.grad_clip": 5.0,
    "optim.lr": 5e-05,
    "optim.name": "adamw",
    "optim.weight_decay": 0.01,
    "schedule.decay": "linear",
    "schedule.total_steps": 100000,
    "schedule.warmup_steps": 10000,
    "seed": 0,
    "stage": "pretrain",
    "tasks.mlm_mask_prob": 0.15,
    "tasks.hsap_text_repeat": 1,
    "tasks.msi_mask_prob": 0.15,
    "tasks.names": ["mlm", "hsap", "msi"],
    "tasks.ratios": [5, 5, 1],
    "world.feature_dtype": "float16",
    "world.feature_noise": 0.1,
    "world.grid_feat_dim": 768,
    "world.house_max_length": 24.0,
    "world.instructions_per_path": 3,
    "world.max_edge_length": 4.0,
    "world.max_viewpoints": 80,
    "world.path_max_edges": 7,
    "world.path_min_edges": 3,
    "world.paths_per_house": 120,
    "world.reverie_paths_per_house": 12,
    "world.reverie_val_paths_per_house": 6,
    "world.room_max_size": 5.0,
    "world.room_min_size": 2.6,
    "world.rooms_max": 8,
    "world.rooms_min": 5,
    "world.seed": 0,
    "world.train_houses": 48,
    "world.val_instructions_per_path": 1,
    "world.val_paths_per_house": 48,
    "world.val_seen_houses": 12,
    "world.val_unseen_houses": 12,
    "world.view_feat_dim": 768,
    "world.viewpoint_spacing": 1.4,
}

# the keys that share one FieldReference (one value, set through any of them)
BASE_TIES = [
    ["data.grid_feat_dim", "model.grid_feat_dim", "world.grid_feat_dim"],
    ["data.max_instr_len", "model.max_text_len"],
    ["data.num_sem_classes", "model.num_sem_classes"],
    ["data.view_feat_dim", "model.view_feat_dim", "world.view_feat_dim"],
    ["maps.map_scale", "model.map_scale"],
]


def _flat(d, prefix=""):
    for k, v in d.items():
        if isinstance(v, dict):
            yield from _flat(v, f"{prefix}{k}.")
        else:
            yield f"{prefix}{k}", v


def test_base_config_keys_defaults_and_ties():
    from bevbert_jax.config import defaults as base

    c = base.base_config()
    assert dict(_flat(config_lib.to_json_dict(c))) == BASE_CONFIG
    for tied in BASE_TIES:  # setting one key of a tie moves the others
        node, leaf = c, tied[0].split(".")
        for p in leaf[:-1]:
            node = node[p]
        node[leaf[-1]] = 7
        assert [dict(_flat(config_lib.to_json_dict(c)))[k] for k in tied] == [7] * len(tied)
    untied = base.base_config()
    untied.maps.max_nodes = 7
    assert untied.agent.max_steps == 15 and untied.maps.max_steps == 16


# ---- the variant words: one parser for every file ------------------------------------------

CONFIG_FILES = sorted(
    str(p.relative_to(ROOT / "bevbert_jax"))
    for p in (ROOT / "bevbert_jax" / "configs").rglob("*.py")
    if p.stem not in ("__init__", "common", "base")
)
SYNTHETIC_FILES = [f for f in CONFIG_FILES if "_" not in Path(f).stem or "ablations" in f]


def test_every_file_takes_the_shared_words_alike():
    assert "configs/tiny.py" in SYNTHETIC_FILES and "configs/r2r_pretrain.py" not in SYNTHETIC_FILES
    for f in CONFIG_FILES:
        module, _ = config_lib.load_module(f)
        fsdp = module.get_config("sharding=fsdp")
        assert fsdp.mesh.param_rules == ((".*", "fsdp"),), f
        own = module.get_config(None)
        assert module.get_config(f"dataset={own.data.dataset}").to_dict() == own.to_dict(), f
        assert module.get_config(f"stage={own.stage}").to_dict() == own.to_dict(), f
        with pytest.raises(ConfigError, match=rf"{f}:dataset=mars: {f} takes dataset="):
            module.get_config("dataset=mars")
        takes = rf"{f}:sharding=tp: {f} takes sharding=replicate \| fsdp \(or leave it out\)"
        with pytest.raises(ConfigError, match=takes):
            module.get_config("kappa=2,sharding=tp")
        with pytest.raises(ConfigError, match=rf"{f}:stage needs a value"):
            module.get_config("stage")
        if f in SYNTHETIC_FILES:
            for stage in ("pretrain", "finetune"):
                preset = config_lib.to_json_dict(module.get_config(f"stage={stage},world=test"))
                c = module.get_config(f"stage={stage}")
                config_lib.apply_overrides(c, [o.split("=", 1) for o in testing.TINY_WORLD])
                assert preset == config_lib.to_json_dict(c), (f, stage)
        else:
            with pytest.raises(ConfigError, match=rf"{f}:world=test: {f} takes no world= word"):
                module.get_config("world=test")
            other = {"pretrain": "finetune", "finetune": "pretrain"}[own.stage]
            takes = rf"{f}:stage={other}: {f} takes stage={own.stage}$"
            with pytest.raises(ConfigError, match=takes):
                module.get_config(f"stage={other}")


def test_synthetic_and_tiny_share_the_finetuning_and_reverie_overlays():
    for f in ("configs/synthetic.py", "configs/tiny.py"):
        c = config_lib.load_config(f"{f}:dataset=reverie", stage="finetune")
        assert (c.stage, c.data.dataset) == ("finetune", "reverie")
        assert tuple(c.tasks.names) == ("hsap", "og")
        assert c.eval.best_metric == "eval/val_unseen/sr+rgs"
        assert c.model.feat_dropout == 0.0 and c.maps.max_nodes == c.world.max_viewpoints + 1
        assert c.maps.max_steps == c.agent.max_steps  # tied by common.finetune
        takes = rf"{f}:stage=eval: {f} takes stage=pretrain \| finetune \(or leave it out\)"
        with pytest.raises(ConfigError, match=takes):
            config_lib.load_config(f"{f}:stage=eval")
    assert config_lib.load_config("tiny", stage="finetune").agent.max_steps == 6
    assert config_lib.load_config("synthetic", stage="finetune").agent.max_steps == 12
    rev = config_lib.load_config("configs/reverie_finetune.py")
    assert tuple(rev.tasks.names) == ("hsap", "og")
    assert rev.eval.best_metric == "eval/val_unseen/sr+rgs"


def test_config_modules_import_one_way():
    """errors <- config/names <- config/defaults <- config/checks <- config/load <-
    config/overlays, function-local imports counted: no module imports one to its right."""
    import ast

    order = [
        "errors",
        "config.names",
        "config.defaults",
        "config.checks",
        "config.load",
        "config.overlays",
    ]
    for i, name in enumerate(order):
        path = ROOT / "bevbert_jax" / f"{name.replace('.', '/')}.py"
        found = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("bevbert_jax"):
                mod = node.module.removeprefix("bevbert_jax").lstrip(".")
                found |= {f"{mod}.{a.name}".lstrip(".") for a in node.names} | {mod}
        assert not found & set(order[i + 1 :]), (name, sorted(found & set(order[i + 1 :])))


@pytest.mark.parametrize(
    "override, needle",
    [
        ("optim.lr=inf", "expected a finite number, got 'inf'"),
        ("optim.lr=nan", "expected a finite number, got 'nan'"),
        ("optim.lr=-1e999", "expected a finite number"),
        ("batch_size=1e999", "expected an integer, got '1e999'"),
        ("batch_size=nan", "expected an integer, got 'nan'"),
    ],
)
def test_non_finite_numbers_are_refused(override, needle):
    with pytest.raises(ConfigError, match=needle):
        config_lib.load_config("synthetic", [override])
    assert float(config_lib.load_config("synthetic", ["optim.lr=2.5e-4"]).optim.lr) == 2.5e-4
