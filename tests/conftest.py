"""Test setup: 8 fake CPU devices and quick compiles (before jax starts), a compilation cache,
the longest test files first, shared-data paths."""

from __future__ import annotations

import os
from pathlib import Path

# 8 fake devices; and, unless XLA_FLAGS already sets them, XLA:CPU's quicker compiles (the
# tiny models' tests are mostly compilation: about half the compile time, a slower run) and
# single-threaded Eigen (two test workers share the cores)
QUICK_XLA = {"xla_backend_optimization_level": "0", "xla_cpu_multi_thread_eigen": "false"}
_xla_flags = os.environ.get("XLA_FLAGS", "").split() + ["--xla_force_host_platform_device_count=8"]
_xla_flags += [f"--{k}={v}" for k, v in QUICK_XLA.items() if f"--{k}=" not in " ".join(_xla_flags)]
os.environ["XLA_FLAGS"] = " ".join(_xla_flags)
os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MPLBACKEND", "Agg")
# glibc's malloc on transparent huge pages, as the bevbert-jax command starts itself
# (bevbert_jax.hugepages.hugepage_env): xdist's workers start after this file is read and inherit it
from bevbert_jax.hugepages import hugepage_env  # noqa: E402 - cheap: no jax

_env = hugepage_env(dict(os.environ))
if _env is not None:
    os.environ["GLIBC_TUNABLES"] = _env["GLIBC_TUNABLES"]

import pytest  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = (REPO / ".." / "shared" / "data").resolve()


def _enable_compilation_cache() -> None:
    try:
        import jax
    except ImportError:  # pragma: no cover
        return
    cache = Path(
        os.environ.get(
            "BEVBERT_TEST_JAX_CACHE", Path.home() / ".cache" / "bevbert-jax-tests" / "jax"
        )
    )
    cache.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(cache))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


_enable_compilation_cache()


# The test files that take longest (seconds on 2 cores, 2 workers), longest first. With
# ``--dist loadfile --no-loadscope-reorder`` each file goes whole to the next free worker in
# this order, so the long ones start first and the short ones fill in around them.
LONGEST_FIRST = (
    "test_pretrain_step.py",  # ~190 s
    "test_pretrain_run.py",  # ~150 s
    "test_model.py",  # 85-140 s
    "test_finetune_run.py",  # ~135 s
    "test_kernels.py",
    "test_sharding.py",
    "test_navigate_policy.py",
    "test_model_variants.py",
    "test_convert_real_keys.py",
    "test_blocks_integration.py",
    "test_pretrain_tasks.py",
)


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: else as found


def shared_path(*parts: str) -> Path:
    """A path under ../shared/data, or a pytest skip saying it is absent."""
    p = SHARED_DATA.joinpath(*parts)
    if not p.exists():
        pytest.skip(
            f"real data not available: {p} is absent (it exists only on the "
            "developers' machines, beside the repository as ../shared/data)"
        )
    return p


@pytest.fixture
def shared_data():
    """Callable fixture: ``shared_data('R2R', 'R2R_train.json')`` -> Path or skip."""
    return shared_path


def run_cli(args: list[str], kill_when=None) -> bool:
    """Runs ``bevbert-jax ARGS`` in a process; with ``kill_when`` (a predicate polled every
    millisecond) SIGKILLs it as soon as that holds. Returns whether it was killed (a run not
    killed must succeed). The fault tests' kill -9 at a chosen point of a write."""
    import signal
    import subprocess
    import sys
    import time

    p = subprocess.Popen(
        [sys.executable, "-m", "bevbert_jax.main", *args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    while kill_when is not None and p.poll() is None:
        if kill_when():
            p.send_signal(signal.SIGKILL)
            return p.wait() == -signal.SIGKILL  # not when it ended on its own just before
        time.sleep(0.001)
    _, err = p.communicate(timeout=600)
    assert p.returncode == 0, err
    return False


def mid_shard(store: Path) -> bool:
    """An array store being written past its first shard: shard 1 committed, the next one's
    ``.partial`` files there (the kill point of the store writers' kill tests)."""
    return bool(list(store.glob("shard-00001.*.npy")) and list(store.glob("*.partial")))


def assert_same_shards(got: Path, want: Path) -> None:
    """Every shard file of the array store ``want`` is in ``got``, byte for byte, and no other."""
    names = sorted(f.name for f in want.glob("shard-*.npy"))
    assert names == sorted(f.name for f in got.glob("shard-*.npy")) and len(names) >= 8
    for name in names:
        assert (got / name).read_bytes() == (want / name).read_bytes(), name
