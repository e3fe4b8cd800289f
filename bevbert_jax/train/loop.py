"""The one training loop: its cadence (step -> log -> evaluate -> checkpoint -> best) over a
:class:`Stage`, which pre-training and fine-tuning implement.

Metrics stay on the device until a log step (``log.every``), where they are fetched together
and checked for non-finite values (naming step, task and sample ids) before anything is
written. Process 0 writes ``W/metrics.jsonl`` (and TensorBoard), draws the progress bar and
exports the best parameters; every process saves every checkpoint (orbax coordinates them,
and its policies decide which steps: every ``ckpt.every``, a preemption, the end).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Protocol

import jax

from bevbert_jax import checkpoint, logs
from bevbert_jax.errors import Preempted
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


@dataclasses.dataclass
class Window:
    """The steps since the last log step: ``(done, task, metrics, sample ids)`` of each (the
    metrics still on the device) and when the window began."""

    pending: list[tuple[int, str, Any, Sequence[int]]] = dataclasses.field(default_factory=list)
    began: float = dataclasses.field(default_factory=time.perf_counter)

    def skip(self, seconds: float) -> None:
        """Leaves ``seconds`` that were not training (a compilation, a validation) out."""
        self.began += seconds

    def seconds(self) -> float:
        return max(time.perf_counter() - self.began, 1e-9)


class Stage(Protocol):
    """What a training stage gives :func:`run`."""

    def step(self, state, s: int, window: Window) -> Any:
        """Trains step ``s`` (the one that makes ``s + 1`` updates); adds its entry to
        ``window.pending``; returns the new state."""

    def log_values(self, window: Window, fetched: list[dict]) -> tuple[dict, dict]:
        """A log step's values (written to the metrics) and progress-bar fields, from the
        window and its fetched metrics."""

    def evaluate(self, state, done: int) -> tuple[dict, float | None, Callable[[], None] | None]:
        """Validation scores, the value ``eval.best_metric`` reads from them (None: absent),
        and what else to write with a new best (or None)."""

    def summary(self, done: int, scores: dict) -> str:
        """The line a validation says."""

    def data_state(self, done: int) -> dict:
        """What a checkpoint after ``done`` updates keeps of the input (JSON)."""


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
        self.preempted: int | None = None  # the step a preemption stopped the loop at

    def log_due(self, done: int) -> bool:
        return log_due(done, int(self.cfg.log.every), self.total)

    def eval_due(self, done: int) -> bool:
        return eval_due(done, int(self.cfg.eval.every), self.total)

    def close(self, *others) -> None:
        """Waits for the checkpoints, then closes them, ``others`` (``.close()``) and the logs."""
        self.ckpts.wait_until_finished()
        self.ckpts.close()
        for o in others:
            o.close()
        self.bar.close()
        self.writer.close()

    def done_line(self, word: str) -> str:
        where = (
            f"checkpoints in {checkpoint.checkpoint_dir(self.workdir)}, "
            f"metrics in {self.workdir / 'metrics.jsonl'}"
        )
        if self.preempted is not None:
            return (
                f"preempted: stopped after {word} {self.preempted} of {self.total}, saved; "
                f"{where}; run the same command to resume"
            )
        return f"done: {word} {self.total}; {where}"


def run(stage: Stage, log: RunLog, state, start: int, say: Callable[[str], None]):
    """Steps ``start .. log.total``: each trained, logged on log steps, validated on eval steps
    (the best parameters exported), checkpointed where the policies say and at the end; a
    preemption that the hosts agree on stops it after its save (``log.preempted``). Returns the
    last state."""
    window = Window()
    for s in range(start, log.total):
        state = stage.step(state, s, window)
        done = s + 1
        if log.log_due(done):
            values, bar = stage.log_values(window, fetch_checked(window.pending))
            log.writer.write(window.pending[-1][0], values)
            log.last = values
            log.bar.update(done, **bar)
            window = Window()
        else:
            log.bar.update(done)
        if log.eval_due(done):
            t_eval = time.perf_counter()
            scores, value, also = stage.evaluate(state, done)
            seconds = time.perf_counter() - t_eval
            window.skip(seconds)
            scores["perf/eval_seconds"] = seconds
            log.writer.write(done, scores)
            log.last.update(scores)
            say(stage.summary(done, scores))
            log.best.offer(value, state, log.cfg, done, also=also)
        log.ckpts.save(done, state, stage.data_state(done))
        if log.ckpts.reached_preemption(done):
            log.preempted = done
            return state
    if log.ckpts.latest_step() != log.total:
        log.ckpts.save(log.total, state, stage.data_state(log.total), force=True)
    return state


def run_stage(stage: Stage, log: RunLog, state, start: int, say, unit: str, closing=()) -> dict:
    """:func:`run`, then the logs closed (and ``closing``, e.g. the input pipeline); returns the
    last logged metrics and says the done line.

    Raises:
      Preempted: a preemption stopped the run after its save (nothing after it may go on).
    """
    try:
        run(stage, log, state, start, say)
    finally:
        log.close(*closing)
    if log.preempted is not None:
        raise Preempted(log.done_line(unit))
    say(log.done_line(unit))
    return log.last
