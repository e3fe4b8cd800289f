"""The best parameters so far, by ``eval.best_metric``: the rule, ``W/best.json`` and the
export to ``W/best``, for both stages.

``best.json`` (``metric``, ``value``, ``step``) is written after the files it names; a resumed
run compares against the value there when it was kept for the same metric.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path

import jax

from bevbert_jax import export as export_lib
from bevbert_jax import fileio
from bevbert_jax.config import checks as config_checks

BEST_DIR = "best"  # W/best: the export of the best parameters
BEST_FILE = "best.json"


def best_metric(cfg) -> tuple[str, str]:
    """``(eval.best_metric, eval.best_mode)``: the metric name that picks the best checkpoint
    and whether larger (``max``) or smaller (``min``) is better (checked by
    :func:`bevbert_jax.config.checks.check_eval`)."""
    return str(cfg.eval.best_metric), str(cfg.eval.best_mode)


def is_better(new: float | None, best: float | None, mode: str = "max") -> bool:
    """Whether ``new`` beats ``best`` under ``mode``; a NaN or missing ``new`` never does, and
    any finite ``new`` beats a missing or NaN ``best``. Equal values are not better."""
    if mode not in config_checks.BEST_MODES:
        raise ValueError(f"mode={mode!r}; use one of {config_checks.BEST_MODES}")
    if new is None or math.isnan(float(new)):
        return False
    if best is None or math.isnan(float(best)):
        return True
    return float(new) > float(best) if mode == "max" else float(new) < float(best)


def best_so_far(workdir: Path, name: str) -> float | None:
    """The value ``W/best.json`` keeps for metric ``name`` (None: none, or another metric's)."""
    try:
        d = json.loads((Path(workdir) / BEST_FILE).read_text())
    except (OSError, ValueError):
        return None
    return float(d["value"]) if d.get("metric") == name else None


def write_best(workdir: Path, name: str, value: float, step: int) -> None:
    """``W/best.json``: the metric, its best value and the step that reached it."""
    fileio.write_json(
        Path(workdir) / BEST_FILE, dict(metric=name, value=value, step=step), indent=1
    )


class Best:
    """The best value so far of one metric in one workdir, and the export of its parameters.

    Args:
      workdir: the run's folder (``W/best``, ``W/best.json``).
      name, mode: :func:`best_metric`.
    """

    def __init__(self, workdir: Path, name: str, mode: str):
        self.workdir, self.name, self.mode = Path(workdir), name, mode
        self.value = best_so_far(self.workdir, name)

    def offer(
        self, value: float | None, state, cfg, step: int, also: Callable[[], None] | None = None
    ) -> bool:
        """Keeps ``state``'s parameters as the best when ``value`` beats the best so far:
        every process gathers them, process 0 exports them to ``W/best``, runs ``also`` (more
        files of the best) and then names the step in ``W/best.json``. Returns whether."""
        if value is None or not is_better(value, self.value, self.mode):
            return False
        self.value = value
        params = export_lib.gather_params(state)  # every process takes part
        if jax.process_index() == 0:
            export_lib.export(
                {"params": params}, self.workdir / BEST_DIR, cfg, step=step, overwrite=True
            )
            if also is not None:
                also()
            write_best(self.workdir, self.name, value, step)
        return True
