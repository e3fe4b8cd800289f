"""The pre-training run: data, state, the loop, validation, checkpoints, logs.

``train(cfg, workdir)`` is what ``bevbert-jax pretrain --config C --workdir W`` runs:

1. **Data.** :func:`bevbert_jax.prepare.prepare_maps`: the synthetic world made where absent,
   the maps of every train and validation split built (or resumed, or repaired).
2. **State.** Where the run starts from is :mod:`bevbert_jax.train.start`'s order (the
   workdir's latest checkpoint > ``ckpt.resume`` > ``ckpt.init``, an export that must fit
   exactly or an LXMERT state dict > scratch). A resumed run
   must have the saved config except for the keys of
   :data:`bevbert_jax.checkpoint.RESUMABLE_KEYS` (``schedule.total_steps`` among them), and
   continues with the saved optimiser state, step and input-pipeline cursors, so its losses are
   those of a run that never stopped.
3. **Loop.** Step ``s`` trains the task ``task_for_step(seed, s)`` (all hosts agree without
   talking) with that task's jitted step (one compilation per task for the whole run). Metrics
   stay on the device until a log step (``log.every``), where they are fetched, checked for
   non-finite values (naming step, task and sample ids) and written to ``W/metrics.jsonl`` and
   TensorBoard. Every ``eval.every`` steps the validation splits are scored
   (:mod:`bevbert_jax.pretrain.metrics`) and the best parameters by ``eval.best_metric`` are
   exported to ``W/best``. Checkpoints every ``ckpt.every`` steps and at the end (orbax, async).

Process 0 writes the logs, the config and the exports (the best parameters are gathered by
every process, then exported by process 0); every process runs every step and calls every
checkpoint save (orbax coordinates them). With several processes, process 0 makes the data
first and the others wait for it (one writer on a shared filesystem).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np

from bevbert_jax import locks, logs, parallel, prepare
from bevbert_jax.config import checks as config_checks
from bevbert_jax.config import load as config_lib
from bevbert_jax.config import names as registry
from bevbert_jax.models import bevbert, ops
from bevbert_jax.pretrain import input as input_lib
from bevbert_jax.pretrain import metrics as metrics_lib
from bevbert_jax.pretrain import oracle
from bevbert_jax.pretrain.step import TrainSteps
from bevbert_jax.train import loop
from bevbert_jax.train.loop import RunLog, Window, last_update
from bevbert_jax.train.start import Start, initial_state
from bevbert_jax.world import inputs as inputs_lib

log = logging.getLogger(__name__)


def train(cfg, workdir: str | Path, *, say: Callable[[str], None] = print) -> dict[str, float]:
    """Runs (or resumes) pre-training in ``workdir``; returns the last logged metrics.

    Raises:
      DataError: another process is writing ``workdir`` (:func:`bevbert_jax.locks.hold`).
    """
    with locks.hold(workdir, "pretrain", part=locks.process_part(), say=say):
        return _train(cfg, Path(workdir), say)


def _train(cfg, workdir: Path, say: Callable[[str], None]) -> dict[str, float]:
    config_checks.one_train_split(cfg, "pre-training")
    mesh = parallel.make_mesh(cfg)
    datasets = prepare.prepare_maps_once(cfg, jax.process_index() == 0, say)
    ops.select(cfg.model.kernels)  # the run's kernel set, before anything is traced
    model = bevbert.from_config(cfg)
    steps = TrainSteps(cfg, model, mesh)
    rng = jax.random.key(int(cfg.seed))
    begin = initial_state(
        cfg, workdir, model, mesh, steps.tx, steps.shardings, rng, stage="pretrain", fit="exact"
    )
    total = int(cfg.schedule.total_steps)
    say(
        f"{begin.where}; training steps {begin.step}..{total} on {mesh.devices.size} device(s), "
        f"global batch {int(cfg.batch_size)}"
    )
    if jax.process_index() == 0:
        config_lib.write_config(cfg, workdir)
    stage = _Pretrain(cfg, model, mesh, steps, datasets, begin, rng)
    run_log = RunLog(cfg, workdir, begin.step, total)
    stage.compiles = logs.CompileLog(run_log.writer)
    return loop.run_stage(
        stage, run_log, begin.state, begin.step, say, "step", closing=(stage.pipe,)
    )


def hsap_repeats(cfg, ds) -> dict[str, np.ndarray] | None:
    """``{"hsap": repeats}`` where ``tasks.hsap_text_repeat`` > 1: the samples whose expert
    decision the text-free oracle misses (:mod:`~bevbert_jax.pretrain.oracle`) stand that many
    times in HSAP's epochs, the others once; None otherwise."""
    k = int(cfg.tasks.get("hsap_text_repeat", 1))
    if k <= 1 or "hsap" not in registry.canonical_tasks(cfg.tasks.names):
        return None
    split = str(cfg.data.train_splits[0])
    graphs: dict = {}

    def graph_of(scan):
        if scan not in graphs:
            graphs[scan] = inputs_lib.load_graph(cfg, scan)
        return graphs[scan]

    hits = oracle.text_free_hits(ds, inputs_lib.load_items(cfg, split), graph_of)
    return {"hsap": np.where(hits, 1, k).astype(np.int64)}


