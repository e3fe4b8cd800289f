"""Two processes on localhost (jax.distributed over 127.0.0.1, CPU collectives, 2 fake devices
each) run the real ``bevbert-jax pretrain`` and train exactly like one process with 4 devices and
the same global batch; only process 0 writes logs. Plus the launch variables' parsing."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from test_pretrain_run import WORLD

from bevbert_jax import logs, parallel
from bevbert_jax.config import load as config_lib
from bevbert_jax.errors import LaunchError

REPO = Path(__file__).resolve().parents[1]
TIMEOUT_S = 240  # the whole two-process test: data + three runs
STEPS = 3
# one task (compiles dominate) and an eval at the end (scored over both processes' shares, the
# best parameters exported from the multi-process state); one validation split keeps it short
RUN = [
    *WORLD,
    "tasks.names=('mlm',)",
    "tasks.ratios=(1,)",
    "eval.splits=('val_unseen',)",
    "eval.best_metric=eval/val_unseen/mlm/loss",
    "eval.best_mode=min",
    f"schedule.total_steps={STEPS}",
    "ckpt.every=100",
]


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env(devices: int, **extra: str) -> dict[str, str]:
    env = {
        k: v
        for k, v in os.environ.items()
        if not k.startswith(("BEVBERT_", "SLURM_", "XLA_FLAGS", "PYTEST_"))
    }
    env.update(
        XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}",
        JAX_PLATFORMS="cpu",
        PYTHONPATH=str(REPO),
        **extra,
    )
    cache = os.environ.get(
        "BEVBERT_TEST_JAX_CACHE", str(Path.home() / ".cache" / "bevbert-jax-tests" / "jax")
    )
    env.update(JAX_COMPILATION_CACHE_DIR=cache, JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0.5")
    return env


# ``bevbert-jax`` with its train pipeline raising KeyboardInterrupt when asked for the batch of
# (0-based) step STOP, as Ctrl-C there would: the run stops and exits 130 (as in
# tests/test_pretrain_run.py, here in every process of a multi-process run)
_STOPPING_MAIN = """
import sys
from bevbert_jax.main import main
from bevbert_jax.pretrain import input as input_lib
real = input_lib.TrainPipeline.__next__
def stopping(self):
    batch = real(self)
    if batch.step == STOP:
        raise KeyboardInterrupt
    return batch
input_lib.TrainPipeline.__next__ = stopping
sys.exit(main(sys.argv[1:]))
"""


def _start(
    name: str,
    root: Path,
    workdir: Path,
    env: dict[str, str],
    extra: tuple[str, ...] = (),
    stop: int | None = None,
):
    out = open(root / f"{name}.out", "w")
    err = open(root / f"{name}.err", "w")
    entry = ["-m", "bevbert_jax.main"]
    if stop is not None:
        entry = ["-c", _STOPPING_MAIN.replace("STOP", str(int(stop)))]
    argv = [
        sys.executable,
        *entry,
        "pretrain",
        "--config",
        "tiny",
        "--workdir",
        str(workdir),
        f"--config.data.root={root / 'world'}",
        *[f"--config.{o}" for o in (*RUN, *extra)],
    ]
    proc = subprocess.Popen(argv, cwd=REPO, env=env, stdout=out, stderr=err)
    out.close()
    err.close()
    return name, proc


def _train_rows(workdir: Path) -> list[tuple[int, str, float]]:
    return [
        (r["step"], k, v)
        for r in logs.read_metrics(workdir)
        for k, v in r.items()
        if k.startswith("train/") and k.endswith("/loss")
    ]


def _wait(procs, root: Path, deadline: float, want_rc: int = 0) -> None:
    """Waits for every process to exit ``want_rc`` by ``deadline`` (perf_counter); on failure
    kills the rest and prints each one's stderr tail."""
    try:
        for name, proc in procs:
            try:
                rc = proc.wait(timeout=max(1.0, deadline - time.perf_counter()))
            except subprocess.TimeoutExpired:
                pytest.fail(f"{name} still running after {TIMEOUT_S} s in all")
            if rc != want_rc:
                pytest.fail(f"{name} exited {rc}, not {want_rc}")
    except BaseException:
        for _, proc in procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        for name, _ in procs:
            tail = (root / f"{name}.err").read_text()[-3000:]
            print(f"---- {name} stderr (tail) ----\n{tail}", file=sys.stderr)
        raise


