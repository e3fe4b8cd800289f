"""benchmarks/learning_curve.py: the HSAP samples of a step and the merged table, by hand."""

import importlib.util
import json
import sys
from pathlib import Path

from bevbert_jax.config import load as config_lib

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("_lc", ROOT / "benchmarks/learning_curve.py")
lc = importlib.util.module_from_spec(spec)
sys.modules["_lc"] = lc
spec.loader.exec_module(lc)


def test_hsap_samples_count_the_hsap_steps():
    only = config_lib.load_config("tiny", {"tasks.names": ("hsap",), "tasks.ratios": (1,)})
    assert lc.hsap_samples(only, 10) == 10 * int(only.batch_size)
    none = config_lib.load_config("tiny", {"tasks.names": ("mlm", "hsap"), "tasks.ratios": (1, 0)})
    assert lc.hsap_samples(none, 10) == 0


def _row(step, sr):
    return dict(
        step=step, hsap_samples=16 * step, sr_text=sr, sr_text_se=0.02, sr_blind=0.1,
        sr_blind_se=0.01, margin=sr - 0.1, margin_se=0.015, fused=0.6, shuffled=0.55,
    )  # fmt: skip


def test_rows_of_two_parts_merge_by_step(tmp_path, capsys):
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    a.write_text(json.dumps([_row(800, 0.2), _row(1600, 0.25)]))
    b.write_text(json.dumps([_row(1600, 0.3), _row(2400, 0.35)]))  # 1600 again: b's wins
    assert lc.main(["--run", str(tmp_path), "--rows", str(a), str(b)]) == 0
    out = capsys.readouterr().out.splitlines()
    body = [line for line in out if line.startswith("| ") and line[2].isdigit()]
    assert [line.split(" | ")[0] for line in body] == ["| 800", "| 1600", "| 2400"]
    assert body[1] == (
        "| 1600 | 25600 | 30.0 ± 2.0 | 10.0 ± 1.0 | +20.0 ± 1.5 | 0.600 | 0.550 | +0.050 |"
    )