class _Pretrain:
    """Pre-training as a :class:`~bevbert_jax.train.loop.Stage`: its pipelines, jitted steps
    and validation (see the module doc)."""

    def __init__(self, cfg, model, mesh, steps: TrainSteps, datasets, begin: Start, rng):
        self.cfg, self.model, self.mesh, self.steps, self.rng = cfg, model, mesh, steps, rng
        train_ds = datasets[str(cfg.data.train_splits[0])]
        self.pipe = input_lib.TrainPipeline(
            cfg, train_ds, state=begin.data_state, repeats=hsap_repeats(cfg, train_ds)
        )
        self.evals = {s: input_lib.EvalPipeline(cfg, datasets[s]) for s in cfg.eval.splits}
        self.eval_fns: dict[str, Callable] = {}
        self.compiles: logs.CompileLog | None = None  # set with the run's metrics writer
        self.compiled: set[str] = set()
        self.wait0 = self.pipe.wait_seconds

    def step(self, state, s: int, window: Window):
        """Step ``s``: the pipeline's batch through its task's jitted step."""
        batch = next(self.pipe)
        if batch.step != s:
            raise RuntimeError(f"input pipeline at step {batch.step}, the loop at {s}")
        first = batch.task not in self.compiled
        t_call = time.perf_counter()
        state, m = self.compiles.timed_call(
            batch.task,
            self.steps.get(batch.task),
            state,
            input_lib.to_global(batch, self.mesh),
            self.rng,
            step=s + 1,
        )
        if first:  # compile time is logged on its own, not counted in examples/s
            self.compiled.add(batch.task)
            window.skip(time.perf_counter() - t_call)
        window.pending.append((s + 1, batch.task, m, batch.indices))
        return state

    def log_values(self, window: Window, fetched: list[dict]) -> tuple[dict, dict]:
        per_task: dict[str, list[float]] = {}
        for (_, task, _, _), m in zip(window.pending, fetched):
            per_task.setdefault(task, []).append(float(m["loss"]))
        dt = window.seconds()
        out = {f"train/{t}/loss": float(np.mean(v)) for t, v in per_task.items()}
        out.update(last_update(fetched))
        out["perf/examples_per_sec"] = len(window.pending) * int(self.cfg.batch_size) / dt
        out["perf/data_wait_share"] = min(1.0, (self.pipe.wait_seconds - self.wait0) / dt)
        self.wait0 = self.pipe.wait_seconds
        task = window.pending[-1][1]
        bar = dict(examples_per_sec=out["perf/examples_per_sec"], loss=out[f"train/{task}/loss"])
        return out, bar

    def evaluate(self, state, done: int):
        scores = evaluate(
            self.cfg, self.model, self.mesh, state.params, self.evals, self.eval_fns, self.steps
        )
        return scores, scores.get(str(self.cfg.eval.best_metric)), None

    def summary(self, done: int, scores: dict) -> str:
        return summary(done, scores)

    def data_state(self, done: int) -> dict:
        return self.pipe.get_state()


def evaluate(cfg, model, mesh, params, evals: dict, fns: dict, steps) -> dict[str, float]:
    """Scores every validation split (``eval/<split>/<task>/<metric>``)."""
    out: dict[str, float] = {}
    for split, pipe in evals.items():
        acc = metrics_lib.Accumulator(split)
        for b in pipe:
            if b.task not in fns:
                fns[b.task] = metrics_lib.make_eval_step(
                    cfg, model, mesh, b.task, steps.shardings.params
                )
            arrays = dict(b.arrays)
            arrays["valid"] = b.valid
            other = {k: arrays.pop(k) for k in input_lib.OTHER_TEXT if k in arrays}
            acc.add(b.task, jax.device_get(fns[b.task](params, input_lib.to_global(arrays, mesh))))
            if b.task == "hsap":  # grounding: the same maps with other paths' instructions
                acc.add("hsap", _shuffled_text_sums(fns["hsap"], params, arrays, mesh, other))
        out.update(acc.result())
    return out


def _shuffled_text_sums(fn, params, arrays: dict, mesh, other: dict | None = None) -> dict:
    """HSAP's fused-accuracy sums with every row's instruction swapped for another path's
    (``hsap/shuffled_text_fused_acc``): ``other`` holds the eval pass's partner instructions
    (``other_txt_ids`` / ``other_txt_mask``, :func:`~bevbert_jax.pretrain.input.text_partners`);
    without them, the row half a batch away's (weaker: rows of a batch are often prefixes of
    one path). A model that reads the instruction loses accuracy there; one that ignores it
    scores the same as ``fused_acc``."""
    swapped = dict(arrays)
    if other:
        swapped["txt_ids"], swapped["txt_mask"] = (other[k] for k in input_lib.OTHER_TEXT)
    else:
        shift = max(1, len(arrays["txt_ids"]) // 2)
        for k in ("txt_ids", "txt_mask"):
            swapped[k] = np.roll(np.asarray(arrays[k]), shift, axis=0)
    sums = jax.device_get(fn(params, input_lib.to_global(swapped, mesh)))
    return {f"shuffled_text_{k}": v for k, v in sums.items() if k.startswith("fused_acc/")}


def summary(step: int, scores: dict[str, float]) -> str:
    """The line a validation says: its accuracies and AUCs."""
    keys = [k for k in scores if k.endswith(("/acc", "/fused_acc", "/auc"))]
    return f"step {step}: " + ", ".join(f"{k.removeprefix('eval/')} {scores[k]:.3f}" for k in keys)
