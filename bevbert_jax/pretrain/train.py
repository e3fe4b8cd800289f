"""The pre-training run: data, state, the loop, validation, checkpoints, logs.

``train(cfg, workdir)`` is what ``bevbert-jax pretrain --config C --workdir W`` runs:

1. **Data.** :func:`bevbert_jax.prepare.prepare_maps`: the synthetic world made where absent,
   the maps of every train and validation split built (or resumed, or repaired).
2. **State.** Where the run starts from is :func:`bevbert_jax.checkpoint.resume_source`'s order
   (the workdir's latest checkpoint > ``ckpt.resume`` > ``ckpt.init`` > scratch). A resumed run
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
from typing import Any

import jax
import numpy as np

from bevbert_jax import checkpoint, config_lib, logs, parallel, prepare
from bevbert_jax.errors import ConfigError

log = logging.getLogger(__name__)


# ---- state ----------------------------------------------------------------------------------


def _abstract(steps) -> Any:
    """The train state's ShapeDtypeStructs with their shardings (nothing allocated)."""
    from bevbert_jax.pretrain import step as step_lib

    shapes = jax.eval_shape(step_lib._init_fn(steps.cfg, steps.model, steps.tx), jax.random.key(0))
    return jax.tree.map(
        lambda s, sh: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=sh), shapes, steps.shardings
    )


def initial_state(cfg, workdir: Path, steps, rng) -> tuple[Any, dict | None, int, str]:
    """(state, input-pipeline state or None, start step, a sentence saying where from)."""
    import jax.numpy as jnp

    from bevbert_jax.pretrain.step import TrainState

    src = checkpoint.resume_source(workdir, cfg)
    if src.kind in ("workdir", "checkpoint"):
        ck = checkpoint.Checkpoints(src.path)
        try:
            changes = checkpoint.check_same_config(ck.restore_config(src.step), cfg)
            restored = ck.restore(_abstract(steps), src.step)
        finally:
            ck.close()
        what = ", ".join(f"{k}: {a} -> {b}" for k, a, b in changes)
        return (
            restored.state,
            restored.data_state,
            int(restored.step),
            f"resumed from {src.path} step {restored.step}"
            + (f" (changed: {what})" if what else ""),
        )
    if src.kind == "init" and src.format == "export":
        params, _, manifest = checkpoint.load_export(src.path, target=_abstract(steps).params)
        state = jax.jit(
            lambda p: TrainState(
                params=p, opt_state=steps.tx.init(p), step=jnp.zeros((), jnp.int32)
            ),
            out_shardings=steps.shardings,
        )(params)
        return state, None, 0, f"initialised from the export {src.path} (step {manifest['step']})"
    state = steps.init(rng)  # ckpt.init state dicts (LXMERT) are converted in here
    return (
        state,
        None,
        0,
        ("initialised from " + str(src.path) if src.kind == "init" else "initialised from scratch"),
    )


# ---- the run ----------------------------------------------------------------------------------


