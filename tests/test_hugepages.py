"""The huge-page restart (bevbert_jax.hugepages): when it applies, and that the command starts
again once, with the same command line."""

import os
import subprocess
import sys

import pytest

from bevbert_jax import hugepages
from bevbert_jax import main as cli


@pytest.fixture
def thp(tmp_path):
    """A stand-in for the kernel's transparent-huge-page mode file."""

    def write(mode):
        p = tmp_path / "enabled"
        p.write_text(mode + "\n")
        return str(p)

    return write


GLIBC = ("glibc", "2.36")


@pytest.mark.parametrize(
    "environ, system, libc, mode, want",
    [
        ({}, "linux", GLIBC, "always [madvise] never", "glibc.malloc.hugetlb=1"),
        ({}, "linux", GLIBC, "[always] madvise never", "glibc.malloc.hugetlb=1"),
        (  # the user's tunables are kept, this one appended
            {"GLIBC_TUNABLES": "glibc.malloc.arena_max=2"},
            "linux",
            GLIBC,
            "always [madvise] never",
            "glibc.malloc.arena_max=2:glibc.malloc.hugetlb=1",
        ),
        ({"GLIBC_TUNABLES": "glibc.malloc.hugetlb=0"}, "linux", GLIBC, "[madvise]", None),
        ({"BEVBERT_HUGEPAGES": "0"}, "linux", GLIBC, "[madvise]", None),
        ({}, "linux", GLIBC, "always madvise [never]", None),
        ({}, "linux", ("glibc", "2.34"), "[madvise]", None),  # no such tunable before 2.35
        ({}, "linux", ("", ""), "[madvise]", None),  # musl
        ({}, "darwin", GLIBC, "[madvise]", None),
    ],
)
def test_hugepage_env(thp, environ, system, libc, mode, want):
    env = hugepages.hugepage_env(environ, system=system, libc=libc, thp_mode_file=thp(mode))
    if want is None:
        assert env is None
    else:
        assert env == {**environ, "GLIBC_TUNABLES": want}


def test_hugepage_env_without_the_mode_file(tmp_path):
    assert (
        hugepages.hugepage_env({}, system="linux", libc=GLIBC, thp_mode_file=str(tmp_path / "x"))
        is None
    )


def test_the_command_starts_again_with_huge_pages_once(monkeypatch):
    calls = []

    class Started(Exception):
        pass

    def execve(path, args, env):
        calls.append((path, args, env.get("GLIBC_TUNABLES")))
        raise Started

    monkeypatch.setattr(hugepages.os, "execve", execve)
    monkeypatch.setattr(
        hugepages, "hugepage_env", lambda environ: {**environ, "GLIBC_TUNABLES": "T"}
    )
    # the console script as its shebang runs it: the interpreter, the script, the arguments
    script = ["/venv/bin/python3", "/venv/bin/bevbert-jax", "config", "--config", "tiny"]
    monkeypatch.setattr(hugepages.sys, "orig_argv", script)
    monkeypatch.setattr(cli.sys, "argv", script[1:])
    with pytest.raises(Started):
        cli.main()
    assert calls == [(sys.executable, [sys.executable, *script[1:]], "T")]
    calls.clear()
    assert cli.main(["--help"]) == 0  # a call from Python never starts again
    assert calls == []


def test_the_started_command_does_not_start_again():
    # the started process sees the tunable and runs the command (a loop would never return)
    env = {k: v for k, v in os.environ.items() if k != "GLIBC_TUNABLES"}
    if hugepages.hugepage_env(env) is None:
        pytest.skip("this machine is not Linux + glibc >= 2.35 with transparent huge pages")
    out = subprocess.run(
        [
            sys.executable,
            "-c",
            "import sys; from bevbert_jax.main import main; sys.exit(main())",
            "config",
            "--config",
            "tiny",
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    assert '"map_scale": 7' in out.stdout
