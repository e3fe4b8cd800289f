"""The pre-training input pipeline: deterministic, resumable, per-process batches of one task.

Order (a function of the config's seed and the step only, so every host agrees without
talking and a restored run reads exactly what an uninterrupted one would):

- The task of step ``s`` is :func:`~bevbert_jax.pretrain.tasks.task_for_step` ``(seed, s)``.
- Each task has its own stream over its :func:`~bevbert_jax.pretrain.tasks.eligible_indices`:
  epoch ``e`` is the permutation :func:`epoch_order` ``(seed, e, task)`` of them, epochs follow
  each other without a gap. The global batch of a step is the next ``batch_size`` items of its
  task's stream (a batch may straddle two epochs, so every eligible sample is read exactly once
  per epoch and none is dropped); its examples are built with
  :func:`~bevbert_jax.pretrain.tasks.example_rng` ``(seed, epoch, index, task)``.
- The pipeline's position is a per-task cursor ``(epoch, position)`` into that stream plus the
  step: :meth:`TrainPipeline.get_state` returns it as a small JSON-able dict (``STATE_VERSION``)::

      {"version": 1, "step": 120, "cursors": {"mlm": [3, 16], "hsap": [0, 40], "msi": [1, 8]},
       "seed": 0, "batch_size": 8, "tasks": ["mlm", "hsap", "msi"], "ratios": [5.0, 5.0, 1.0],
       "eligible": {"mlm": 42, "hsap": 300, "msi": 300}}

  The last five keys fingerprint the order; :meth:`TrainPipeline.set_state` refuses a state
  whose fingerprint differs from the pipeline's (naming the keys), since its cursors would
  point into another order.

Hosts: process ``p`` of ``n`` builds only rows ``p * b : (p + 1) * b`` (``b = batch_size / n``) of
each global batch; :func:`to_global` assembles the global ``jax.Array`` of each field with
``jax.make_array_from_process_local_data`` over the mesh's ``'data'`` axis.

Workers (grain 0.2.19, ``grain.python``): the steps from the start step on are a lazy
``MapDataset.range(start, ...)`` mapped by a picklable step builder (:class:`_StepBuilder`,
which rebuilds a step's rows from the start cursors alone). ``data.num_workers == 0`` iterates it
in-process (``to_iter_dataset`` with no read threads); ``> 0`` adds ``mp_prefetch`` with that many
spawned processes, each building whole local batches of the steps ``start + w, start + w + W,
...``; grain interleaves them back in step order, so the batches do not depend on the worker
count. grain's own iterator state is not used: restoring rebuilds the grain dataset from the
restored cursors (the worker processes restart). On top, a background thread keeps
``prefetch`` finished batches queued, and :attr:`TrainPipeline.wait_seconds` is the time the
consumer spent blocked on that queue (the benchmark's data-wait share). 0 workers is the
default because on small CPUs each batch crossing a process boundary costs more than a worker
saves (the measurements: docs/performance.md).

Evaluation (:class:`EvalPipeline`): per task, one fixed pass over a split's eligible samples in
ascending order (no shuffle; masks from ``example_rng(seed, 0, index, task)``, the same every
round), padded to whole global batches by repeating the task's first sample with
``valid = False`` so that metrics weighted by ``valid`` ignore the padding.

Nothing here imports jax at module level: spawned grain workers import this module.
"""

from __future__ import annotations

import collections
import dataclasses
import queue
import threading
import time
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np

from bevbert_jax.config import names as registry
from bevbert_jax.pretrain import tasks as tasks_lib

STATE_VERSION = 1
_SHUFFLE_SALT = 0x53485546  # "SHUF": the epoch orders never share a stream with the examples
_FINGERPRINT = ("seed", "batch_size", "tasks", "ratios", "eligible")
_RANGE_END = 2**62  # the training stream is endless; grain's range is lazy


@dataclasses.dataclass(frozen=True)
class Batch:
    """One step's local batch.

    Attributes:
      step: the training step (evaluation: the batch's number within its task's pass).
      task: the canonical task name.
      arrays: ``{name: [b, ...]}`` with exactly ``batch.batch_spec(config, tasks=(task,))``'s
        fields, shapes and dtypes, ``b`` = this process's rows.
      indices: int64 ``[b]`` dataset indices of the rows (for error messages naming samples).
      epochs: int64 ``[b]`` the epoch each row was read in (evaluation: 0).
      valid: bool ``[b]``: False for evaluation padding; all True in training.
    """

    step: int
    task: str
    arrays: dict[str, np.ndarray]
    indices: np.ndarray
    epochs: np.ndarray
    valid: np.ndarray


