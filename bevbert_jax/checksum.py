"""Content checksums of written files, and checking a file against what its manifest recorded.

Every shard and side file of a maps folder and of an array store is recorded in its manifest
with its size and SHA-256 (the digest of the file's bytes as committed, so ``sha256sum FILE``
shows the same value). :func:`check_file` compares a file on disk with that record.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

CHUNK = 1 << 22


def file_sha256(path: str | os.PathLike) -> tuple[str, int]:
    """(hex SHA-256, size in bytes) of a file."""
    h = hashlib.sha256()
    n = 0
    with open(path, "rb") as f:
        while True:
            block = f.read(CHUNK)
            if not block:
                break
            h.update(block)
            n += len(block)
    return h.hexdigest(), n


def bytes_sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def file_record(path: str | os.PathLike) -> dict:
    """``{"bytes": size, "sha256": digest}`` of a file, as a manifest records it."""
    digest, size = file_sha256(path)
    return {"bytes": size, "sha256": digest}


def check_file(
    path: str | os.PathLike, size: int | None, sha256: str | None, full: bool = True
) -> str | None:
    """What is wrong with ``path`` against its recorded size / checksum, or None if nothing.

    Args:
      path: the file.
      size: recorded size in bytes (None: not recorded).
      sha256: recorded digest (None: not recorded, only the size is checked).
      full: compute the checksum (False: existence and size only, cheap).

    Returns:
      ``"missing"``, ``"truncated (N of M bytes)"``, ``"N bytes, the manifest says M"``,
      ``"checksum mismatch ..."`` or None.
    """
    p = Path(path)
    try:
        have = p.stat().st_size
    except FileNotFoundError:
        return "missing"
    except OSError as e:
        return f"unreadable ({e.strerror})"
    if size is not None and have != int(size):
        if have < int(size):
            return f"truncated ({have} of {int(size)} bytes)"
        return f"{have} bytes, the manifest says {int(size)}"
    if full and sha256:
        try:
            digest, _ = file_sha256(p)
        except OSError as e:
            return f"unreadable ({e.strerror})"
        if digest != sha256:
            return "corrupt (its checksum differs from the one recorded when it was written)"
    return None


def human_bytes(n: float) -> str:
    """``1536`` -> ``'1.5 KB'`` (powers of 1000, as disk sizes are quoted)."""
    for unit in ("bytes", "KB", "MB", "GB", "TB"):
        if abs(n) < 1000 or unit == "TB":
            return f"{n:.0f} {unit}" if unit == "bytes" else f"{n:.1f} {unit}"
        n /= 1000
    return f"{n:.1f} TB"  # pragma: no cover
