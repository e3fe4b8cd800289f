"""Training logs: ``metrics.jsonl``, TensorBoard scalars, a progress bar, compile times and the
non-finite check.

Layout of a workdir ``W`` (only process 0 writes; every other process writes nothing)::

    W/metrics.jsonl        one JSON object per line: {"step": 300, "train/mlm/loss": 2.31, ...}
    W/tensorboard/         TensorBoard event files (``tensorboard --logdir W`` finds them)

Metric names follow the house style: ``train/<task>/loss``, ``eval/<split>/<metric>``,
``perf/examples_per_sec``, ``perf/compile_seconds/<task>``.

``metrics.jsonl`` is append-only: a resumed run appends to it and never truncates it, so a run
stopped after its last checkpoint leaves rows for steps that the resumed run writes again, and
one step may have several rows (train metrics, eval metrics, a compile time); a reader that wants
one value per (step, key) merges the rows of a step, later rows winning (:func:`read_metrics`
returns the rows in file order). Non-finite values are written as the strings ``"nan"``,
``"inf"`` and ``"-inf"`` (strict JSON has no NaN; ``float()`` reads them back).

Event files are written with the TF-free writer of the ``tensorboard`` package
(``EventFileWriter`` + ``Summary.Value.simple_value``); every writer opens a new event file in
``W/tensorboard/``. A resumed run passes ``start_step`` (the restored checkpoint's step): its
event file then starts with a ``SessionLog.START`` at ``start_step + 1``, on which TensorBoard
drops the earlier run's points from that step on, so the curves show each step once.

Typical use in a training loop::

    writer = MetricsWriter(workdir, start_step=step)
    compile_log = CompileLog(writer)
    progress = Progress(total_steps, start_step=step, enabled=cfg.log.progress)
    for step in range(step + 1, total_steps + 1):
        state, metrics = compile_log.timed_call(task, train_step[task], state, batch, step=step)
        if step % cfg.log.every == 0:
            metrics = jax.device_get(metrics)
            check_finite(metrics, step, task, batch_ids)
            writer.write(step, {f"train/{task}/loss": metrics["loss"], ...})
        progress.update(step, examples_per_sec=rate, loss=metrics["loss"])
    progress.close(); writer.close()
"""

from __future__ import annotations

import json
import logging
import math
import os
import sys
import time
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import IO, Any

import jax
import numpy as np
from tensorboard.compat.proto import event_pb2, summary_pb2
from tensorboard.summary.writer.event_file_writer import EventFileWriter
from tqdm import tqdm

log = logging.getLogger(__name__)

METRICS_FILE = "metrics.jsonl"
TENSORBOARD_DIR = "tensorboard"
# At most this many sample ids go into a NonFiniteLoss message; all of them stay on the error.
_MAX_IDS_IN_MESSAGE = 64


def _is_process_zero() -> bool:
    return jax.process_index() == 0


def _to_float(name: str, value: Any) -> float:
    arr = np.asarray(value)
    if arr.size != 1:
        raise ValueError(f"metric {name!r} must be a scalar, got shape {arr.shape}")
    return float(arr.reshape(()))


def _json_number(x: float) -> float | str:
    if math.isfinite(x):
        return x
    return "nan" if math.isnan(x) else ("inf" if x > 0 else "-inf")


class _EventWriter:
    """Scalar summaries into a TensorBoard event file (no TensorFlow needed)."""

    def __init__(self, logdir: Path):
        self._event_pb2 = event_pb2
        self._summary_pb2 = summary_pb2
        self._writer = EventFileWriter(str(logdir))

    def write(self, step: int, scalars: Mapping[str, float], wall_time: float) -> None:
        summary = self._summary_pb2.Summary(
            value=[
                self._summary_pb2.Summary.Value(tag=tag, simple_value=value)
                for tag, value in scalars.items()
            ]
        )
        self._writer.add_event(
            self._event_pb2.Event(wall_time=wall_time, step=step, summary=summary)
        )
        self._writer.flush()

    def restart(self, step: int, wall_time: float) -> None:
        # TensorBoard purges every earlier point with step >= `step` when it reads this.
        start = self._event_pb2.SessionLog(status=self._event_pb2.SessionLog.START)
        self._writer.add_event(
            self._event_pb2.Event(wall_time=wall_time, step=step, session_log=start)
        )
        self._writer.flush()

    def close(self) -> None:
        self._writer.close()


