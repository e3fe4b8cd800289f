"""benchmarks/bench_accelerator.py runs on a CPU at tiny sizes: its rows are measured numbers."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import jax

ROOT = Path(__file__).resolve().parents[1]


def test_accelerator_benchmark_smoke_on_cpu(tmp_path, capsys, monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    sys.modules.pop("bench_accelerator", None)
    import bench_accelerator

    out = tmp_path / "rows.json"
    args = ["--config", "tiny", "--tasks", "msi", "--steps", "1", "--warmup", "0"]
    assert bench_accelerator.main([*args, "--json", str(out)]) == 0
    (row,) = json.loads(out.read_text())
    n = jax.device_count()  # 4 per device, data parallel over all of them
    assert row["task"] == "msi" and row["dtype"] == "float32" and row["batch"] == 4 * n
    assert row["step_s"] > 0 and row["compile_s"] > 0 and row["gflop"] > 0
    assert 0 < row["mfu"] < 1.5  # against this CPU's measured matmul peak
    assert row["kernels_ok"] and row["kernels_gap"] < 1e-4
    assert row["peak_gib"] is None and row["wait_ms"] is None  # CPU, dummy batches: n/a
    text = capsys.readouterr().out
    assert "host CPU:" in text and "bf16:" in text and f"| float32 | msi | {4 * n} |" in text
