"""The launch/ scripts all run the same ``bevbert-jax pretrain`` command with the arguments
given, each with its own environment (stand-ins for bevbert-jax, srun and gcloud on PATH)."""

from __future__ import annotations

import os
import shlex
import subprocess
from pathlib import Path

import pytest

LAUNCH = Path(__file__).resolve().parents[1] / "launch"
ARGS = [
    "--config",
    "configs/synthetic.py",
    "--workdir",
    "runs/a b",
    "--config.schedule.total_steps=300",
]


@pytest.fixture
def stubs(tmp_path):
    """A PATH whose bevbert-jax / srun / gcloud record their argv (one per line) and XLA_FLAGS."""
    bin_ = tmp_path / "bin"
    bin_.mkdir()
    log = tmp_path / "calls"
    for name in ("bevbert-jax", "srun", "gcloud"):
        p = bin_ / name
        p.write_text(
            "#!/usr/bin/env bash\n"
            f"{{ echo '== {name}'; echo \"XLA_FLAGS=${{XLA_FLAGS:-}}\"; "
            f"printf '%s\\n' \"$@\"; }} >> {shlex.quote(str(log))}\n"
            + (
                '[ "$1" = bevbert-jax ] && shift && exec bevbert-jax "$@"\n'
                if name == "srun"
                else ""
            )
        )
        p.chmod(0o755)
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["PATH"] = f"{bin_}{os.pathsep}{env['PATH']}"
    return env, log


def _calls(log: Path) -> list[list[str]]:
    out = []
    for line in log.read_text().splitlines():
        if line.startswith("== "):
            out.append([line[3:]])
        else:
            out[-1].append(line)
    return out


def test_local_runs_pretrain_with_the_arguments(stubs):
    env, log = stubs
    subprocess.run([LAUNCH / "local.sh", *ARGS], env=env, check=True, timeout=30)
    assert _calls(log) == [["bevbert-jax", "XLA_FLAGS=", "pretrain", *ARGS]]


def test_multi_device_cpu_fakes_the_devices(stubs):
    env, log = stubs
    subprocess.run(
        [LAUNCH / "multi_device_cpu.sh", *ARGS], env={**env, "DEVICES": "4"}, check=True, timeout=30
    )
    [call] = _calls(log)
    assert call[0] == "bevbert-jax" and call[2:] == ["pretrain", *ARGS]
    assert call[1].split("=", 1)[1].split() == ["--xla_force_host_platform_device_count=4"]


def test_slurm_runs_one_srun_of_pretrain(stubs):
    env, log = stubs
    script = LAUNCH / "slurm.sbatch"
    assert "#SBATCH --ntasks-per-node=1" in script.read_text()
    subprocess.run(
        ["bash", script, "configs/r2r_pretrain.py", "runs/r2r", "--config.seed=1"],
        env=env,
        check=True,
        timeout=30,
    )
    expected = [
        "pretrain",
        "--config",
        "configs/r2r_pretrain.py",
        "--workdir",
        "runs/r2r",
        "--config.seed=1",
    ]
    assert _calls(log) == [
        ["srun", "XLA_FLAGS=", "bevbert-jax", *expected],
        ["bevbert-jax", "XLA_FLAGS=", *expected],
    ]


def test_tpu_pod_runs_pretrain_on_every_worker(stubs):
    env, log = stubs
    subprocess.run(
        [LAUNCH / "tpu_pod.sh", *ARGS],
        env={**env, "TPU": "pod", "ZONE": "z"},
        check=True,
        timeout=30,
    )
    [call] = _calls(log)
    assert call[:3] == ["gcloud", "XLA_FLAGS=", "compute"] and "--worker=all" in call
    command = call[call.index("--command") + 1]
    assert shlex.split(command) == ["bevbert-jax", "pretrain", *ARGS]