# ---- the order ----------------------------------------------------------------------------------


def epoch_order(eligible: np.ndarray, seed: int, epoch: int, task: str) -> np.ndarray:
    """Epoch ``epoch``'s order of a task's eligible indices: a permutation from (seed, epoch, task).

    Args:
      eligible: the task's eligible dataset indices (``tasks.eligible_indices``).
      seed: the run's seed; epoch: the pass, >= 0; task: a task name or alias.
    """
    code = registry.TASKS.index(registry.canonical_task(task))
    seq = np.random.SeedSequence([int(seed), int(epoch), code, _SHUFFLE_SALT])
    return np.random.default_rng(seq).permutation(np.asarray(eligible, np.int64))


class _Orders:
    """The per-task streams: ``take(task, cursor, rows)`` -> (indices, epochs); epochs cached."""

    def __init__(self, eligible: dict[str, np.ndarray], seed: int):
        self.eligible, self.seed = eligible, int(seed)
        self._cache: collections.OrderedDict = collections.OrderedDict()

    def order(self, task: str, epoch: int) -> np.ndarray:
        key = (task, epoch)
        if key not in self._cache:
            self._cache[key] = epoch_order(self.eligible[task], self.seed, epoch, task)
            while len(self._cache) > 4 * len(self.eligible):
                self._cache.popitem(last=False)
        return self._cache[key]

    def take(self, task: str, flat: int, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Items ``flat + rows`` of a task's stream (``flat`` = epoch * n + position)."""
        n = len(self.eligible[task])
        pos = flat + np.asarray(rows, np.int64)
        epochs = pos // n
        idx = np.empty(len(pos), np.int64)
        for e in np.unique(epochs):
            sel = epochs == e
            idx[sel] = self.order(task, int(e))[pos[sel] % n]
        return idx, epochs


def _local_rows(batch_size: int, process_index: int, process_count: int) -> np.ndarray:
    if process_count < 1 or not 0 <= process_index < process_count:
        raise ValueError(f"process_index {process_index} of process_count {process_count}")
    if batch_size % process_count:
        raise ValueError(
            f"batch_size {batch_size} is not divisible by the {process_count} "
            "processes; make the global batch a multiple of the process count"
        )
    b = batch_size // process_count
    return np.arange(process_index * b, (process_index + 1) * b, dtype=np.int64)


def _process(process_index: int | None, process_count: int | None) -> tuple[int, int]:
    if process_index is None or process_count is None:
        import jax  # lazy: start-up (grain workers import this module without jax)

        process_index = jax.process_index() if process_index is None else process_index
        process_count = jax.process_count() if process_count is None else process_count
    return int(process_index), int(process_count)


class _StepBuilder:
    """Picklable ``step -> Batch`` for the steps at and after ``start`` (a grain map function).

    It rebuilds the cursors of any later step from the start cursors alone by replaying the task
    draws (remembering the last step it reached, so a worker's increasing steps cost O(1) each).
    """

    def __init__(
        self,
        ds,
        builder,
        seed: int,
        names: Sequence[str],
        ratios: Sequence[float],
        eligible: dict[str, np.ndarray],
        batch_size: int,
        rows: np.ndarray,
        start: int,
        cursors: dict[str, int],
    ):
        self.ds, self.builder, self.seed = ds, builder, int(seed)
        self.names, self.ratios = tuple(names), tuple(float(r) for r in ratios)
        self.batch_size, self.rows = int(batch_size), rows
        self.orders = _Orders(eligible, seed)
        self.start, self.start_cursors = int(start), dict(cursors)
        self._at, self._cursors = self.start, dict(cursors)

    def task(self, step: int) -> str:
        return registry.canonical_task(
            tasks_lib.task_for_step(self.seed, step, self.names, self.ratios)
        )

    def cursors(self, step: int) -> dict[str, int]:
        """Flat cursors (epoch * n + position per task) before ``step``'s batch is taken."""
        if step < self.start:
            raise ValueError(f"step {step} is before the pipeline's start step {self.start}")
        if step < self._at:
            self._at, self._cursors = self.start, dict(self.start_cursors)
        while self._at < step:
            self._cursors[self.task(self._at)] += self.batch_size
            self._at += 1
        return self._cursors

    def __call__(self, step: int) -> Batch:
        step = int(step)
        task = self.task(step)
        idx, epochs = self.orders.take(task, self.cursors(step)[task], self.rows)
        examples = [
            self.builder.example(self.ds, int(i), task, self.seed, int(e))
            for i, e in zip(idx, epochs)
        ]
        return _item(step, task, tasks_lib.collate(examples), idx, epochs, np.ones(len(idx), bool))


def _item(step, task, arrays, indices, epochs, valid) -> dict[str, Any]:
    # What crosses from a grain worker: a plain tree of arrays, which grain moves through
    # shared memory. (A dataclass would be pickled whole through the result pipe, and a worker
    # still holding a large unread result there cannot exit: closing waited 25 s for it.)
    return dict(
        step=np.int64(step), task=task, arrays=arrays, indices=indices, epochs=epochs, valid=valid
    )


def _batch(item: dict[str, Any]) -> Batch:
    return Batch(
        int(item["step"]),
        str(item["task"]),
        {k: np.asarray(v) for k, v in item["arrays"].items()},
        np.asarray(item["indices"]),
        np.asarray(item["epochs"]),
        np.asarray(item["valid"]),
    )


# ---- the background queue ---------------------------------------------------------------------


class _Prefetcher:
    """Iterates a grain IterDataset in a daemon thread, keeping up to ``size`` items queued."""

    _DONE = object()

    def __init__(self, dataset, size: int):
        self._queue: queue.Queue = queue.Queue(maxsize=max(int(size), 1))
        self._stop = threading.Event()
        self._iter = iter(dataset)
        self._thread = threading.Thread(target=self._run, daemon=True, name="bevbert-input")
        self._thread.start()

    def _put(self, item) -> bool:
        while not self._stop.is_set():
            try:
                self._queue.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def _run(self) -> None:
        try:
            for item in self._iter:
                if not self._put(_batch(item)):
                    return
            self._put(self._DONE)
        except BaseException as e:  # re-raised in the consumer
            self._put(e)

    def get(self):
        item = self._queue.get()
        if item is self._DONE:
            self._queue.put(item)  # later calls see the end too
            raise StopIteration
        if isinstance(item, BaseException):
            raise item
        return item

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=30)
        close = getattr(self._iter, "close", None)
        if close is not None:
            close()  # mp_prefetch's worker processes


