"""What this CPU can do for the model: its bfloat16 instructions, read from ``/proc/cpuinfo``.

XLA:CPU runs bfloat16 matmuls fast only with bf16 hardware (AMX's ``amx_bf16``, AVX-512's
``avx512_bf16``); without it a bfloat16 step is slower than float32 (docs/performance.md), so a
config that asks for bfloat16 on such a CPU gets one line saying so.
"""

from __future__ import annotations

import functools
import platform
import sys

BF16_FLAGS = ("amx_bf16", "avx512_bf16")
CPUINFO = "/proc/cpuinfo"


def cpu_flags(cpuinfo: str = CPUINFO) -> frozenset[str] | None:
    """The first processor's flags, or None where ``cpuinfo`` cannot be read (not Linux)."""
    try:
        with open(cpuinfo, encoding="utf-8", errors="replace") as f:
            for line in f:
                key, _, value = line.partition(":")
                if key.strip() in ("flags", "Features"):
                    return frozenset(value.split())
    except OSError:
        return None
    return frozenset()


def cpu_name(cpuinfo: str = CPUINFO) -> str:
    """The processor's model name (``platform.processor()`` where cpuinfo has none)."""
    try:
        with open(cpuinfo, encoding="utf-8", errors="replace") as f:
            for line in f:
                key, _, value = line.partition(":")
                if key.strip() == "model name":
                    return value.strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def bf16_flags(flags: frozenset[str] | None) -> list[str]:
    """The bf16 instruction flags among ``flags`` (empty: no bf16 hardware)."""
    return [f for f in BF16_FLAGS if f in (flags or ())]


def describe(cpuinfo: str = CPUINFO) -> str:
    """One line for benchmark tables: the CPU, its bf16 flags and its widest vector flags."""
    flags = cpu_flags(cpuinfo)
    if flags is None:
        return f"{cpu_name(cpuinfo)} (flags unknown)"
    vec = [f for f in ("avx2", "avx512f", "amx_tile") if f in flags]
    bf = bf16_flags(flags)
    return f"{cpu_name(cpuinfo)}; {', '.join(vec) or 'no avx2'}; bf16: {', '.join(bf) or 'none'}"


@functools.cache
def warn_slow_bf16(backend: str, cpuinfo: str = CPUINFO) -> str | None:
    """Prints (once) and returns the line saying this CPU lacks bf16 hardware, for a bfloat16
    config on the CPU backend; None where that does not apply or cannot be told."""
    if backend != "cpu":
        return None
    flags = cpu_flags(cpuinfo)
    if flags is None or bf16_flags(flags):
        return None
    line = (
        f"note: model.dtype=bfloat16 on a CPU without bf16 instructions ({cpu_name(cpuinfo)}: "
        f"no {' or '.join(BF16_FLAGS)}); expect it slower than float32 here"
    )
    print(line, file=sys.stderr, flush=True)
    return line
