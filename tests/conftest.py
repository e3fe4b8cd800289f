"""Test setup: 8 fake CPU devices (before jax starts), a compilation cache, shared-data paths."""

from __future__ import annotations

import os
from pathlib import Path

os.environ["XLA_FLAGS"] = (
    os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=8"
).strip()
os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MPLBACKEND", "Agg")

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
