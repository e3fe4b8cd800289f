"""Training logs: metrics.jsonl rows and resume, process-0-only writes, TensorBoard event files
read back, the non-finite check, compile times logged once, the progress bar from a resume step."""

from __future__ import annotations

import io
import json
import logging
import math
import re
import time
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bevbert_jax import logs


def _strict_json(line: str) -> dict:
    def no_constants(name):
        raise AssertionError(f"non-standard JSON constant {name} in {line!r}")

    return json.loads(line, parse_constant=no_constants)


def _lines(workdir) -> list[str]:
    return (workdir / "metrics.jsonl").read_text().splitlines()


def test_metrics_jsonl_rows_are_json_with_step_and_keys(tmp_path):
    w = logs.MetricsWriter(tmp_path, enabled=True, tensorboard=False)
    w.write(10, {"train/mlm/loss": 2.5, "perf/examples_per_sec": np.float32(123.25)})
    w.write(20, {"eval/val_seen/mlm_acc": jnp.asarray(0.75), "train/hsap/loss": 1})
    # Flushed on each write: readable while the writer is still open.
    rows = [_strict_json(line) for line in _lines(tmp_path)]
    assert rows == [
        {"step": 10, "train/mlm/loss": 2.5, "perf/examples_per_sec": 123.25},
        {"step": 20, "eval/val_seen/mlm_acc": 0.75, "train/hsap/loss": 1.0},
    ]
    assert isinstance(rows[0]["step"], int)
    w.close()


def test_non_finite_values_are_strict_json_strings(tmp_path):
    with logs.MetricsWriter(tmp_path, enabled=True, tensorboard=False) as w:
        w.write(1, {"a": float("nan"), "b": float("inf"), "c": -np.inf})
    (row,) = [_strict_json(line) for line in _lines(tmp_path)]
    assert row == {"step": 1, "a": "nan", "b": "inf", "c": "-inf"}
    (back,) = logs.read_metrics(tmp_path)
    assert math.isnan(back["a"]) and back["b"] == math.inf and back["c"] == -math.inf


def test_writer_rejects_step_key_and_non_scalars(tmp_path):
    with logs.MetricsWriter(tmp_path, enabled=True, tensorboard=False) as w:
        with pytest.raises(ValueError, match="reserved"):
            w.write(1, {"step": 3})
        with pytest.raises(ValueError, match="scalar"):
            w.write(1, {"train/mlm/loss": np.ones(2)})
    assert _lines(tmp_path) == []


def test_resumed_writer_appends_without_losing_lines(tmp_path):
    with logs.MetricsWriter(tmp_path, enabled=True) as w:
        for step in (1, 2, 3):
            w.write(step, {"train/mlm/loss": float(step)})
    with logs.MetricsWriter(tmp_path, enabled=True) as w:
        w.write(4, {"train/mlm/loss": 4.0})
    assert [r["step"] for r in logs.read_metrics(tmp_path)] == [1, 2, 3, 4]
    assert [r["train/mlm/loss"] for r in logs.read_metrics(tmp_path)] == [1.0, 2.0, 3.0, 4.0]


def test_torn_last_line_is_ended_before_appending(tmp_path):
    with logs.MetricsWriter(tmp_path, enabled=True, tensorboard=False) as w:
        w.write(1, {"x": 1.0})
    with open(tmp_path / "metrics.jsonl", "a") as f:
        f.write('{"step": 2, "x": ')  # a run killed mid-write
    with logs.MetricsWriter(tmp_path, enabled=True, tensorboard=False) as w:
        w.write(2, {"x": 2.0})
    lines = _lines(tmp_path)
    assert len(lines) == 3 and _strict_json(lines[-1]) == {"step": 2, "x": 2.0}
    assert logs.read_metrics(tmp_path) == [{"step": 1, "x": 1.0}, {"step": 2, "x": 2.0}]


