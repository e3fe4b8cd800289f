"""Atomic file writes: a file is either its old self or complete, never half-written.

Every writer of a file that another command reads (configs, manifests, scores, submissions,
pictures, shards) goes through this module: write a sibling ``NAME.tmp``, flush and fsync it,
rename it over ``NAME``, then fsync the folder so the rename itself survives a crash.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

import numpy as np

from bevbert_jax.checksum import human_bytes
from bevbert_jax.errors import NO_SPACE_ERRNOS, NO_SPACE_TEXTS, DataError


def fsync_dir(directory: str | os.PathLike) -> None:
    """Makes a rename inside ``directory`` durable (a no-op where folders cannot be fsynced)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def tmp_path(path: str | os.PathLike, suffix: str = "") -> Path:
    """The temporary sibling a write of ``path`` goes to (``NAME.tmp``, or ``NAME.tmp<suffix>``
    where the writer picks the format from the name, e.g. matplotlib)."""
    path = Path(path)
    return path.with_name(path.name + ".tmp" + suffix)


def commit(tmp: str | os.PathLike, path: str | os.PathLike) -> Path:
    """Renames a fully written ``tmp`` over ``path`` and makes the rename durable."""
    path = Path(path)
    os.replace(tmp, path)
    fsync_dir(path.parent)
    return path


def atomic_write(path: str | os.PathLike, write: Callable[[IO[bytes]], Any]) -> Path:
    """Calls ``write(f)`` on a temporary binary file, fsyncs it and renames it over ``path``.

    The parent folder is created. If ``write`` raises, ``path`` is untouched and the temporary
    file is removed.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = tmp_path(path)
    try:
        with open(tmp, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return commit(tmp, path)


def write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Writes ``data`` to ``path`` atomically."""
    return atomic_write(path, lambda f: f.write(data))


def write_text(path: str | os.PathLike, text: str) -> Path:
    """Writes UTF-8 ``text`` to ``path`` atomically."""
    return write_bytes(path, text.encode("utf-8"))


def write_json(
    path: str | os.PathLike, data: Any, *, indent: int | None = None, sort_keys: bool = False
) -> Path:
    """Writes ``data`` as JSON (one trailing newline) to ``path`` atomically."""
    return write_text(path, json.dumps(data, indent=indent, sort_keys=sort_keys) + "\n")


def write_jsonl(path: str | os.PathLike, rows) -> Path:
    """Writes one JSON object per line to ``path`` atomically."""
    return write_text(path, "".join(json.dumps(r) + "\n" for r in rows))


def write_npy(path: str | os.PathLike, array: np.ndarray) -> Path:
    """Writes ``array`` in ``.npy`` format to ``path`` atomically."""
    return atomic_write(path, lambda f: np.save(f, array))


def no_space(e: BaseException) -> str | None:
    """The reason (``'No space left on device'``, ``'File too large'``, ...) where ``e``, or an
    exception it was raised from, is a full disk or a file-size limit; else None."""
    seen = set()
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        if isinstance(e, OSError) and e.errno in NO_SPACE_ERRNOS:
            return os.strerror(e.errno)
        text = str(e)
        for reason in NO_SPACE_TEXTS:
            if reason in text:
                return reason
        e = e.__cause__ or e.__context__
    return None


def out_of_space(
    e: BaseException, folder: str | os.PathLike, what: str, needed: int | None
) -> DataError | None:
    """One line for a write that ran out of space (None where ``e`` is something else): the
    folder, the bytes the write needed (``needed``: None where unknown) and what is free."""
    reason = no_space(e)
    if reason is None:
        return None
    where = Path(folder).absolute()
    need = f"it needs about {human_bytes(needed)}, " if needed else ""
    return _no_room(f"{reason} while writing {what} to {where}: {need}{_free(where)} is free")


@contextlib.contextmanager
def no_space_is_one_line(
    folder: str | os.PathLike,
    what: str,
    needed: int | Callable[[], int | None] | None = None,
    cleanup: Callable[[], None] | None = None,
):
    """Turns a full disk inside the block into :func:`out_of_space`'s DataError (``needed``:
    bytes, or a function giving them at that point), after ``cleanup`` (removing the write's own
    half, to free its space); any other error passes unchanged."""
    try:
        yield
    except Exception as e:
        full = out_of_space(e, folder, what, needed() if callable(needed) else needed)
        if full is None:
            raise
        if cleanup is not None:
            cleanup()
        raise full from None


def check_room(folder: str | os.PathLike, what: str, needed: int) -> None:
    """Refuses, before anything is written, a write of ``needed`` bytes that the free space or
    the file-size limit (``ulimit -f``) cannot hold: the line :func:`out_of_space` gives after
    the fact, without the writers' own error logs (orbax logs one per thread)."""
    import resource  # lazy: POSIX only

    where = Path(folder).absolute()
    head = f"{what} to {where} needs about {human_bytes(needed)}"
    limit = resource.getrlimit(resource.RLIMIT_FSIZE)[0]
    if limit != resource.RLIM_INFINITY and needed > limit:
        raise _no_room(f"{head}, more than the file-size limit (ulimit -f) of {human_bytes(limit)}")
    free = shutil.disk_usage(_existing(where)).free
    if needed > free:
        raise _no_room(f"{head}, more than the {human_bytes(free)} free")


def _existing(where: Path) -> Path:
    return next((p for p in (where, *where.parents) if p.exists()), Path("/"))


def _free(where: Path) -> str:
    return human_bytes(shutil.disk_usage(_existing(where)).free)


def _no_room(head: str) -> DataError:
    return DataError(
        f"{head}; nothing half-written is taken as complete: free some space (or raise "
        "ulimit -f) or write elsewhere, then run the command again"
    )