def _two_processes(root: Path, workdir: Path, prefix: str, **start):
    coordinator = dict(BEVBERT_COORDINATOR=f"127.0.0.1:{_free_port()}", BEVBERT_NUM_PROCESSES="2")
    return [
        _start(
            f"{prefix}{i}",
            root,
            workdir,
            _env(2, **coordinator, BEVBERT_PROCESS_ID=str(i)),
            **start,
        )
        for i in range(2)
    ]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    from bevbert_jax import prepare

    root = tmp_path_factory.mktemp("multiprocess")
    t0 = time.perf_counter()
    # the world and its maps once, here, so that the runs only train
    cfg = config_lib.load_config("tiny", [*RUN, f"data.root={root / 'world'}"])
    prepare.prepare_maps(cfg, progress=False, say=lambda _: None)
    t_data = time.perf_counter()
    procs = [
        _start("single", root, root / "single", _env(4)),
        *_two_processes(root, root / "multi", "process"),
    ]
    _wait(procs, root, t0 + TIMEOUT_S)
    print(
        f"two-process test: {time.perf_counter() - t0:.1f} s (data {t_data - t0:.1f} s)",
        file=sys.stderr,
    )
    return root


@pytest.mark.slow  # three processes compile the model cold: ~100 s on 2 cores; run with -m slow
def test_two_processes_train_like_one_with_the_same_global_batch(runs):
    single, multi = _train_rows(runs / "single"), _train_rows(runs / "multi")
    assert [s for s, _, _ in single] == list(range(1, STEPS + 1))
    assert [(s, k) for s, k, _ in multi] == [(s, k) for s, k, _ in single]
    np.testing.assert_allclose(
        [v for *_, v in multi], [v for *_, v in single], rtol=1e-5, atol=1e-6
    )
    assert len({round(v, 4) for *_, v in single}) == STEPS  # the steps differ: not a constant
    # the evaluation at the end saw every validation sample once over both processes
    ev = {
        k: v
        for r in logs.read_metrics(runs / "multi")
        for k, v in r.items()
        if k.startswith("eval/")
    }
    ev1 = {
        k: v
        for r in logs.read_metrics(runs / "single")
        for k, v in r.items()
        if k.startswith("eval/")
    }
    assert ev and sorted(ev) == sorted(ev1)
    for k in ev:
        np.testing.assert_allclose(ev[k], ev1[k], rtol=1e-4, atol=1e-5, err_msg=k)


@pytest.mark.slow  # shares the three-process run above
def test_only_process_zero_writes_logs_and_every_process_checkpoints(runs):
    multi = runs / "multi"
    # both processes share the workdir: a second writer would repeat every row and open a
    # second event file
    rows = logs.read_metrics(multi)
    steps = [r["step"] for r in rows if any(k.startswith("train/") for k in r)]
    assert steps == list(range(1, STEPS + 1))
    assert len(list((multi / "tensorboard").iterdir())) == 1
    assert (multi / "config.json").is_file()
    assert (multi / "best" / "manifest.json").is_file()  # exported after the eval
    ckpts = sorted(p.name for p in (multi / "checkpoints").iterdir() if p.name.isdigit())
    assert ckpts == [str(STEPS)]
    out0, out1 = (runs / "process0.out").read_text(), (runs / "process1.out").read_text()
    assert "on 4 device(s)" in out0 and "on 4 device(s)" in out1


STOP = 1  # 0-based: the second step's batch; the checkpoint of step 1 is the last one