def _grain_dataset(source, fn, num_workers: int, prefetch: int):
    """``source`` (a grain range or sequence) mapped by ``fn``, in-process or in workers."""
    import grain.python as gp  # lazy: start-up (grain imports jax)

    ds = gp.MapDataset.source(source) if not isinstance(source, gp.MapDataset) else source
    it = ds.map(fn).to_iter_dataset(gp.ReadOptions(num_threads=0, prefetch_buffer_size=0))
    if num_workers > 0:
        it = it.mp_prefetch(
            gp.MultiprocessingOptions(
                num_workers=num_workers, per_worker_buffer_size=max(prefetch, 1)
            )
        )
    return it


class _Timed:
    """The consumer side shared by the train and eval pipelines: timing and closing."""

    _prefetcher: _Prefetcher | None = None

    def __init__(self):
        self.wait_seconds = 0.0  # the consumer's time blocked waiting for a batch
        self.batches = 0
        self.examples = 0

    def _next_item(self) -> Batch:
        t = time.perf_counter()
        try:
            item = self._prefetcher.get()
        finally:
            self.wait_seconds += time.perf_counter() - t
        self.batches += 1
        self.examples += len(item.indices)
        return item

    def _adopt(self, setup: _Setup) -> None:
        for field in dataclasses.fields(setup):
            setattr(self, field.name, getattr(setup, field.name))

    def stats(self) -> dict[str, float]:
        """``wait_seconds`` (consumer blocked on data), ``batches``, ``examples`` so far."""
        return dict(wait_seconds=self.wait_seconds, batches=self.batches, examples=self.examples)

    def close(self) -> None:
        """Stops the background thread and any worker processes."""
        if self._prefetcher is not None:
            self._prefetcher.close()
            self._prefetcher = None

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:  # interpreter shutdown
            pass


