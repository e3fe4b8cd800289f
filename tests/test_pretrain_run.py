"""The pre-training entry point end to end on a tiny world: it makes its data, trains, logs,
checkpoints, resumes exactly where it stopped, refuses another config, and exports."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest

from bevbert_jax import logs, testing
from bevbert_jax.config import load as config_lib
from bevbert_jax.main import main

WORLD = [
    *testing.TINY_WORLD,
    "maps.max_kappa_nodes=8",
    "batch_size=8",
    "schedule.warmup_steps=1",
    "log.every=1",
    "log.progress=False",
    "ckpt.every=3",
    "eval.every=100",
    "optim.lr=1e-3",
    # two of the three tasks (the train steps' own tests cover MLM): fewer compilations
    "tasks.names=('hsap', 'msi')",
    "tasks.ratios=(1, 1)",
    "eval.splits=('val_unseen',)",
]


def _args(root, workdir, total, *extra):
    return [
        "pretrain",
        "--config",
        "tiny",
        "--workdir",
        str(workdir),
        *[f"--config.{o}" for o in WORLD],
        f"--config.data.root={root / 'world'}",
        f"--config.schedule.total_steps={total}",
        *extra,
    ]


def _losses(workdir) -> dict[int, tuple[str, float]]:
    out = {}
    for row in logs.read_metrics(workdir):
        for k, v in row.items():
            if k.startswith("train/") and k.endswith("/loss"):
                out[row["step"]] = (k, float(v))
    return out


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """One run, killed during step 6 (after the checkpoint of step 3, with steps 1-5 logged),
    then started again: it makes the world and its maps first, and the resumed run recomputes
    steps 4 and 5, whose losses the killed run had logged."""
    root = tmp_path_factory.mktemp("pretrain")
    from bevbert_jax.pretrain import input as input_lib

    real = input_lib.TrainPipeline.__next__

    def interrupted(self):
        batch = real(self)
        if batch.step == 5:  # 0-based: the 6th step
            raise KeyboardInterrupt
        return batch

    input_lib.TrainPipeline.__next__ = interrupted
    try:
        assert main(_args(root, root / "whole", 6)) == 130
    finally:
        input_lib.TrainPipeline.__next__ = real
    killed = _losses(root / "whole")
    kept = sorted(
        int(p.name) for p in (root / "whole" / "checkpoints").iterdir() if p.name.isdigit()
    )
    assert main(_args(root, root / "whole", 6)) == 0  # resumes at step 3
    return dict(root=root, killed=killed, kept=kept)


def test_the_run_makes_its_data_and_leaves_logs_and_checkpoints(runs):
    root = runs["root"]
    assert (root / "world" / "world.json").is_file()
    for split in ("train", "val_unseen"):
        manifest = json.loads((root / "world" / "maps" / split / "manifest.json").read_text())
        assert manifest["complete"]
    assert not (root / "world" / "maps" / "val_seen").exists()  # eval.splits leaves it out
    w = root / "whole"
    steps = sorted(int(p.name) for p in (w / "checkpoints").iterdir() if p.name.isdigit())
    assert steps[-1] == 6 and set(steps) <= {3, 6}
    rows = logs.read_metrics(w)
    logged = [r["step"] for r in rows if any(k.startswith("train/") for k in r)]
    assert logged == [1, 2, 3, 4, 5, 4, 5, 6]  # the killed run's 1-5, the resumed run's 4-6
    assert any(k.startswith("eval/val_unseen/") for r in rows for k in r)  # eval at the end
    assert list((w / "tensorboard").iterdir())
    saved = json.loads((w / "config.json").read_text())
    assert saved["schedule"]["total_steps"] == 6


def test_a_resumed_run_continues_with_the_same_losses(runs):
    killed, resumed = runs["killed"], _losses(runs["root"] / "whole")
    assert runs["kept"] == [3]  # the kill left the checkpoint of step 3 only
    assert sorted(killed) == [1, 2, 3, 4, 5] and sorted(resumed) == [1, 2, 3, 4, 5, 6]
    for step in (4, 5):  # trained again from the checkpoint of step 3
        (task_a, a), (task_b, b) = killed[step], resumed[step]
        assert task_a == task_b, step  # the task follows from (seed, step) alone
        np.testing.assert_allclose(b, a, rtol=2e-5, err_msg=f"step {step}")
    # the steps differ from one another, so equal losses are not a constant
    assert len({round(v, 4) for _, v in resumed.values()}) > 3


@pytest.mark.slow  # about 45 s on 2 cores: it trains on past the fixture's run
def test_a_larger_total_steps_continues_the_run(runs, capsys):
    assert main(_args(runs["root"], runs["root"] / "extended", 3)) == 0
    capsys.readouterr()
    assert main(_args(runs["root"], runs["root"] / "extended", 5)) == 0
    out = capsys.readouterr().out
    assert "step 3" in out and "total_steps: 3 -> 5" in out
    assert sorted(_losses(runs["root"] / "extended")) == [1, 2, 3, 4, 5]


def test_a_restart_with_another_config_is_refused_naming_the_difference(runs, capsys):
    rc = main(_args(runs["root"], runs["root"] / "whole", 8, "--config.optim.lr=5e-4"))
    err = capsys.readouterr().err
    assert rc == 2 and "optim.lr" in err and "0.001" in err and "0.0005" in err
    assert "Traceback" not in err


def test_a_damaged_latest_checkpoint_is_skipped_on_resume_and_refused_by_export(
    runs, tmp_path, capsys
):
    w = tmp_path / "damaged"
    shutil.copytree(runs["root"] / "whole", w)
    for f in (w / "checkpoints" / "6" / "state").rglob("*"):
        if f.is_file() and f.parent.name == "d":  # the arrays' data files, cut short
            f.write_bytes(f.read_bytes()[:10])
    capsys.readouterr()
    assert main(["export", "--workdir", str(w), "--export", str(tmp_path / "e")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "step 6 cannot be read" in err
    assert "export another step with --step (finished steps: [3, 6])" in err
    assert not (tmp_path / "e").exists()
    # the resume falls back to step 3, keeps the damaged step aside, and trains 4-6 again
    assert main(_args(runs["root"], w, 6)) == 0
    out = capsys.readouterr().out
    assert "resumed from" in out and "step 3 (skipped step 6, damaged" in out
    assert (w / "checkpoints" / "6.damaged").is_dir() and (w / "checkpoints" / "6").is_dir()
    again = [r for r in logs.read_metrics(w) if "train/" in "".join(r)][-3:]
    assert [r["step"] for r in again] == [4, 5, 6]
    killed = runs["killed"]
    for r in again[:2]:  # steps 4 and 5 retrained from step 3: the killed run's losses
        task, loss = killed[r["step"]]
        np.testing.assert_allclose(r[task], loss, rtol=2e-5, err_msg=str(r["step"]))


def test_an_export_past_the_file_size_limit_is_one_line_and_leaves_nothing(runs, tmp_path):
    # a real limit (ulimit -f): the write would fail in orbax's threads; refused before it
    code = (
        "import resource, signal, sys\n"
        "signal.signal(signal.SIGXFSZ, signal.SIG_IGN)\n"
        "resource.setrlimit(resource.RLIMIT_FSIZE, (20000, resource.RLIM_INFINITY))\n"
        "from bevbert_jax.main import main\n"
        "sys.exit(main(sys.argv[1:]))\n"
    )
    w, out = runs["root"] / "whole", tmp_path / "e"
    p = subprocess.run(
        [sys.executable, "-c", code, "export", "--workdir", str(w), "--export", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert p.returncode == 2, p.stderr
    err = p.stderr.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    assert f"the export e to {tmp_path} needs about" in err
    assert "more than the file-size limit (ulimit -f) of 20.0 KB" in err
    assert list(tmp_path.iterdir()) == []


def test_a_disk_that_fills_during_an_export_is_one_line(runs, tmp_path, monkeypatch, capsys):
    import orbax.checkpoint as ocp

    def fills(self, *a, **k):  # tensorstore's error, as orbax passes it on
        raise ValueError(
            'OUT_OF_RANGE: Error writing "global_sap.dense.bias/0" in OCDBT database: Failed '
            "to write 71132 bytes to file 28: File too large [os_error_code='27']"
        )

    monkeypatch.setattr(ocp.StandardCheckpointer, "save", fills)
    w, out = runs["root"] / "whole", tmp_path / "e"
    assert main(["export", "--workdir", str(w), "--export", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    assert f"File too large while writing the export e to {tmp_path}: it needs about" in err
    assert list(tmp_path.iterdir()) == []  # its half is removed, nothing else touched


def test_a_checkpoint_the_disk_cannot_hold_stops_the_run_keeping_the_last(
    runs, tmp_path, monkeypatch, capsys
):
    import resource
    import shutil as sh

    w = tmp_path / "full"
    sh.copytree(runs["root"] / "whole", w)
    usage = sh.disk_usage(tmp_path)
    monkeypatch.setattr("bevbert_jax.fileio.shutil.disk_usage", lambda p: usage._replace(free=1000))
    capsys.readouterr()
    assert main(_args(runs["root"], w, 9)) == 2  # resumes at 6; the save at 9 does not fit
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    assert f"a checkpoint to {w / 'checkpoints'} needs about" in err
    assert "more than the 1.0 KB free" in err
    steps = sorted(p.name for p in (w / "checkpoints").iterdir())
    assert steps == ["3", "6"]  # nothing half-written beside them
    monkeypatch.undo()
    assert resource.getrlimit(resource.RLIMIT_FSIZE)[0] == resource.RLIM_INFINITY
    assert main(_args(runs["root"], w, 9)) == 0  # with room, it resumes and finishes
    assert "9" in {p.name for p in (w / "checkpoints").iterdir()}


def test_export_writes_params_only(runs, tmp_path):
    out = tmp_path / "export"
    assert main(["export", "--workdir", str(runs["root"] / "whole"), "--export", str(out)]) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["step"] == 6
    cfg = config_lib.from_json_dict(json.loads((out / "config.json").read_text()))
    assert int(cfg.schedule.total_steps) == 6


def test_an_export_converts_to_the_authors_layout_and_back(runs, tmp_path):
    from flax import traverse_util

    from bevbert_jax import convert
    from bevbert_jax import export as export_lib

    out = tmp_path / "export"
    assert main(["export", "--workdir", str(runs["root"] / "whole"), "--export", str(out)]) == 0
    params, cfg, _ = export_lib.load_export(out)
    sd = convert.to_torch(params, layout="pretrain")
    assert "bert.embeddings.word_embeddings.weight" in sd and "global_sap_head.net.0.weight" in sd
    back, report = convert.from_torch(sd, cfg, source="bevbert", checkpoint_fusion_rule="paper")
    assert not report.missing and not report.mismatched
    a, b = traverse_util.flatten_dict(params), traverse_util.flatten_dict(back)
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(np.asarray(b[k]), np.asarray(a[k]), err_msg="/".join(k))