@pytest.fixture(scope="module")
def resumed(runs):
    """Two processes of the same run, checkpointing every step, stopped (Ctrl-C in both) when
    asking for the batch of step 2, then started again in the same workdir."""
    t0 = time.perf_counter()
    work = runs / "resumed"
    every = ("ckpt.every=1",)  # losses do not depend on it; the stop leaves step 1's
    _wait(_two_processes(runs, work, "stopped", extra=every, stop=STOP), runs, t0 + TIMEOUT_S, 130)
    ckpts = sorted(int(p.name) for p in (work / "checkpoints").iterdir() if p.name.isdigit())
    assert ckpts and ckpts[-1] == STOP
    _wait(_two_processes(runs, work, "restarted", extra=every), runs, t0 + TIMEOUT_S)
    print(f"two-process resume test: {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    return work


@pytest.mark.slow  # two more pairs of processes: ~60 s on 2 cores with a warm compile cache
def test_two_processes_stopped_and_resumed_train_like_an_uninterrupted_run(runs, resumed):
    """The resumed steps restore params, optimiser state and each process's iterator share."""
    whole, split = _train_rows(runs / "multi"), _train_rows(resumed)
    assert [s for s, _, _ in split] == list(range(1, STEPS + 1))  # step 1 once, then 2..STEPS
    assert [(s, k) for s, k, _ in split] == [(s, k) for s, k, _ in whole]
    np.testing.assert_allclose([v for *_, v in split], [v for *_, v in whole], rtol=1e-5)
    for i in range(2):
        out = (runs / f"restarted{i}.out").read_text()
        assert f"step {STOP}" in out and "resumed from" in out, out[-2000:]
        assert f"training steps {STOP}..{STEPS} on 4 device(s)" in out, out[-2000:]


# ---- the launch variables ------------------------------------------------------------------


def test_a_single_host_asks_for_nothing():
    assert parallel.distributed_request({}) is None
    assert parallel.distributed_request({"SLURM_NTASKS": "1"}) is None
    assert parallel.initialize_distributed({}) is False


def test_explicit_variables_and_slurm_are_read():
    env = dict(
        BEVBERT_COORDINATOR="10.0.0.1:1234", BEVBERT_NUM_PROCESSES="4", BEVBERT_PROCESS_ID="3"
    )
    assert parallel.distributed_request(env) == dict(
        coordinator_address="10.0.0.1:1234", num_processes=4, process_id=3
    )
    assert parallel.distributed_request({"SLURM_NTASKS": "2"}) == {}
    assert parallel.distributed_request({"BEVBERT_DISTRIBUTED": "1"}) == {}
    assert parallel.distributed_request({"SLURM_NTASKS": "8", "BEVBERT_DISTRIBUTED": "0"}) is None


@pytest.mark.parametrize(
    "env, words",
    [
        (dict(BEVBERT_COORDINATOR="10.0.0.1"), "host:port"),
        (dict(BEVBERT_COORDINATOR="h:1", BEVBERT_NUM_PROCESSES="2"), "BEVBERT_PROCESS_ID"),
        (
            dict(BEVBERT_COORDINATOR="h:1", BEVBERT_NUM_PROCESSES="two", BEVBERT_PROCESS_ID="0"),
            "not an integer",
        ),
        (
            dict(BEVBERT_COORDINATOR="h:1", BEVBERT_NUM_PROCESSES="2", BEVBERT_PROCESS_ID="2"),
            "0 .. n-1",
        ),
        (dict(BEVBERT_PROCESS_ID="0"), "BEVBERT_COORDINATOR is not"),
        (dict(BEVBERT_DISTRIBUTED="maybe"), "use 1"),
    ],
)
def test_bad_variables_are_one_line_errors(env, words):
    with pytest.raises(LaunchError, match=words) as e:
        parallel.distributed_request(env)
    assert "\n" not in str(e.value)


def test_the_cli_reports_a_bad_launch_variable_in_one_line(tmp_path):
    env = _env(
        1, BEVBERT_COORDINATOR="127.0.0.1:1", BEVBERT_NUM_PROCESSES="2", BEVBERT_PROCESS_ID="5"
    )
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "bevbert_jax.main",
            "pretrain",
            "--config",
            "tiny",
            "--workdir",
            str(tmp_path / "w"),
        ],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == [
        "bevbert-jax pretrain: error: BEVBERT_PROCESS_ID=5 with BEVBERT_NUM_PROCESSES=2: the id "
        "must be in 0 .. n-1 and n at least 1"
    ]
    assert not (tmp_path / "w").exists()