@dataclasses.dataclass(frozen=True)
class _Setup:
    """What both pipelines resolve from the config and their overrides (:func:`_setup`)."""

    names: tuple[str, ...]  # the task names as given
    tasks: tuple[str, ...]  # their canonical names
    batch_size: int  # global
    seed: int
    num_workers: int
    rows: np.ndarray  # this process's rows of each global batch
    builder: Any  # the tasks' ExampleBuilder
    eligible: dict[str, np.ndarray]  # canonical task -> its eligible sample indices


def _setup(
    config,
    ds,
    builder,
    tokenizer,
    batch_size,
    seed,
    names,
    num_workers,
    prefetch,
    process_index,
    process_count,
):
    names = tuple(config.tasks.names if names is None else names)
    batch_size = int(config.batch_size if batch_size is None else batch_size)
    seed = int(config.seed if seed is None else seed)
    workers = int(config.data.num_workers if num_workers is None else num_workers)
    if workers < 0 or int(prefetch) < 1:
        raise ValueError(f"num_workers {workers} must be >= 0 and prefetch {prefetch} >= 1")
    pi, pc = _process(process_index, process_count)
    rows = _local_rows(batch_size, pi, pc)
    builder = builder if builder is not None else tasks_lib.ExampleBuilder(config, tokenizer)
    canon = registry.canonical_tasks(names)
    if len(set(canon)) != len(canon):
        raise ValueError(f"tasks {names} name a task twice")
    eligible = {t: tasks_lib.eligible_indices(ds, t) for t in canon}
    return _Setup(names, canon, batch_size, seed, workers, rows, builder, eligible)


# ---- training -----------------------------------------------------------------------------------