def train(cfg, workdir: str | Path, *, say: Callable[[str], None] = print) -> dict[str, float]:
    """Runs (or resumes) pre-training in ``workdir``; returns the last logged metrics."""
    from bevbert_jax.models import bevbert
    from bevbert_jax.pretrain import input as input_lib
    from bevbert_jax.pretrain import metrics as metrics_lib
    from bevbert_jax.pretrain.step import TrainSteps

    workdir = Path(workdir)
    lead = jax.process_index() == 0
    if len(cfg.data.train_splits) != 1:
        raise ConfigError(
            f"data.train_splits={tuple(cfg.data.train_splits)}: "
            "pre-training reads one training split; give one"
        )
    mesh = parallel.make_mesh(cfg)
    datasets = prepare.prepare_maps_once(cfg, lead, say)
    model = bevbert.from_config(cfg)
    steps = TrainSteps(cfg, model, mesh)
    rng = jax.random.key(int(cfg.seed))
    state, data_state, start, where = initial_state(cfg, workdir, steps, rng)
    total = int(cfg.schedule.total_steps)
    say(
        f"{where}; training steps {start}..{total} on {mesh.devices.size} device(s), "
        f"global batch {int(cfg.batch_size)}"
    )
    if lead:
        config_lib.write_config(cfg, workdir)
    train_ds = datasets[str(cfg.data.train_splits[0])]
    pipe = input_lib.TrainPipeline(cfg, train_ds, state=data_state)
    evals = {s: input_lib.EvalPipeline(cfg, datasets[s]) for s in cfg.eval.splits}
    eval_fns: dict[str, Callable] = {}
    best_name, best_mode = metrics_lib.best_metric(cfg)
    best = _best_so_far(workdir, best_name)
    ckpts = checkpoint.Checkpoints(checkpoint.checkpoint_dir(workdir), cfg)
    writer = logs.MetricsWriter(workdir, enabled=lead, start_step=start)
    compiles = logs.CompileLog(writer)
    bar = logs.Progress(total, start_step=start, enabled=bool(cfg.log.progress) and lead)
    pending: list[tuple[int, str, Any, np.ndarray]] = []
    compiled: set[str] = set()
    last: dict[str, float] = {}
    t_log, n_log, wait0 = time.perf_counter(), 0, pipe.wait_seconds
    try:
        for s in range(start, total):
            batch = next(pipe)
            if batch.step != s:
                raise RuntimeError(f"input pipeline at step {batch.step}, the loop at {s}")
            first = batch.task not in compiled
            t_call = time.perf_counter()
            state, m = compiles.timed_call(
                batch.task,
                steps.get(batch.task),
                state,
                input_lib.to_global(batch, mesh),
                rng,
                step=s + 1,
            )
            if first:  # compile time is logged on its own, not counted in examples/s
                compiled.add(batch.task)
                t_log += time.perf_counter() - t_call
            pending.append((s + 1, batch.task, m, batch.indices))
            n_log += int(cfg.batch_size)
            done = s + 1
            if done % int(cfg.log.every) == 0 or done == total:
                last = _flush(pending, writer, pipe, t_log, n_log, wait0)
                bar.update(
                    done,
                    examples_per_sec=last.get("perf/examples_per_sec"),
                    loss=last.get(f"train/{batch.task}/loss"),
                )
                pending, t_log, n_log, wait0 = [], time.perf_counter(), 0, pipe.wait_seconds
            else:
                bar.update(done)
            if int(cfg.eval.every) > 0 and (done % int(cfg.eval.every) == 0 or done == total):
                t_eval = time.perf_counter()
                scores = evaluate(cfg, model, mesh, state.params, evals, eval_fns, steps)
                scores["perf/eval_seconds"] = time.perf_counter() - t_eval
                t_log += scores["perf/eval_seconds"]  # not training time
                writer.write(done, scores)
                last.update(scores)
                say(_summary(done, scores))
                value = scores.get(best_name)
                if value is not None and metrics_lib.is_better(value, best, best_mode):
                    best = value
                    params = checkpoint.gather_params(state)  # every process takes part
                    if lead:
                        checkpoint.export(
                            {"params": params}, workdir / "best", cfg, step=done, overwrite=True
                        )
                        _write_best(workdir, best_name, value, done)
            ckpts.save(done, state, pipe.get_state())
        if ckpts.latest_step() != total:
            ckpts.save(total, state, pipe.get_state(), force=True)
    finally:
        ckpts.wait_until_finished()
        ckpts.close()
        pipe.close()
        bar.close()
        writer.close()
    say(
        f"done: step {total}; checkpoints in {checkpoint.checkpoint_dir(workdir)}, metrics in "
        f"{workdir / 'metrics.jsonl'}"
    )
    return last


def _flush(pending, writer, pipe, t0: float, n: int, wait0: float) -> dict[str, float]:
    """Fetches the metrics of the steps since the last log step, checks and writes them."""
    fetched = jax.device_get([m for _, _, m, _ in pending])
    per_task: dict[str, list[float]] = {}
    for (step, task, _, ids), m in zip(pending, fetched):
        logs.check_finite(m, step, task, [int(i) for i in ids])
        per_task.setdefault(task, []).append(float(m["loss"]))
    step, task, _, _ = pending[-1]
    last = fetched[-1]
    dt = max(time.perf_counter() - t0, 1e-9)
    out = {f"train/{t}/loss": float(np.mean(v)) for t, v in per_task.items()}
    out.update(
        {
            "train/grad_norm": float(last["grad_norm"]),
            "train/lr": float(last["lr"]),
            "perf/examples_per_sec": n / dt,
            "perf/data_wait_share": min(1.0, (pipe.wait_seconds - wait0) / dt),
        }
    )
    writer.write(step, out)
    return out


def evaluate(cfg, model, mesh, params, evals: dict, fns: dict, steps) -> dict[str, float]:
    """Scores every validation split (``eval/<split>/<task>/<metric>``)."""
    from bevbert_jax.pretrain import input as input_lib
    from bevbert_jax.pretrain import metrics as metrics_lib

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
    from bevbert_jax.pretrain import input as input_lib

    swapped = dict(arrays)
    if other:
        swapped["txt_ids"], swapped["txt_mask"] = (other[k] for k in input_lib.OTHER_TEXT)
    else:
        shift = max(1, len(arrays["txt_ids"]) // 2)
        for k in ("txt_ids", "txt_mask"):
            swapped[k] = np.roll(np.asarray(arrays[k]), shift, axis=0)
    sums = jax.device_get(fn(params, input_lib.to_global(swapped, mesh)))
    return {f"shuffled_text_{k}": v for k, v in sums.items() if k.startswith("fused_acc/")}


def _summary(step: int, scores: dict[str, float]) -> str:
    keys = [k for k in scores if k.endswith(("/acc", "/fused_acc", "/auc"))]
    return f"step {step}: " + ", ".join(f"{k.removeprefix('eval/')} {scores[k]:.3f}" for k in keys)


def _best_so_far(workdir: Path, name: str) -> float | None:
    import json

    try:
        d = json.loads((workdir / "best.json").read_text())
    except (OSError, ValueError):
        return None
    return float(d["value"]) if d.get("metric") == name else None


def _write_best(workdir: Path, name: str, value: float, step: int) -> None:
    from bevbert_jax import fileio

    fileio.write_json(workdir / "best.json", dict(metric=name, value=value, step=step), indent=1)