class MetricsWriter:
    """Appends metrics rows to ``W/metrics.jsonl`` and scalar summaries to ``W/tensorboard/``.

    Args:
      workdir: the run's working directory (a local path); created if absent.
      enabled: whether this process writes. ``None`` (the default) means "process 0 only"
        (``jax.process_index() == 0``, asked when the writer is made). A disabled writer
        creates no file or folder and ignores every call.
      tensorboard: also write TensorBoard event files.
      start_step: the step this run resumes from (0 for a fresh run), or ``None``. When given,
        TensorBoard is told that steps after it restart here (a ``SessionLog.START`` event),
        which hides what an earlier run logged after its last checkpoint.

    The writer is a context manager; ``close()`` flushes and closes both outputs.
    """

    def __init__(
        self,
        workdir: str | os.PathLike,
        *,
        enabled: bool | None = None,
        tensorboard: bool = True,
        start_step: int | None = None,
    ):
        self.workdir = Path(workdir)
        self.enabled = _is_process_zero() if enabled is None else bool(enabled)
        self.path = self.workdir / METRICS_FILE
        self.tensorboard_dir = self.workdir / TENSORBOARD_DIR
        self._file: IO[str] | None = None
        self._events: _EventWriter | None = None
        if not self.enabled:
            return
        self.workdir.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "a", encoding="utf-8")
        # A run killed mid-write leaves a torn last line; end it so our first row stands alone.
        if self._file.tell() > 0 and not _ends_with_newline(self.path):
            self._file.write("\n")
            self._file.flush()
        if tensorboard:
            self._events = _EventWriter(self.tensorboard_dir)
            if start_step is not None:
                self._events.restart(int(start_step) + 1, wall_time=time.time())

    def write(self, step: int, metrics: Mapping[str, Any]) -> None:
        """Writes one row: ``{"step": step, **metrics}``, flushed to the OS before returning.

        Args:
          step: the training step the metrics belong to.
          metrics: name -> scalar (python number, numpy or jax scalar / size-1 array).
        """
        if not self.enabled:
            return
        if self._file is None:
            raise RuntimeError("MetricsWriter is closed")
        if "step" in metrics:
            raise ValueError("'step' is a reserved key; pass the step as the first argument")
        scalars = {}
        for name, value in metrics.items():
            if not isinstance(name, str) or not name:
                raise ValueError(f"metric names must be non-empty strings, got {name!r}")
            scalars[name] = _to_float(name, value)
        step = int(step)
        row = {"step": step, **{k: _json_number(v) for k, v in scalars.items()}}
        self._file.write(json.dumps(row, allow_nan=False) + "\n")
        self._file.flush()
        if self._events is not None and scalars:
            self._events.write(step, scalars, wall_time=time.time())

    def close(self) -> None:
        """Flushes and closes the outputs (idempotent)."""
        if self._file is not None:
            self._file.close()
            self._file = None
        if self._events is not None:
            self._events.close()
            self._events = None

    def __enter__(self) -> MetricsWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _ends_with_newline(path: Path) -> bool:
    with open(path, "rb") as f:
        f.seek(-1, os.SEEK_END)
        return f.read(1) == b"\n"


def read_metrics(workdir: str | os.PathLike) -> list[dict[str, Any]]:
    """The rows of ``W/metrics.jsonl`` in file order (``[]`` if it does not exist).

    A torn line (a run killed mid-write) is skipped with a warning; non-finite values come back
    as floats.
    """
    path = Path(workdir) / METRICS_FILE
    if not path.exists():
        return []
    rows = []
    with open(path, encoding="utf-8") as f:
        for lineno, line in enumerate(f, 1):
            if not line.strip():
                continue
            try:
                row = json.loads(line)
            except json.JSONDecodeError:
                log.warning("%s:%d is not a JSON object (a torn write?); skipped", path, lineno)
                continue
            rows.append({k: (v if k == "step" else float(v)) for k, v in row.items()})
    return rows


class NonFiniteLoss(RuntimeError):
    """A loss or metric was NaN or infinite; the message names the step, task and sample ids.

    Attributes:
      step, task: where it happened.
      sample_ids: every sample id of the batch (the message shows at most 64).
      bad: name -> value of each non-finite metric (arrays reduced to their first bad value).
    """

    def __init__(self, step: int, task: str, sample_ids: list, bad: dict[str, float]):
        self.step, self.task, self.sample_ids, self.bad = step, task, sample_ids, bad
        shown = sample_ids[:_MAX_IDS_IN_MESSAGE]
        more = len(sample_ids) - len(shown)
        ids = ", ".join(str(i) for i in shown) + (f", ... ({more} more)" if more > 0 else "")
        what = ", ".join(f"{k}={v}" for k, v in bad.items())
        super().__init__(
            f"non-finite {what} at step {step}, task {task!r}; sample ids of the batch: [{ids}]"
        )


