"""One writer per folder: a second writer is refused naming the first; a lock whose holder
died (kill -9) is taken over with a notice; every writing command takes it."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

from bevbert_jax import locks
from bevbert_jax.errors import DataError
from bevbert_jax.main import main


@pytest.fixture(autouse=True)
def lock_dir(tmp_path, monkeypatch):
    d = tmp_path / "locks"
    monkeypatch.setenv(locks.ENV, str(d))
    return d


def _holder(folder, command, ready, release=None):
    """A child process that takes the lock of ``folder`` and sleeps until killed (or, given
    ``release``, until that file exists: then it releases the lock and exits)."""
    code = textwrap.dedent(
        f"""
        import time, pathlib
        from bevbert_jax import locks
        with locks.hold({str(folder)!r}, {command!r}):
            pathlib.Path({str(ready)!r}).write_text("held")
            for _ in range(6000):
                if {str(release)!r} != "None" and pathlib.Path({str(release)!r}).exists():
                    break
                time.sleep(0.1)
        """
    )
    child = subprocess.Popen([sys.executable, "-c", code], env=os.environ.copy())
    for _ in range(600):
        if ready.exists():
            return child
        if child.poll() is not None:
            raise AssertionError("the lock holder exited early")
        time.sleep(0.05)
    child.kill()
    raise AssertionError("the lock holder did not take the lock")


def test_a_second_writer_is_refused_and_a_dead_holders_lock_is_taken_over(tmp_path):
    folder = tmp_path / "run"
    child = _holder(folder, "pretrain", tmp_path / "ready")
    try:
        with pytest.raises(DataError) as e:
            with locks.hold(folder, "finetune"):
                raise AssertionError("took a lock another process holds")
        msg = str(e.value)
        assert f"{folder} is being written by another bevbert-jax pretrain (pid {child.pid}" in msg
        assert "wait for it to finish" in msg
    finally:
        child.send_signal(signal.SIGKILL)  # dies holding it: the kernel drops the flock
        child.wait()
    said = []
    with locks.hold(folder, "pretrain", say=said.append):
        pass
    assert (
        len(said) == 1 and f"took over the lock of bevbert-jax pretrain (pid {child.pid}" in said[0]
    )
    said.clear()
    with locks.hold(folder, "pretrain", say=said.append):  # released cleanly: nothing to say
        with locks.hold(folder, "export", say=said.append):  # re-entrant in one process
            pass
    assert said == []
    assert not folder.exists()  # the lock lives in the lock folder, never in the one held


def test_parts_of_one_folder_and_other_folders_are_separate_locks(tmp_path):
    with locks.hold(tmp_path / "a", "pretrain", part="process 0 of 2"):
        assert locks.lock_file(tmp_path / "a", "process 1 of 2") != locks.lock_file(
            tmp_path / "a", "process 0 of 2"
        )
        with locks.hold(tmp_path / "b", "pretrain"):
            pass
    # a symlink to a folder is the folder
    (tmp_path / "real").mkdir()
    (tmp_path / "link").symlink_to(tmp_path / "real")
    assert locks.lock_file(tmp_path / "link") == locks.lock_file(tmp_path / "real")


@pytest.mark.parametrize(
    "argv",
    [
        ["pretrain", "--config", "configs/tiny.py", "--workdir", "{f}"],
        ["finetune", "--config", "configs/tiny.py", "--workdir", "{f}"],
        ["make-world", "--config", "configs/tiny.py", "--world", "{f}"],
    ],
    ids=["pretrain", "finetune", "make-world"],
)
def test_a_command_on_a_folder_in_use_is_one_line_and_writes_nothing(tmp_path, capsys, argv):
    folder = tmp_path / "busy"
    child = _holder(folder, "pretrain", tmp_path / "ready")
    try:
        rc = main([a.replace("{f}", str(folder)) for a in argv])
    finally:
        child.kill()
        child.wait()
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1, err
    assert f"is being written by another bevbert-jax pretrain (pid {child.pid}" in err
    assert not folder.exists()


def test_a_run_making_its_data_waits_for_another_writer_instead(tmp_path):
    folder = tmp_path / "maps"
    child = _holder(folder, "build-maps", tmp_path / "ready", tmp_path / "release")
    said = []

    def release_soon(line):
        said.append(line)
        (tmp_path / "release").write_text("go")  # the other build ends while this one waits

    with locks.hold(folder, "build-maps", say=release_soon, wait=True):
        pass
    child.wait()
    assert len(said) == 1 and said[0].endswith("; waiting for it")
    assert f"another bevbert-jax build-maps (pid {child.pid}" in said[0]