class TrainPipeline(_Timed):
    """The endless, deterministic stream of training batches (module doc).

    Args:
      config: the experiment config (``seed``, ``batch_size``, ``tasks.names``/``ratios``,
        ``data.num_workers``, and what the example builders read).
      ds: the training split's dataset (:class:`~bevbert_jax.maps.dataset.MapsDataset`);
        it must pickle when ``num_workers > 0``.
      builder: the :class:`~bevbert_jax.pretrain.tasks.ExampleBuilder` (default: one from
        ``config`` and ``tokenizer``).
      batch_size, seed, tasks, ratios, num_workers: override the config's values.
      prefetch: batches kept ready by the background thread (and per worker).
      process_index, process_count: this process's share (default: jax's).
      state: a :meth:`get_state` dict to start from (default: step 0, every cursor at 0).
      repeats: ``{task: int [M]}``: how many times each dataset sample stands in that task's
        epochs (default once; pre-training's ``tasks.hsap_text_repeat``).

    ``next(pipeline)`` gives the next :class:`Batch`.
    """

    def __init__(
        self,
        config,
        ds,
        *,
        builder=None,
        tokenizer=None,
        batch_size: int | None = None,
        seed: int | None = None,
        tasks: Sequence[str] | None = None,
        ratios: Sequence[float] | None = None,
        num_workers: int | None = None,
        prefetch: int = 2,
        process_index: int | None = None,
        process_count: int | None = None,
        state: dict[str, Any] | None = None,
        repeats: dict[str, np.ndarray] | None = None,
    ):
        super().__init__()
        self._adopt(
            _setup(
                config,
                ds,
                builder,
                tokenizer,
                batch_size,
                seed,
                tasks,
                num_workers,
                prefetch,
                process_index,
                process_count,
            )
        )
        for t, rep in (repeats or {}).items():  # sample i stands rep[i] times in its epochs
            t = registry.canonical_task(t)
            if t in self.eligible:
                idx = self.eligible[t]
                self.eligible[t] = np.repeat(idx, np.asarray(rep, np.int64)[idx])
        self.ratios = tuple(float(r) for r in (config.tasks.ratios if ratios is None else ratios))
        tasks_lib.task_for_step(self.seed, 0, self.names, self.ratios)  # validates the ratios
        empty = [t for t, r in zip(self.tasks, self.ratios) if r > 0 and not len(self.eligible[t])]
        if empty:
            raise ValueError(f"tasks {empty} have no eligible samples in {ds!r}")
        self.ds, self.prefetch = ds, int(prefetch)
        self._step, self._cursors = 0, {t: 0 for t in self.tasks}
        if state is not None:
            self.set_state(state)

    # ---- state ----------------------------------------------------------------------------
    def _fingerprint(self) -> dict[str, Any]:
        return dict(
            seed=self.seed,
            batch_size=self.batch_size,
            tasks=list(self.tasks),
            ratios=list(self.ratios),
            eligible={t: int(len(v)) for t, v in self.eligible.items()},
        )

    def get_state(self) -> dict[str, Any]:
        """The position after the last batch returned: JSON-able (module doc)."""
        cursors = {}
        for t in self.tasks:
            n = max(len(self.eligible[t]), 1)
            cursors[t] = [self._cursors[t] // n, self._cursors[t] % n]
        return dict(version=STATE_VERSION, step=self._step, cursors=cursors, **self._fingerprint())

    def set_state(self, state: dict[str, Any]) -> None:
        """Moves to a :meth:`get_state` position; the next batch is the one after it.

        Raises:
          ValueError: another version, or a state of another order (seed, batch size, tasks,
            ratios or eligible counts differ; the message lists the differences).
        """
        if state.get("version") != STATE_VERSION:
            raise ValueError(
                f"input state version {state.get('version')!r}; this pipeline "
                f"reads version {STATE_VERSION}"
            )
        mine = self._fingerprint()
        diff = {k: (state.get(k), mine[k]) for k in _FINGERPRINT if state.get(k) != mine[k]}
        if diff:
            text = "; ".join(f"{k}: saved {a!r}, now {b!r}" for k, (a, b) in diff.items())
            raise ValueError(f"the saved input state belongs to another data order ({text})")
        cursors = {}
        for t in self.tasks:
            epoch, pos = (int(v) for v in state["cursors"][t])
            n = len(self.eligible[t])
            if epoch < 0 or not 0 <= pos < max(n, 1):
                raise ValueError(
                    f"input state cursor of {t} = {[epoch, pos]} is outside its {n} samples"
                )
            cursors[t] = epoch * n + pos
        self.close()
        self._step, self._cursors = int(state["step"]), cursors

    @property
    def step(self) -> int:
        """The step of the next batch."""
        return self._step

    # ---- iteration ------------------------------------------------------------------------
    def _step_builder(self) -> _StepBuilder:
        return _StepBuilder(
            self.ds,
            self.builder,
            self.seed,
            self.names,
            self.ratios,
            self.eligible,
            self.batch_size,
            self.rows,
            self._step,
            self._cursors,
        )

    def _start(self) -> None:
        import grain.python as gp  # lazy: start-up (grain imports jax)

        steps = gp.MapDataset.range(self._step, _RANGE_END)
        dataset = _grain_dataset(steps, self._step_builder(), self.num_workers, self.prefetch)
        self._prefetcher = _Prefetcher(dataset, self.prefetch)

    def __iter__(self) -> Iterator[Batch]:
        return self

    def __next__(self) -> Batch:
        if self._prefetcher is None:
            self._start()
        b = self._next_item()
        if b.step != self._step:  # a broken invariant, not a user error
            raise RuntimeError(
                f"input pipeline out of order: got step {b.step}, expected {self._step}"
            )
        self._cursors[b.task] += self.batch_size
        self._step += 1
        return b


# ---- evaluation ---------------------------------------------------------------------------------


OTHER_TEXT = ("other_txt_ids", "other_txt_mask")


def text_partners(eligible: np.ndarray) -> dict[int, int]:
    """The grounding check's partner of each HSAP sample: the eligible sample half the split
    away (``eligible[(k + n // 2) % n]`` for the k-th). Samples are stored path by path, so the
    partner's instruction describes another path (a roll within a batch would mostly pair
    the prefixes of one path, whose instructions say the same)."""
    n = len(eligible)
    return {int(eligible[k]): int(eligible[(k + n // 2) % n]) for k in range(n)}


def evenly_spaced(indices: np.ndarray, most: int) -> np.ndarray:
    """At most ``most`` of ``indices``, spread evenly over them (all of them when they are
    fewer): validation subsets that cover every house and path length of a split."""
    n = len(indices)
    if n <= most:
        return indices
    return indices[(np.arange(most) * n) // most]


class _EvalBuilder:
    """Picklable ``(task, number, indices, valid) -> Batch`` of the eval pass. HSAP batches
    also carry ``other_txt_ids`` / ``other_txt_mask``: each row's :func:`text_partners`
    instruction (for ``hsap/shuffled_text_fused_acc``)."""

    def __init__(self, ds, builder, seed: int, partners: dict[int, int] | None = None):
        self.ds, self.builder, self.seed = ds, builder, int(seed)
        self.partners = partners or {}

    def __call__(self, item) -> Batch:
        task, number, idx, valid = item
        examples = [self.builder.example(self.ds, int(i), task, self.seed, 0) for i in idx]
        arrays = tasks_lib.collate(examples)
        if task == "hsap" and self.partners:
            others = [self.ds.instruction(self.partners[int(i)]) for i in idx]
            for j, (key, name) in enumerate(zip(("txt_ids", "txt_mask"), OTHER_TEXT)):
                arrays[name] = np.stack([o[j] for o in others]).astype(arrays[key].dtype)
        return _item(number, task, arrays, idx, np.zeros(len(idx), np.int64), valid)


class EvalPipeline(_Timed):
    """One fixed pass over a split per task, in whole padded batches (module doc).

    Args: as :class:`TrainPipeline` (``ds`` is the evaluation split's dataset); ``tasks``
    defaults to ``config.tasks.names``; tasks without eligible samples are skipped.

    Iterating gives, task after task, :class:`Batch` es whose ``valid`` marks the real rows;
    each eligible sample of each task is a valid row exactly once over all processes.
    Iterating again starts a new, identical pass.
    """

    def __init__(
        self,
        config,
        ds,
        *,
        builder=None,
        tokenizer=None,
        batch_size: int | None = None,
        seed: int | None = None,
        tasks: Sequence[str] | None = None,
        num_workers: int | None = None,
        prefetch: int = 2,
        process_index: int | None = None,
        process_count: int | None = None,
    ):
        super().__init__()
        self._adopt(
            _setup(
                config,
                ds,
                builder,
                tokenizer,
                batch_size,
                seed,
                tasks,
                num_workers,
                prefetch,
                process_index,
                process_count,
            )
        )
        self.ds, self.prefetch = ds, int(prefetch)
        most = int(config.eval.get("max_samples", 0))
        if most > 0:  # an evenly spaced, fixed subset: the same rows at every validation
            self.eligible = {t: evenly_spaced(idx, most) for t, idx in self.eligible.items()}

    def plan(self) -> list[tuple[str, int, np.ndarray, np.ndarray]]:
        """``(task, number, local indices, local valid)`` of every batch of the pass."""
        out = []
        for t in self.tasks:
            idx = self.eligible[t]
            n = len(idx)
            for j in range(-(-n // self.batch_size)):
                pos = j * self.batch_size + self.rows
                valid = pos < n
                out.append((t, j, idx[np.where(valid, pos, 0)], valid))
        return out

    def num_batches(self) -> dict[str, int]:
        """Batches per task in one pass."""
        return {t: -(-len(self.eligible[t]) // self.batch_size) for t in self.tasks}

    def __iter__(self) -> Iterator[Batch]:
        self.close()
        plan = self.plan()
        if not plan:
            return
        self._prefetcher = _Prefetcher(
            _grain_dataset(
                plan,
                _EvalBuilder(
                    self.ds,
                    self.builder,
                    self.seed,
                    text_partners(self.eligible["hsap"]) if "hsap" in self.eligible else None,
                ),
                self.num_workers,
                self.prefetch,
            ),
            self.prefetch,
        )
        try:
            while True:
                try:
                    yield self._next_item()
                except StopIteration:
                    return
        finally:
            self.close()


# ---- global arrays ------------------------------------------------------------------------------


def to_global(local: dict[str, np.ndarray] | Batch, mesh, axis: str = "data") -> dict[str, Any]:
    """This process's rows -> global ``jax.Array`` s sharded over ``mesh``'s ``axis``.

    Args:
      local: ``{name: [b, ...]}`` (or a :class:`Batch`: its ``arrays``), ``b`` = the global
        batch / process count rows of this process, in process order.
      mesh: a ``jax.sharding.Mesh`` over the devices of all processes.
      axis: the mesh axis the batch is split over.

    Returns:
      ``{name: jax.Array [B, ...]}`` with ``NamedSharding(mesh, P(axis))``.
    """
    import jax  # lazy: start-up (grain workers import this module without jax)
    from jax.sharding import NamedSharding  # lazy: start-up
    from jax.sharding import PartitionSpec as P  # lazy: start-up

    arrays = local.arrays if isinstance(local, Batch) else local
    sharding = NamedSharding(mesh, P(axis))
    return {
        k: jax.make_array_from_process_local_data(sharding, np.asarray(v))
        for k, v in arrays.items()
    }