def check_finite(
    metrics: Mapping[str, Any], step: int, task: str, sample_ids: Iterable[Any]
) -> None:
    """Raises :class:`NonFiniteLoss` if any value in ``metrics`` is NaN or +-inf.

    Args:
      metrics: name -> scalar or array (host values: ``jax.device_get`` them first, on log
        steps only, so the check adds no device->host copy to ordinary steps).
      step: the step the metrics come from.
      task: the task of that step.
      sample_ids: the ids of the batch's samples (any printable values; a numpy array is fine).
    """
    bad = {}
    for name, value in metrics.items():
        arr = np.asarray(value)
        if not np.issubdtype(arr.dtype, np.number) or np.issubdtype(arr.dtype, np.integer):
            continue
        finite = np.isfinite(arr)
        if not finite.all():
            bad[name] = float(arr[~finite].flat[0])
    if bad:
        ids = np.asarray(sample_ids).reshape(-1).tolist() if sample_ids is not None else []
        raise NonFiniteLoss(int(step), task, ids, bad)


def progress_enabled(requested: bool = True, stream: IO | None = None) -> bool:
    """Whether a progress bar should draw: asked for (``cfg.log.progress``), on process 0, and
    ``stream`` (default stderr, where tqdm draws) is a terminal."""
    stream = sys.stderr if stream is None else stream
    isatty = getattr(stream, "isatty", None)
    return bool(requested) and _is_process_zero() and isatty is not None and isatty()


class Progress:
    """A tqdm bar over training steps that knows where a resumed run starts.

    ``n`` and ``total`` are tracked here whether or not the bar draws, so callers and tests can
    read them on every process.

    Args:
      total_steps: the run's last step.
      start_step: the step the run starts from (the restored checkpoint's step, 0 for a new run).
      enabled: ``None`` or ``True``: draw only if :func:`progress_enabled` says so (process 0
        and a terminal); ``False``: never draw (``cfg.log.progress=False``). ``force=True``
        draws regardless (tests pass a StringIO as ``file``).
      file: where to draw (default stderr).
      desc: the bar's label.
    """

    def __init__(
        self,
        total_steps: int,
        *,
        start_step: int = 0,
        enabled: bool | None = None,
        force: bool = False,
        file: IO | None = None,
        desc: str = "train",
    ):
        if not 0 <= start_step <= total_steps:
            raise ValueError(f"start_step {start_step} outside [0, total_steps={total_steps}]")
        self.total = int(total_steps)
        self.n = int(start_step)
        draw = force or progress_enabled(enabled is not False, file)
        self._bar = tqdm(
            total=self.total,
            initial=self.n,
            disable=not draw,
            file=file,
            desc=desc,
            unit="step",
            dynamic_ncols=True,
            smoothing=0.1,
        )

    @property
    def drawing(self) -> bool:
        return not self._bar.disable

    def update(
        self, step: int, *, examples_per_sec: float | None = None, loss: float | None = None
    ) -> None:
        """Moves the bar to ``step`` (absolute) and shows the latest rate and loss."""
        step = int(step)
        if step < self.n:
            raise ValueError(f"progress went backwards: step {step} after {self.n}")
        delta, self.n = step - self.n, step
        if not self.drawing:
            return
        postfix = []
        if examples_per_sec is not None:
            postfix.append(f"{float(examples_per_sec):.1f} ex/s")
        if loss is not None:
            postfix.append(f"loss {float(np.asarray(loss)):.4f}")
        if postfix:
            self._bar.set_postfix_str(", ".join(postfix), refresh=False)
        self._bar.update(delta)

    def close(self) -> None:
        self._bar.close()

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class CompileLog:
    """Logs each task's compile time once: "compiled <task> step in X.X s" to the python logger
    (on every process) and ``perf/compile_seconds/<task>`` to the metrics writer (process 0).

    Either pass a duration you measured (``record``, e.g. around ``jitted.lower(...).compile()``)
    or let ``timed_call`` time the first call of a task's jitted step. That time is compile
    plus one execution (the call is waited on with ``jax.block_until_ready``); later calls go
    straight through without blocking.

    Args:
      writer: where ``perf/compile_seconds/<task>`` goes (optional).
      logger: the python logger (default this module's).
    """

    def __init__(
        self, writer: MetricsWriter | None = None, *, logger: logging.Logger | None = None
    ):
        self.writer = writer
        self.logger = logger or log
        self.seconds: dict[str, float] = {}

    def record(self, task: str, seconds: float, *, step: int) -> bool:
        """Logs ``task``'s compile time unless it was logged already; returns whether it was."""
        if task in self.seconds:
            return False
        self.seconds[task] = float(seconds)
        self.logger.info("compiled %s step in %.1f s", task, seconds)
        if self.writer is not None:
            self.writer.write(step, {f"perf/compile_seconds/{task}": seconds})
        return True

    def timed_call(self, task: str, fn: Callable, *args, step: int, **kwargs):
        """``fn(*args, **kwargs)``; the first call for ``task`` is timed and recorded."""
        if task in self.seconds:
            return fn(*args, **kwargs)

        start = time.perf_counter()
        out = jax.block_until_ready(fn(*args, **kwargs))
        self.record(task, time.perf_counter() - start, step=step)
        return out
