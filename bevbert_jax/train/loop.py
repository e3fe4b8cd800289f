"""The bookkeeping both training loops share: when to log and validate, the metrics kept on the
device until a log step, the evaluation record, checkpoints and the best export.

Metrics stay on the device until a log step (``log.every``), where they are fetched together
and checked for non-finite values (naming step, task and sample ids) before anything is
written. Process 0 writes ``W/metrics.jsonl`` (and TensorBoard), draws the progress bar and
exports the best parameters; every process saves every checkpoint (orbax coordinates them).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax

from bevbert_jax import checkpoint, logs
from bevbert_jax.train.best import Best, best_metric


def log_due(done: int, every: int, total: int) -> bool:
    """Whether the step that made ``done`` updates is a log step (every ``every``, and the last)."""
    return done % every == 0 or done == total


def eval_due(done: int, every: int, total: int) -> bool:
    """:func:`log_due` for validation, which ``every <= 0`` turns off."""
    return every > 0 and log_due(done, every, total)


def fetch_checked(pending: Sequence[tuple[int, str, Any, Sequence[int]]]) -> list[dict]:
    """The host values of ``(step, task, metrics, sample ids)`` entries' metrics, fetched in one
    transfer; :class:`~bevbert_jax.logs.NonFiniteLoss` names the first non-finite one."""
    fetched = jax.device_get([m for _, _, m, _ in pending])
    for (step, task, _, ids), m in zip(pending, fetched):
        logs.check_finite(m, step, task, [int(i) for i in ids])
    return fetched


def last_update(fetched: Sequence[dict]) -> dict[str, float]:
    """``train/grad_norm`` and ``train/lr`` of the last fetched update."""
    return {
        "train/grad_norm": float(fetched[-1]["grad_norm"]),
        "train/lr": float(fetched[-1]["lr"]),
    }


class RunLog:
    """A loop's outputs in its workdir: checkpoints (``W/checkpoints``), the metrics writer, the
    progress bar, the best export, and the last logged metrics (``last``).

    Args:
      cfg: the run's config (``log``, ``ckpt``, ``eval.best_metric`` / ``best_mode``).
      workdir: the run's folder.
      start, total: the loop's first step and its end.
    """

    def __init__(self, cfg, workdir: Path, start: int, total: int):
        lead = jax.process_index() == 0
        self.cfg, self.workdir, self.total = cfg, Path(workdir), int(total)
        self.best = Best(self.workdir, *best_metric(cfg))
        self.ckpts = checkpoint.Checkpoints(checkpoint.checkpoint_dir(self.workdir), cfg)
        self.writer = logs.MetricsWriter(self.workdir, enabled=lead, start_step=start)
        self.bar = logs.Progress(
            self.total, start_step=start, enabled=bool(cfg.log.progress) and lead
        )
        self.last: dict[str, float] = {}

    def log_due(self, done: int) -> bool:
        return log_due(done, int(self.cfg.log.every), self.total)

    def eval_due(self, done: int) -> bool:
        return eval_due(done, int(self.cfg.eval.every), self.total)

    def record_eval(self, done: int, scores: dict, seconds: float) -> None:
        """Writes a validation's scores, with ``perf/eval_seconds``, and keeps them in ``last``."""
        scores["perf/eval_seconds"] = seconds
        self.writer.write(done, scores)
        self.last.update(scores)

    def save(self, done: int, state, data_state) -> None:
        self.ckpts.save(done, state, data_state)

    def save_last(self, state, data_state) -> None:
        """The end's checkpoint, unless the loop's last step saved it already."""
        if self.ckpts.latest_step() != self.total:
            self.ckpts.save(self.total, state, data_state, force=True)

    def close(self, *others) -> None:
        """Waits for the checkpoints, then closes them, ``others`` (``.close()``) and the logs."""
        self.ckpts.wait_until_finished()
        self.ckpts.close()
        for o in others:
            o.close()
        self.bar.close()
        self.writer.close()

    def done_line(self, word: str) -> str:
        return (
            f"done: {word} {self.total}; checkpoints in {checkpoint.checkpoint_dir(self.workdir)}, "
            f"metrics in {self.workdir / 'metrics.jsonl'}"
        )