def test_other_processes_write_nothing(tmp_path, monkeypatch):
    workdir = tmp_path / "W"
    monkeypatch.setattr(jax, "process_index", lambda: 1)
    w = logs.MetricsWriter(workdir)  # the default: process 0 only
    assert not w.enabled
    w.write(1, {"train/mlm/loss": 1.0})
    w.close()
    assert not workdir.exists()
    # The same default on process 0 writes.
    monkeypatch.setattr(jax, "process_index", lambda: 0)
    with logs.MetricsWriter(workdir) as w:
        w.write(1, {"train/mlm/loss": 1.0})
    assert len(_lines(workdir)) == 1


def test_event_files_read_back(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    values = {
        1: {"train/mlm/loss": 2.123456789, "perf/examples_per_sec": 100.5},
        2: {"train/mlm/loss": 1.987654321},
        5: {"eval/val_unseen/hsap_acc": 0.3333333333},
    }
    with logs.MetricsWriter(tmp_path, enabled=True) as w:
        for step in (1, 2):
            w.write(step, values[step])
    with logs.MetricsWriter(tmp_path, enabled=True) as w:  # a resumed run: a second event file
        w.write(5, values[5])
    assert len(list((tmp_path / "tensorboard").glob("events.out.tfevents.*"))) == 2

    acc = EventAccumulator(str(tmp_path / "tensorboard"))
    acc.Reload()
    assert sorted(acc.Tags()["scalars"]) == sorted(
        ["train/mlm/loss", "perf/examples_per_sec", "eval/val_unseen/hsap_acc"]
    )
    expected: dict[str, list[tuple[int, float]]] = {}
    for step, row in values.items():
        for tag, v in row.items():
            expected.setdefault(tag, []).append((step, v))
    for tag, points in expected.items():
        got = acc.Scalars(tag)
        assert [e.step for e in got] == [s for s, _ in points]
        for e, (_, v) in zip(got, points):
            assert e.value == pytest.approx(v, rel=2**-23)  # stored as float32
            assert abs(e.wall_time - time.time()) < 600


def test_resumed_event_file_replaces_steps_after_the_checkpoint(tmp_path, monkeypatch):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    from tensorboard.summary.writer import event_file_writer

    # Event files are read in name order, and names start with the creation second: give the
    # resumed run a later one, as a real restart has.
    for run, (start, steps) in enumerate(
        [(0, {1: 1.0, 2: 2.0, 3: 3.0, 4: 4.0}), (2, {3: 30.0, 5: 50.0})]
    ):
        fake_now = 1_700_000_000 + 100 * run
        clock = types.SimpleNamespace(time=lambda now=fake_now: now)
        monkeypatch.setattr(event_file_writer, "time", clock)
        with logs.MetricsWriter(tmp_path, enabled=True, start_step=start) as w:
            for step, loss in steps.items():
                w.write(step, {"train/mlm/loss": loss})
    acc = EventAccumulator(str(tmp_path / "tensorboard"))
    acc.Reload()
    assert [(e.step, e.value) for e in acc.Scalars("train/mlm/loss")] == [
        (1, 1.0),
        (2, 2.0),
        (3, 30.0),
        (5, 50.0),
    ]
    # metrics.jsonl keeps everything (append-only).
    assert [r["step"] for r in logs.read_metrics(tmp_path)] == [1, 2, 3, 4, 3, 5]


def test_check_finite_passes_finite_values():
    logs.check_finite(
        {
            "loss": 1.5,
            "acc": np.float32(0.25),
            "per_token": np.ones((2, 3)),
            "count": np.int32(7),
            "jax": jnp.asarray([0.0, -1e30]),
        },
        step=3,
        task="mlm",
        sample_ids=["a", "b"],
    )


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_check_finite_raises_naming_step_task_and_ids(bad):
    per_token = np.ones((2, 3), np.float32)
    per_token[1, 2] = bad
    with pytest.raises(logs.NonFiniteLoss) as info:
        logs.check_finite(
            {"loss": 1.0, "per_token": per_token},
            step=1234,
            task="hsap",
            sample_ids=np.array(["r2r_17_0", "r2r_99_2"]),
        )
    err = info.value
    assert isinstance(err, RuntimeError)
    msg = str(err)
    assert "step 1234" in msg and "'hsap'" in msg
    assert "r2r_17_0" in msg and "r2r_99_2" in msg
    assert "per_token=" + str(bad) in msg and "loss=" not in msg
    assert (err.step, err.task, err.sample_ids) == (1234, "hsap", ["r2r_17_0", "r2r_99_2"])


def test_check_finite_caps_ids_in_message_but_keeps_them_all():
    ids = np.arange(1000)
    with pytest.raises(logs.NonFiniteLoss) as info:
        logs.check_finite({"loss": jnp.nan}, step=5, task="msi", sample_ids=ids)
    assert info.value.sample_ids == list(range(1000))
    msg = str(info.value)
    assert "63" in msg and ", 64," not in msg and "(936 more)" in msg


def test_compile_time_logged_once_per_task(tmp_path, caplog):
    calls = []

    @jax.jit
    def step(x):
        return x * 2.0

    def slow_first(x):
        calls.append(x)
        if len(calls) == 1:
            time.sleep(0.05)
        return step(x)

    with logs.MetricsWriter(tmp_path, enabled=True, tensorboard=False) as w:
        clog = logs.CompileLog(w)
        with caplog.at_level(logging.INFO, logger="bevbert_jax.logs"):
            for i in range(5):
                out = clog.timed_call("mlm", slow_first, jnp.float32(i), step=i + 1)
                assert float(out) == 2.0 * i
            for i in range(3):
                clog.timed_call("hsap", step, jnp.float32(i), step=10 + i)
            assert clog.record("msi", 12.34, step=20) is True
            assert clog.record("msi", 99.0, step=21) is False
            assert clog.record("mlm", 99.0, step=22) is False

    messages = [r.getMessage() for r in caplog.records if r.name == "bevbert_jax.logs"]
    assert len(messages) == 3
    assert re.fullmatch(r"compiled mlm step in \d+\.\d s", messages[0])
    assert re.fullmatch(r"compiled hsap step in \d+\.\d s", messages[1])
    assert messages[2] == "compiled msi step in 12.3 s"
    assert clog.seconds["mlm"] >= 0.05 and clog.seconds["msi"] == 12.34

    rows = logs.read_metrics(tmp_path)
    assert [(r["step"], sorted(r)) for r in rows] == [
        (1, ["perf/compile_seconds/mlm", "step"]),
        (10, ["perf/compile_seconds/hsap", "step"]),
        (20, ["perf/compile_seconds/msi", "step"]),
    ]
    assert rows[0]["perf/compile_seconds/mlm"] == clog.seconds["mlm"]
    assert rows[2]["perf/compile_seconds/msi"] == 12.34


class _FakeTTY(io.StringIO):
    def isatty(self):
        return True


def test_progress_counts_from_the_resume_step():
    out = io.StringIO()
    bar = logs.Progress(400, start_step=300, force=True, file=out)
    assert bar.drawing and (bar.n, bar.total) == (300, 400)
    assert (bar._bar.n, bar._bar.total) == (300, 400)
    bar.update(310, examples_per_sec=12.5, loss=np.float32(1.25))
    bar.update(320, examples_per_sec=13.0, loss=0.5)
    assert (bar.n, bar._bar.n) == (320, 320)
    bar.close()
    text = out.getvalue()
    assert "320/400" in text and "13.0 ex/s" in text and "loss 0.5000" in text
    with pytest.raises(ValueError, match="backwards"):
        bar.update(319)
    with pytest.raises(ValueError, match="start_step"):
        logs.Progress(10, start_step=11)


def test_progress_does_not_draw_off_tty_when_disabled_or_off_process_zero(monkeypatch):
    for stream, enabled in ((io.StringIO(), None), (_FakeTTY(), False)):
        bar = logs.Progress(50, start_step=20, enabled=enabled, file=stream)
        assert not bar.drawing
        bar.update(30, examples_per_sec=1.0, loss=1.0)
        assert (bar.n, bar.total) == (30, 50)  # still counted
        bar.close()
        assert stream.getvalue() == ""
    assert logs.progress_enabled(True, _FakeTTY())
    with logs.Progress(50, file=_FakeTTY()) as bar:
        assert bar.drawing
    monkeypatch.setattr(jax, "process_index", lambda: 1)
    assert not logs.progress_enabled(True, _FakeTTY())
    with logs.Progress(50, file=_FakeTTY()) as bar:
        assert not bar.drawing
