"""Transparent huge pages for glibc's malloc: whether to start the command again, and the restart.

glibc >= 2.35 can ask for transparent huge pages (madvise) on the blocks malloc maps. XLA:CPU maps
its large buffers afresh every step, and with 4 KiB pages the kernel faults and zeroes each page,
so a CPU training step spends much of its time in the kernel; huge pages remove most of those
faults without changing a number (the measurements: docs/performance.md). The setting is a glibc
tunable read at process start, hence a restart. ``BEVBERT_HUGEPAGES=0`` turns it off.

Imports only the standard library: :mod:`bevbert_jax.main` calls it before anything heavy.
"""

from __future__ import annotations

import os
import platform
import sys

HUGEPAGES_TUNABLE = "glibc.malloc.hugetlb=1"
THP_MODE_FILE = "/sys/kernel/mm/transparent_hugepage/enabled"


def hugepage_env(
    environ: dict[str, str],
    *,
    system: str = sys.platform,
    libc: tuple[str, str] | None = None,
    thp_mode_file: str = THP_MODE_FILE,
) -> dict[str, str] | None:
    """The environment to start this process again with, so that glibc's malloc uses
    transparent huge pages (:data:`HUGEPAGES_TUNABLE`); None where that does not apply: not
    Linux with glibc >= 2.35, the kernel's huge pages off (``never``) or unknown,
    ``BEVBERT_HUGEPAGES=0``, or ``GLIBC_TUNABLES`` already naming the setting (the user's value
    stands, and the started process does not start again)."""
    if system != "linux" or environ.get("BEVBERT_HUGEPAGES", "1").lower() in ("0", "false", "no"):
        return None
    tunables = environ.get("GLIBC_TUNABLES", "")
    if "glibc.malloc.hugetlb" in tunables:
        return None
    name, version = libc if libc is not None else platform.libc_ver()
    try:
        if name != "glibc" or tuple(int(x) for x in version.split(".")[:2]) < (2, 35):
            return None
        with open(thp_mode_file) as f:
            mode = f.read()
    except (OSError, ValueError):
        return None
    if "[never]" in mode or "[" not in mode:
        return None
    env = dict(environ)
    env["GLIBC_TUNABLES"] = f"{tunables}:{HUGEPAGES_TUNABLE}" if tunables else HUGEPAGES_TUNABLE
    return env


def restart_with_hugepages() -> None:
    """Starts the command again under :func:`hugepage_env`, before anything heavy is imported:
    the same interpreter with the same command line (``sys.orig_argv``: the console script, or
    ``-m bevbert_jax.main``, with the interpreter's own options), so that the same code runs;
    where that fails, goes on as it is."""
    env = hugepage_env(dict(os.environ))
    if env is None or not sys.executable or len(sys.orig_argv) < 2:
        return
    try:
        sys.stdout.flush()
        sys.stderr.flush()
        os.execve(sys.executable, [sys.executable, *sys.orig_argv[1:]], env)
    except OSError:
        pass
