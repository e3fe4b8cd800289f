"""import-checkpoint and export-checkpoint from the command line: a state dict in the authors'
names -> an export -> the same state dict back."""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np
from flax import traverse_util

from bevbert_jax import convert
from bevbert_jax import export as export_lib
from bevbert_jax.config import load as config_lib
from bevbert_jax.main import main
from bevbert_jax.models import bevbert

FROZEN = Path(__file__).parent / "data" / "bevbert_r2r_pretrain_keys.txt"


def _authors_names() -> set[str]:
    lines = FROZEN.read_text().splitlines()
    return {ln.split()[0] for ln in lines if ln.strip() and not ln.startswith("#")}


def test_round_trip_through_the_cli(tmp_path, capsys):
    cfg = config_lib.load_config("configs/tiny.py", [])
    shapes = bevbert.param_shapes(bevbert.from_config(cfg), cfg)
    rng = np.random.default_rng(7)  # values the config's fresh init would not give
    params = jax.tree.map(lambda s: rng.standard_normal(s.shape).astype(s.dtype), shapes)
    sd = convert.to_torch(params, layout="pretrain")
    # every name is one the authors' pre-training model has (the list was written from their
    # model definition, not from our exporter)
    assert set(sd) <= _authors_names()
    pt = tmp_path / "model_step_100.npz"
    np.savez(pt, **sd)
    exp = tmp_path / "exports" / "pt"
    cmd = ["import-checkpoint", "--config", "configs/tiny.py", "--torch-checkpoint", str(pt)]
    # weights trained here with the paper's HSAP rule (the authors' own need --config.model.
    # hsap_fusion_rule=reference, which the import would otherwise ask for)
    cmd += ["--checkpoint-fusion-rule", "paper"]
    assert main([*cmd, "--export", str(exp)]) == 0
    said = capsys.readouterr().out
    assert "0 from the fresh init, 0 checkpoint keys unused" in said
    got, got_cfg, manifest = export_lib.load_export(exp)
    assert manifest["step"] == 0 and got_cfg.model.hidden_size == cfg.model.hidden_size
    flat_in = traverse_util.flatten_dict(params)
    flat_out = traverse_util.flatten_dict(got)
    assert flat_in.keys() == flat_out.keys()
    for k, v in flat_in.items():  # the fresh init (seed 0) would differ from these (seed 7)
        np.testing.assert_array_equal(np.asarray(flat_out[k]), np.asarray(v), err_msg=str(k))
    # a second import refuses to replace the export unless asked
    assert main([*cmd, "--export", str(exp)]) == 2
    assert "export" in capsys.readouterr().err
    back = tmp_path / "back.npz"
    assert main(["export-checkpoint", "--export", str(exp), "--out", str(back)]) == 0
    with np.load(back) as z:
        assert set(z.files) == set(sd)
        for k in sd:
            np.testing.assert_array_equal(z[k], sd[k], err_msg=k)
    assert main(["export-checkpoint", "--export", str(exp), "--out", str(back)]) == 2  # exists


def test_a_missing_checkpoint_is_one_line(tmp_path, capsys):
    rc = main(
        [
            "import-checkpoint",
            "--config",
            "configs/tiny.py",
            "--torch-checkpoint",
            str(tmp_path / "nope.pt"),
            "--export",
            str(tmp_path / "e"),
        ]
    )
    assert rc == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--torch-checkpoint=" in err and "not found" in err
    assert not (tmp_path / "e").exists()


def test_a_checkpoint_of_another_size_is_one_line_naming_file_and_sizes(tmp_path, capsys):
    big = config_lib.load_config("configs/tiny.py", ["model.hidden_size=48"])
    shapes = bevbert.param_shapes(bevbert.from_config(big), big)
    sd = convert.to_torch(jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), shapes), "pretrain")
    pt = tmp_path / "hidden48.npz"
    np.savez(pt, **sd)
    exp = tmp_path / "e"
    cmd = ["import-checkpoint", "--config", "configs/tiny.py", "--torch-checkpoint", str(pt)]
    assert main([*cmd, "--export", str(exp), "--checkpoint-fusion-rule", "paper"]) == 2
    err = capsys.readouterr().err.strip()
    # was: one line per mismatched tensor, the last naming neither the file nor the sizes
    assert len(err.splitlines()) == 1, err
    assert str(pt) in err and "tensors have other shapes" in err
    assert "size 48 where this config has 32 (model.hidden_size)" in err
    assert not exp.exists()
