"""Config loading: variants, overrides, locking, validation, JSON round trip, sweeps."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from bevbert_jax import config_lib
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
