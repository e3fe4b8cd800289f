"""Two processes on localhost (2 fake devices each) run the real ``bevbert-jax finetune`` and
train exactly like one process with 4 devices: each rolls out its half of every iteration's
episodes (per-episode sampling streams), one data-parallel update over all of them, validation
split between the processes and its sums combined."""

from __future__ import annotations

import subprocess
import sys
import time

import numpy as np
import pytest
from test_multiprocess import REPO, _env, _free_port

from bevbert_jax import logs, testing

TIMEOUT_S = 300
RUN = [*testing.TINY_WORLD, "schedule.total_steps=3", "eval.every=3", "log.progress=False"]


def _start(name, root, workdir, env):
    argv = [
        sys.executable,
        "-m",
        "bevbert_jax.main",
        "finetune",
        "--config",
        "tiny",
        "--workdir",
        str(workdir),
        f"--config.data.root={root / 'world'}",
        *[f"--config.{o}" for o in RUN],
    ]
    with open(root / f"{name}.err", "w") as err:
        proc = subprocess.Popen(argv, cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=err)
    return name, proc


@pytest.mark.slow  # three processes compile the agent cold: ~2-4 min on 2 cores; -m slow
def test_two_processes_finetune_like_one(tmp_path):
    from bevbert_jax import synthetic
    from bevbert_jax.config import load as config_lib

    root = tmp_path
    cfg = config_lib.load_config("tiny", [*RUN, f"data.root={root / 'world'}"])
    synthetic.make_world(cfg, root / "world", progress=False, log=None)
    port = _free_port()
    coordinator = dict(BEVBERT_COORDINATOR=f"127.0.0.1:{port}", BEVBERT_NUM_PROCESSES="2")
    procs = [
        _start("single", root, root / "single", _env(4)),
        *[
            _start(f"p{i}", root, root / "multi", _env(2, **coordinator, BEVBERT_PROCESS_ID=str(i)))
            for i in range(2)
        ],
    ]
    deadline = time.perf_counter() + TIMEOUT_S
    try:
        for name, proc in procs:
            rc = proc.wait(timeout=max(1.0, deadline - time.perf_counter()))
            assert rc == 0, f"{name} exited {rc}: {(root / f'{name}.err').read_text()[-2000:]}"
    finally:
        for _, proc in procs:
            if proc.poll() is None:
                proc.kill()
    rows = {w: logs.read_metrics(root / w) for w in ("single", "multi")}
    train = {w: [r["train/loss"] for r in rows[w] if "train/loss" in r] for w in rows}
    assert len(train["single"]) == 3
    np.testing.assert_allclose(train["multi"], train["single"], rtol=1e-5)
    ev = {w: {k: v for r in rows[w] for k, v in r.items() if k.startswith("eval/")} for w in rows}
    assert ev["single"] and sorted(ev["multi"]) == sorted(ev["single"])
    for k in ev["single"]:
        np.testing.assert_allclose(ev["multi"][k], ev["single"][k], rtol=1e-5, err_msg=k)
