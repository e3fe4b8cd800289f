"""One writer per folder: the lock every command that writes a run or a store takes first.

:func:`hold` takes an exclusive ``flock`` on a small file named after the folder's real path
in this host's lock directory (:func:`lock_dir`), never inside the folder, so that no folder
gains a file its own checks would call foreign. The kernel drops the lock when its process
dies, even by ``kill -9``; the file keeps the holder's pid and command, so a lock taken over
from a process that died holding it is named in a notice, and a refused second writer is told
who holds the folder. The lock is per host: the processes of one multi-host run (one per
host) each take their own, and two hosts writing one shared folder are not caught; the
processes of one run on one host (one a device) hold one ``part`` each.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import socket
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path

from bevbert_jax.errors import DataError

ENV = "BEVBERT_JAX_LOCK_DIR"  # where the lock files live (default: a per-user temp folder)


def lock_dir() -> Path:
    """This host's lock folder: ``$BEVBERT_JAX_LOCK_DIR``, else ``{tmp}/bevbert-jax-locks-UID``."""
    env = os.environ.get(ENV)
    return Path(env) if env else Path(tempfile.gettempdir()) / f"bevbert-jax-locks-{os.getuid()}"


def lock_file(folder: str | os.PathLike, part: str = "") -> Path:
    """The lock file of ``folder`` (named by its real absolute path, existing or not) and
    ``part``."""
    key = f"{os.path.realpath(os.path.abspath(folder))}\0{part}"
    return lock_dir() / f"{hashlib.sha1(key.encode()).hexdigest()[:20]}.lock"


def process_part() -> str:
    """This process's part of a multi-process run (``''`` for one process): the processes of
    one run share its folders, one lock each."""
    import jax  # lazy: a lock needs no JAX otherwise

    n = jax.process_count()
    return f"process {jax.process_index()} of {n}" if n > 1 else ""


def _holder(fd: int) -> dict:
    os.lseek(fd, 0, os.SEEK_SET)
    raw = os.read(fd, 65536)
    try:
        info = json.loads(raw) if raw.strip() else {}
    except (ValueError, UnicodeDecodeError):
        return {}
    return info if isinstance(info, dict) else {}


def _since(info: dict) -> str:
    started = info.get("started")
    if not isinstance(started, (int, float)):
        return ""
    return f", since {time.strftime('%Y-%m-%d %H:%M:%S', time.localtime(started))}"


@contextlib.contextmanager
def hold(
    folder: str | os.PathLike,
    command: str,
    *,
    part: str = "",
    say: Callable[[str], None] | None = None,
    wait: bool = False,
) -> Iterator[Path]:
    """Holds ``folder`` (``part`` of it, e.g. :func:`process_part`) for ``command`` (e.g.
    ``'pretrain'``) while the block runs; with ``wait``, a folder another process holds is
    waited for (with a notice) instead of refused: a run that makes its data finds it made.

    Re-entrant within one process (the demo's stages call commands that lock again).

    Raises:
      DataError: another live process holds the folder (the message names its command, pid
        and start time, and what to do).
    """
    path = lock_file(folder, part)
    if path in _HELD:
        yield path
        return
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as e:
        raise DataError(
            f"cannot create the lock of {folder} in {path.parent} ({e.strerror}); set "
            f"{ENV} to a writable folder"
        ) from None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            info = _holder(fd)
            busy = (
                f"{folder} is being written by another bevbert-jax "
                f"{info.get('command', 'command')} (pid {info.get('pid', '?')}{_since(info)})"
            )
            if not wait:
                raise DataError(
                    f"{busy}; wait for it to finish, stop it, or use another folder"
                ) from None
            if say is not None:
                say(f"{busy}; waiting for it")
            fcntl.flock(fd, fcntl.LOCK_EX)
        stale = _holder(fd)
        if stale.get("pid") and say is not None:
            say(
                f"note: {folder}: took over the lock of bevbert-jax "
                f"{stale.get('command', 'command')} (pid {stale['pid']}{_since(stale)}), "
                "which stopped without releasing it"
            )
        mine = dict(
            command=command,
            pid=os.getpid(),
            host=socket.gethostname(),
            started=time.time(),
            folder=os.path.realpath(os.path.abspath(folder)),
            argv=sys.argv,
        )
        os.ftruncate(fd, 0)
        os.lseek(fd, 0, os.SEEK_SET)
        os.write(fd, json.dumps(mine).encode())
        _HELD.add(path)
        try:
            yield path
        finally:
            _HELD.discard(path)
            os.ftruncate(fd, 0)  # a clean release: the next holder has nothing to report
    finally:
        os.close(fd)  # closing drops the flock


_HELD: set[Path] = set()
