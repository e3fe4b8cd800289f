"""Online fine-tuning (``bevbert-jax finetune``) and running the agent on a split.

One *iteration* (a schedule step) takes the next ``batch_size`` training episodes (a seeded
permutation per epoch, a pure function of the seed and the iteration, so a resumed run sees the
episodes a run that never stopped would), rolls them out twice and makes one update:

1. teacher forcing: the agent follows the pseudo labels (weight ``agent.teacher_weight``,
   0.2 for R2R/REVERIE and 0.8 for RxR as in the reference);
2. student forcing: it follows its own sampled (``agent.student='sample'``) or greedy actions,
   labelled at every state it reaches by the expert (``agent.expert``: goal-oriented for
   R2R/REVERIE, fidelity-oriented (nDTW) for RxR), weight 1;
3. both rollouts' recorded steps are replayed in one jitted loss (:meth:`Policy.episode_loss`)
   and AdamW makes one update (lr 1e-5 in the reference's configs).

Every ``eval.every`` iterations the agent walks every episode of ``eval.splits`` greedily (or
the first ``agent.eval_episodes``); the scores (``eval/<split>/{sr,spl,ndtw,...}``) go to
``W/metrics.jsonl`` and the parameters that are best by ``eval.best_metric`` (a sum such as
``eval/val_unseen/sr+spl``) are exported to ``W/best``. Checkpoints, resume and exports are
pre-training's (:mod:`bevbert_jax.checkpoint`): the workdir's latest checkpoint > ``ckpt.resume``
> ``ckpt.init`` (a pre-training export; only the parameters the fine-tuning model has are
taken) > scratch.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import numpy as np

from bevbert_jax import checkpoint, config_checks, config_lib, logs, parallel
from bevbert_jax.errors import ConfigError, DataError
from bevbert_jax.world import inputs as inputs_lib

log = logging.getLogger(__name__)

# config keys a parameter file must share with the config it is used with: they change the
# parameters' shapes or what the parameters mean (feature sizes, vocabulary, map geometry)
FIT_KEYS = (
    "model.hidden_size",
    "model.num_heads",
    "model.intermediate_size",
    "model.text_layers",
    "model.pano_layers",
    "model.topo_layers",
    "model.metric_layers",
    "model.vocab_size",
    "model.max_position_embeddings",
    "model.type_vocab_size",
    "model.text_position_offset",
    "model.view_feat_dim",
    "model.grid_feat_dim",
    "model.angle_feat_dim",
    "model.obj_feat_dim",
    "model.max_action_steps",
    "model.map_variant",
    "model.fusion",
    "maps.map_scale",
    "maps.cell_size",
)


def _get(cfg, dotted: str):
    node = cfg
    for part in dotted.split("."):
        if part not in node:
            return None
        node = node[part]
    return node


def check_fits(cfg, other, what: str) -> None:
    """DataError naming the first :data:`FIT_KEYS` key where ``other`` (the config a parameter
    file was made with) differs from ``cfg``."""
    for k in FIT_KEYS:
        a, b = _get(other, k), _get(cfg, k)
        if a is not None and b is not None and a != b:
            raise DataError(
                f"{what} was made with {k}={a!r} but the config has {k}={b!r}; use a config "
                f"with {k}={a!r} (--config.{k}={a!r}) or parameters made for {b!r}"
            )


# ---- data -------------------------------------------------------------------------------------
def load_split(cfg, split: str) -> tuple[list, list]:
    """(instruction items, :class:`~bevbert_jax.navigate.env.Episode` s) of one split."""
    from bevbert_jax.navigate import env as env_lib
    from bevbert_jax.world import instructions, tokenizers

    ann, dataset = inputs_lib.annotation_file(cfg, split)
    items = instructions.load_annotations(
        ann,
        dataset=dataset,
        tokenizer=tokenizers.tokenizer_from_config(cfg),
        max_len=int(cfg.model.max_text_len),
    )
    eps = env_lib.episodes_from_items(
        items, int(cfg.model.max_text_len), int(cfg.model.pad_token_id), bool(cfg.agent.blind)
    )
    return items, eps


def scoring_dataset(cfg) -> str:
    return "r2r" if str(cfg.data.dataset) == "synthetic" else str(cfg.data.dataset)


def _bboxes(cfg):
    from bevbert_jax.world import instructions

    root = inputs_lib.data_paths(cfg)["root"]
    for name in ("BBoxes.json.gz", "BBoxes.json"):
        p = root / "REVERIE" / name
        if p.is_file():
            return instructions.load_bboxes(p)
    raise DataError(
        f"REVERIE scoring needs {root / 'REVERIE' / 'BBoxes.json'} (the objects' viewpoints); "
        "put the file there"
    )


# ---- the agent on a split -------------------------------------------------------------------
def run_agent(
    policy, params, env, episodes, *, progress: bool = False, desc: str = "episodes"
) -> list[dict[str, Any]]:
    """Greedy rollouts of every episode, ``cfg.batch_size`` at a time; the episode logs."""
    from bevbert_jax.navigate.rollout import rollout

    b = int(policy.cfg.batch_size)
    out: list[dict[str, Any]] = []
    bar = logs.Progress(len(episodes), enabled=progress, desc=desc) if progress else None
    for i in range(0, len(episodes), b):
        got, _ = rollout(policy, params, env, episodes[i : i + b], mode="argmax")
        out.extend(got)
        if bar is not None:
            bar.update(min(i + b, len(episodes)))
    if bar is not None:
        bar.close()
    return out


def predictions(episode_logs, dataset: str):
    """Submission entries (:class:`~bevbert_jax.evaluation.submission.Prediction`) of episode
    logs; REVERIE's ``pred_obj_id`` is -1 where the agent saw no object at its stop."""
    from bevbert_jax.evaluation.submission import Prediction

    out = []
    for e in episode_logs:
        obj = e.get("pred_obj_id")
        if dataset == "reverie" and obj is None:
            obj = -1
        out.append(Prediction(e["instr_id"], [tuple(s) for s in e["trajectory"]], obj))
    return out


def score(cfg, env, items, preds, split: str) -> dict[str, float]:
    """The scorer's aggregate metrics of predictions on a split with expert paths."""
    return _score_items(cfg, env, items, preds, split)[0]


def _score_items(cfg, env, items, preds, split: str):
    """The scorer's ``(aggregate, per-item)`` metrics of predictions on a split."""
    from bevbert_jax.evaluation import evaluate as E

    dataset = scoring_dataset(cfg)
    return E.evaluate(
        preds,
        items,
        env.scenes,
        dataset,
        spl=str(cfg.eval.spl),
        bboxes=_bboxes(cfg) if dataset == "reverie" else None,
        split=split,
    )


def has_paths(items) -> bool:
    return all(len(it.path) > 1 for it in items)


def make_policy(cfg, model, env):
    """The :class:`~bevbert_jax.navigate.policy.Policy` of a model over an environment's store
    (its grid-feature dtype and size)."""
    from bevbert_jax.navigate.policy import Policy

    shape, dtype = env.store.fields["grid_feats"][:2]
    return Policy(cfg, model, np.dtype(dtype), int(shape[1]))


# ---- state ----------------------------------------------------------------------------------
def _abstract(cfg, model, tx, shardings):
    from bevbert_jax.pretrain import step as step_lib

    shapes = jax.eval_shape(step_lib._init_fn(cfg, model, tx), jax.random.key(0))
    return jax.tree.map(
        lambda s, sh: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=sh), shapes, shardings
    )


def params_from_export(path, cfg, abstract_params) -> tuple[Any, list[str], Any]:
    """The parameters of an export folder fitted to a model: the ones the model has (by path)
    are taken, the ones it lacks are left out (e.g. the MLM head of a pre-training export).

    Returns:
      (params as numpy with the model's tree (None leaves where the export has none), the
      paths the export lacks, the export's config).

    Raises:
      DataError: the export's config differs on a :data:`FIT_KEYS` key, or a shape differs.
    """
    params, ecfg, _ = checkpoint.load_export(path)
    check_fits(cfg, ecfg, f"the export {path}")
    from flax import traverse_util

    flat = traverse_util.flatten_dict(params, sep="/")
    missing: list[str] = []

    def pick(kp, target):
        name = "/".join(_key_name(p) for p in kp)
        if name not in flat:
            missing.append(name)
            return None
        v = np.asarray(flat[name])
        if tuple(v.shape) != tuple(target.shape):
            raise DataError(
                f"the export {path}: parameter {name} has shape {tuple(v.shape)} but the "
                f"model needs {tuple(target.shape)}; the export was made with another model "
                "config"
            )
        return v.astype(target.dtype)

    picked = jax.tree_util.tree_map_with_path(pick, abstract_params)
    return picked, missing, ecfg


def _key_name(p) -> str:
    return str(getattr(p, "key", getattr(p, "name", getattr(p, "idx", p))))


def initial_state(cfg, workdir: Path, model, tx, shardings, rng):
    """(state, start iteration, a sentence saying where from)."""
    import jax.numpy as jnp

    from bevbert_jax.pretrain import step as step_lib
    from bevbert_jax.pretrain.step import TrainState

    abstract = _abstract(cfg, model, tx, shardings)
    src = checkpoint.resume_source(workdir, cfg)
    if src.kind in ("workdir", "checkpoint"):
        ck = checkpoint.Checkpoints(src.path)
        try:
            saved = ck.restore_config(src.step)
            if saved.get("stage", "pretrain") != "finetune":
                raise DataError(
                    f"{src.path} holds a pre-training run; fine-tune in another --workdir "
                    "with --config.ckpt.init=<its export>"
                )
            changes = checkpoint.check_same_config(saved, cfg)
            restored = ck.restore(abstract, src.step)
        finally:
            ck.close()
        what = ", ".join(f"{k}: {a} -> {b}" for k, a, b in changes)
        return (
            restored.state,
            int(restored.step),
            f"resumed from {src.path} step {restored.step}"
            + (f" (changed: {what})" if what else ""),
        )
    if src.kind == "init" and src.format == "export":  # refuse a misfit before compiling
        _check_export_fits(cfg, src.path)
    fresh = jax.jit(step_lib._init_fn(cfg, model, tx), out_shardings=shardings)(rng)
    if src.kind == "init" and src.format == "export":
        picked, missing, _ = params_from_export(src.path, cfg, abstract.params)
        base = jax.device_get(fresh.params)
        params = jax.tree.map(lambda p, b: b if p is None else p, picked, base, is_leaf=_none)
        params = jax.device_put(params, shardings.params)
        state = jax.jit(
            lambda p: TrainState(params=p, opt_state=tx.init(p), step=jnp.zeros((), jnp.int32)),
            out_shardings=shardings,
        )(params)
        note = (
            f" ({len(missing)} parameter arrays new: {', '.join(missing[:4])})" if missing else ""
        )
        return state, 0, f"initialised from the export {src.path}{note}"
    if src.kind == "init":  # an LXMERT / torch state dict
        return (
            step_lib.init_train_state(cfg, model, parallel.make_mesh(cfg), rng, tx),
            0,
            (f"initialised from {src.path}"),
        )
    return fresh, 0, "initialised from scratch (no ckpt.init: the agent starts untrained)"


def _check_export_fits(cfg, path: Path) -> None:
    """:func:`check_fits` on an export's config file alone (cheap; an unreadable file is left
    to :func:`checkpoint.load_export`, which names it)."""
    try:
        ecfg = json.loads((Path(path) / checkpoint.CONFIG_FILE).read_text())
    except (OSError, ValueError):
        return
    if isinstance(ecfg, dict):
        check_fits(cfg, ecfg, f"the export {path}")


def _none(x) -> bool:
    return x is None


# ---- the run ----------------------------------------------------------------------------------
def _check_stage(cfg) -> None:
    if str(cfg.stage) != "finetune":
        raise ConfigError(
            f"stage={cfg.stage!r}: fine-tuning needs a fine-tuning config (a *_finetune.py "
            "file, or configs/synthetic.py which the finetune command loads with stage=finetune)"
        )
    if config_checks.parse_nav_metric_name(cfg.eval.best_metric) is None:  # pragma: no cover
        raise ConfigError(f"eval.best_metric={cfg.eval.best_metric!r} is not a navigation metric")


def order(seed: int, epoch: int, n: int) -> np.ndarray:
    """The training episodes' order in an epoch (a pure function of seed and epoch)."""
    return np.random.default_rng([int(seed), 7, int(epoch)]).permutation(n)


def batch_indices(seed: int, iteration: int, batch_size: int, n: int) -> np.ndarray:
    """Indices of iteration ``iteration``'s episodes: consecutive slices of the epochs'
    permutations (an epoch's tail is topped up from the next epoch)."""
    start = int(iteration) * int(batch_size)
    out = []
    while len(out) < batch_size:
        epoch, pos = divmod(start + len(out), n)
        perm = order(seed, epoch, n)
        out.extend(perm[pos : pos + batch_size - len(out)].tolist())
    return np.asarray(out, np.int64)


def evaluate_splits(
    cfg, policy, params, env, splits: dict, say=print, walked: dict | None = None
) -> dict[str, float]:
    """``eval/<split>/<metric>`` of greedy rollouts on the validation splits. With several
    processes each walks its share of the episodes and the metrics' sums are combined.
    ``walked``, a dict, receives each split's episode logs (this process's share)."""
    from bevbert_jax.evaluation import metrics as M

    out: dict[str, float] = {}
    limit = int(cfg.agent.eval_episodes)
    n_proc, me = jax.process_count(), jax.process_index()
    dataset = scoring_dataset(cfg)
    names = M.REVERIE_METRICS if dataset == "reverie" else M.R2R_METRICS
    for split, (items, eps) in splits.items():
        if limit:
            items, eps = items[:limit], eps[:limit]
        items, eps = items[me::n_proc], eps[me::n_proc]
        got = run_agent(policy, params, env, eps)
        if walked is not None:
            walked[split] = got
        sums = np.zeros((len(names) + 1, 2), np.float64)  # (sum, count) per metric; steps
        if got:
            _, per_item = _score_items(cfg, env, items, predictions(got, dataset), split)
            for j, name in enumerate(names):
                vals = [it.get(name) for it in per_item]
                if name in M.RATE_METRICS:
                    sums[j] = (sum(v or 0.0 for v in vals), len(vals))
                else:
                    ok = [v for v in vals if v is not None]
                    sums[j] = (sum(ok), len(ok))
            sums[-1] = (sum(len(e["decisions"]) for e in got), len(got))
        if n_proc > 1:
            from jax.experimental import multihost_utils

            sums = np.asarray(multihost_utils.process_allgather(sums)).sum(axis=0)
        for j, name in enumerate(names):
            out[f"eval/{split}/{name}"] = float(sums[j, 0] / sums[j, 1]) if sums[j, 1] else np.nan
        out[f"eval/{split}/steps"] = float(sums[-1, 0] / max(sums[-1, 1], 1))
    return out


def local_params(params):
    """The parameters as arrays on one of this process's devices: the rollout runs there (its
    steps differ between processes, so it must not touch other processes' arrays, and a
    replicated step would repeat the same work on every local device)."""
    if all(len(x.sharding.device_set) == 1 for x in jax.tree.leaves(params)):
        return params
    return jax.tree.map(lambda x: x.addressable_data(0), params)


def _to_train_input(parts: list[dict], mesh) -> dict:
    """The teacher and student rollouts' episodes as the train step's global batch (device
    buffers stay on the device in a single process; several processes go through the host)."""
    import jax.numpy as jnp

    if jax.process_count() == 1:
        out = {
            k: (
                jnp.concatenate([jnp.asarray(p[k]) for p in parts])
                if any(isinstance(p[k], jax.Array) for p in parts)
                else np.concatenate([p[k] for p in parts])
            )
            for k in parts[0]
        }
        if mesh.devices.size > 1:
            out = jax.device_put(out, parallel.batch_sharding(mesh))
        return out
    from bevbert_jax.pretrain.input import to_global

    local = {k: np.concatenate([np.asarray(p[k]) for p in parts]) for k in parts[0]}
    return to_global(local, mesh)


def best_value(cfg, scores: dict[str, float]) -> float | None:
    split, names = config_checks.parse_nav_metric_name(cfg.eval.best_metric)
    vals = [scores.get(f"eval/{split}/{m}") for m in names]
    if any(v is None for v in vals):
        return None
    return float(sum(vals))


def finetune(cfg, workdir: str | Path, *, say: Callable[[str], None] = print) -> dict[str, float]:
    """Runs (or resumes) online fine-tuning in ``workdir``; returns the last logged metrics.

    Several processes (``jax.distributed``): each rolls out its ``batch_size / processes``
    episodes of the iteration on its own device, the update is one data-parallel step over all
    of them, and validation episodes are split between the processes.
    """
    from bevbert_jax import prepare
    from bevbert_jax.models import bevbert
    from bevbert_jax.navigate.env import NavEnv
    from bevbert_jax.navigate.policy import make_train_step
    from bevbert_jax.navigate.rollout import rollout
    from bevbert_jax.pretrain import metrics as metrics_lib
    from bevbert_jax.pretrain import step as step_lib
    from bevbert_jax.pretrain import train as train_lib
    from bevbert_jax.pretrain.optim import lr_schedule, make_optimizer

    _check_stage(cfg)
    workdir = Path(workdir)
    lead = jax.process_index() == 0
    if len(cfg.data.train_splits) != 1:
        raise ConfigError(
            f"data.train_splits={tuple(cfg.data.train_splits)}: fine-tuning reads one "
            "training split; give one"
        )
    prepare.ensure_world(cfg, progress=bool(cfg.log.progress), say=say)
    env = NavEnv.from_config(cfg)
    train_split = str(cfg.data.train_splits[0])
    train_items, train_eps = load_split(cfg, train_split)
    if not train_eps:
        raise DataError(f"the {train_split} split has no episodes")
    evals = {s: load_split(cfg, s) for s in cfg.eval.splits}
    for s, (items, _) in evals.items():
        if not has_paths(items):
            raise ConfigError(
                f"eval.splits holds {s!r}, which has no expert paths to score (a test split?); "
                "validate on splits with references"
            )
    mesh = parallel.make_mesh(cfg)
    model = bevbert.from_config(cfg)
    tx = make_optimizer(cfg)
    shardings = step_lib.state_shardings(cfg, model, mesh, tx)
    rng = jax.random.key(int(cfg.seed))
    state, start, where = initial_state(cfg, workdir, model, tx, shardings, rng)
    total = int(cfg.schedule.total_steps)
    b = int(cfg.batch_size)
    n_proc, me = jax.process_count(), jax.process_index()
    if b % n_proc:
        raise ConfigError(f"batch_size={b} does not split over {n_proc} processes")
    if n_proc > 1 and int(cfg.mesh.model) != 1:
        raise ConfigError(
            "multi-process fine-tuning replicates the parameters (each process rolls out on its "
            f"own device); set mesh.model=1 (now {cfg.mesh.model})"
        )
    b_local = b // n_proc
    say(
        f"{where}; fine-tuning iterations {start}..{total} on {mesh.devices.size} device(s), "
        f"{b} episodes x (teacher + {cfg.agent.student}) per iteration, "
        f"{len(train_eps)} training episodes"
    )
    if lead:
        config_lib.write_config(cfg, workdir)
    policy = make_policy(cfg, model, env)
    train_step = make_train_step(policy, mesh, tx, shardings, lr_schedule(cfg))
    ckpts = checkpoint.Checkpoints(checkpoint.checkpoint_dir(workdir), cfg)
    writer = logs.MetricsWriter(workdir, enabled=lead, start_step=start)
    bar = logs.Progress(total, start_step=start, enabled=bool(cfg.log.progress) and lead)
    best_name, best_mode = str(cfg.eval.best_metric), str(cfg.eval.best_mode)
    best = train_lib._best_so_far(workdir, best_name)
    tw = float(cfg.agent.teacher_weight)
    pending: list[tuple[int, Any, float, float]] = []
    last: dict[str, float] = {}
    t_log = time.perf_counter()
    try:
        for it in range(start, total):
            idx = batch_indices(int(cfg.seed), it, b, len(train_eps))
            mine = range(me * b_local, (me + 1) * b_local)
            eps = [train_eps[idx[k]] for k in mine]
            np_rng = [np.random.default_rng([int(cfg.seed), 11, it, k]) for k in mine]
            params = local_params(state.params)
            t0 = time.perf_counter()
            parts = []
            kw = dict(record=True, batch_size=b_local)
            if tw > 0:
                _, rec = rollout(policy, params, env, eps, mode="teacher", **kw)
                parts.append(rec.episodes(tw))
            student = str(cfg.agent.student)
            got, rec = rollout(policy, params, env, eps, mode=student, rng=np_rng, **kw)
            parts.append(rec.episodes(1.0))
            t_roll = time.perf_counter() - t0
            state, m = train_step(state, _to_train_input(parts, mesh), rng)
            jax.block_until_ready(m)  # the next rollout waits for the update anyway
            sr = float(np.mean([_success(env, e) for e in got]))
            pending.append((it + 1, m, t_roll, sr))
            done = it + 1
            if done % int(cfg.log.every) == 0 or done == total:
                last = _flush(pending, writer, b, time.perf_counter() - t_log)
                pending, t_log = [], time.perf_counter()
                bar.update(done, loss=last.get("train/loss"))
            else:
                bar.update(done)
            if int(cfg.eval.every) > 0 and (done % int(cfg.eval.every) == 0 or done == total):
                t_eval = time.perf_counter()
                walked: dict[str, list] = {}
                scores = evaluate_splits(
                    cfg, policy, local_params(state.params), env, evals, say, walked
                )
                scores["perf/eval_seconds"] = time.perf_counter() - t_eval
                t_log += scores["perf/eval_seconds"]
                writer.write(done, scores)
                last.update(scores)
                say(_summary(done, scores, cfg))
                value = best_value(cfg, scores)
                if value is not None and metrics_lib.is_better(value, best, best_mode):
                    best = value
                    params = checkpoint.gather_params(state)
                    if lead:
                        checkpoint.export(
                            {"params": params}, workdir / "best", cfg, step=done, overwrite=True
                        )
                        if n_proc == 1:  # with several, each process walked only its share
                            write_best_episodes(workdir, walked, done)
                        train_lib._write_best(workdir, best_name, value, done)
            ckpts.save(done, state, {"iteration": done})
        if ckpts.latest_step() != total:
            ckpts.save(total, state, {"iteration": total}, force=True)
    finally:
        ckpts.wait_until_finished()
        ckpts.close()
        bar.close()
        writer.close()
    say(
        f"done: iteration {total}; checkpoints in {checkpoint.checkpoint_dir(workdir)}, metrics "
        f"in {workdir / 'metrics.jsonl'}"
    )
    return last


def _success(env, e: dict) -> float:
    if not e["expert_path"]:
        return float("nan")
    g = env.graph(e["scan"])
    return float(g.distance(e["trajectory"][-1][0], e["expert_path"][-1]) <= 3.0)


def _flush(pending, writer, batch_size: int, dt: float) -> dict[str, float]:
    fetched = jax.device_get([m for _, m, _, _ in pending])
    for (step, _, _, _), m in zip(pending, fetched):
        logs.check_finite(m, step, "finetune", [])
    step = pending[-1][0]
    out = {
        "train/loss": float(np.mean([float(m["loss"]) for m in fetched])),
        "train/nav_loss": float(np.mean([float(m["nav_loss"]) for m in fetched])),
        "train/grad_norm": float(fetched[-1]["grad_norm"]),
        "train/lr": float(fetched[-1]["lr"]),
        "train/student_sr": float(np.nanmean([p[3] for p in pending])),
        "perf/episodes_per_sec": len(pending) * batch_size / max(dt, 1e-9),
        "perf/rollout_share": float(sum(p[2] for p in pending)) / max(dt, 1e-9),
    }
    if any(float(m["og_loss"]) for m in fetched):
        out["train/og_loss"] = float(np.mean([float(m["og_loss"]) for m in fetched]))
    writer.write(step, out)
    return out


def _summary(step: int, scores: dict[str, float], cfg) -> str:
    parts = []
    for split in cfg.eval.splits:
        keys = ("sr", "spl", "ndtw") + (("rgs",) if scoring_dataset(cfg) == "reverie" else ())
        vals = ", ".join(
            f"{k.upper()} {scores[f'eval/{split}/{k}']:.3f}"
            for k in keys
            if f"eval/{split}/{k}" in scores
        )
        parts.append(f"{split}: {vals}")
    return f"iteration {step}: " + "; ".join(parts)


# ---- an export as an agent (``bevbert-jax evaluate --checkpoint``) -----------------------------
def agent_config(export_path, spec: str | None = None, overrides=()):
    """The config to run an export's agent with: ``spec`` (a fine-tuning config the export must
    fit) when given, else the export's own config (which must be a fine-tuning one), with the
    ``key=value`` overrides applied."""
    if spec:
        return config_lib.load_config(spec, overrides, stage="finetune")
    _, ecfg, _ = checkpoint.load_export(export_path)
    cfg = config_lib.from_json_dict(config_lib.to_json_dict(ecfg))
    if str(cfg.get("stage", "pretrain")) != "finetune":
        raise DataError(
            f"{export_path} is a pre-training export; its config has no agent. Fine-tune it "
            "(bevbert-jax finetune --config.ckpt.init=...) or pass --config with a "
            "fine-tuning config to run it as an agent"
        )
    cfg.unlock()
    config_lib.apply_overrides(
        cfg,
        [
            (k[len("config.") :] if k.startswith("config.") else k, v)
            for k, _, v in (str(o).partition("=") for o in overrides)
        ],
    )
    cfg.lock()
    return config_lib.validate(cfg)


def load_agent(cfg, export_path):
    """(policy, params, env) of an export run with ``cfg`` (the export's own config, or one it
    fits: :func:`check_fits`). Every parameter the agent needs must be in the export."""
    from bevbert_jax.models import bevbert
    from bevbert_jax.navigate.env import NavEnv

    model = bevbert.from_config(cfg)
    abstract = bevbert.param_shapes(model, cfg)
    picked, missing, _ = params_from_export(export_path, cfg, abstract)
    if missing:
        raise DataError(
            f"the export {export_path} lacks {len(missing)} parameter arrays the agent needs "
            f"({', '.join(missing[:3])}); export a fine-tuned run (W/best of bevbert-jax "
            "finetune)"
        )
    env = NavEnv.from_config(cfg)
    return make_policy(cfg, model, env), picked, env


def agent_episode(cfg, export_path, split: str, instr_id=None, index=None) -> dict:
    """The episode log of an export's agent on one episode of ``split`` (by id or position)."""
    policy, params, env = load_agent(cfg, export_path)
    _, eps = load_split(cfg, split)
    if index is not None:
        if not 0 <= int(index) < len(eps):
            raise DataError(
                f"--index {index} is outside the {len(eps)} episodes of {split} (0..{len(eps) - 1})"
            )
        ep = eps[int(index)]
    else:
        found = [e for e in eps if str(e.instr_id) == str(instr_id)]
        if not found:
            raise DataError(
                f"--instr-id {instr_id}: no such episode in {split} ({len(eps)} episodes, "
                f"e.g. {', '.join(e.instr_id for e in eps[:3])})"
            )
        ep = found[0]
    return run_agent(policy, params, env, [ep])[0]


def agent_on_split(cfg, export_path, split: str, submission_path, episodes_path) -> dict:
    """Runs an export's agent greedily on every episode of ``split``; writes the submission
    (the benchmark format) and the episode logs (JSON lines, for show-episode)."""
    policy, params, env = load_agent(cfg, export_path)
    items, eps = load_split(cfg, split)
    got = run_agent(policy, params, env, eps, progress=bool(cfg.log.progress), desc=split)
    write_walk(cfg, got, submission_path, episodes_path)
    return {"episodes": len(got), "has_paths": has_paths(items)}


def write_walk(cfg, got: list[dict], submission_path, episodes_path) -> None:
    """Writes episode logs as the submission (the benchmark format) and as JSON lines."""
    from bevbert_jax import fileio
    from bevbert_jax.evaluation import submission

    dataset = scoring_dataset(cfg)
    submission.write_predictions(submission_path, predictions(got, dataset), dataset)
    fileio.write_jsonl(episodes_path, got)


BEST_EPISODES = "best_episodes"


def write_best_episodes(workdir: Path, walked: dict[str, list], step: int) -> None:
    """``W/best_episodes/episodes_<split>.jsonl``: the episode logs of the validation whose
    parameters ``W/best`` holds, and ``info.json`` (``step``, episodes per split). ``info.json``
    goes first and comes back last, all before ``best.json`` names the step, so an
    interrupted write is never taken for the best one's (:func:`best_episodes` checks the
    step)."""
    from bevbert_jax import fileio

    out = Path(workdir) / BEST_EPISODES
    out.mkdir(parents=True, exist_ok=True)
    (out / "info.json").unlink(missing_ok=True)
    for split, got in walked.items():
        fileio.write_jsonl(out / f"episodes_{split}.jsonl", got)
    info = {"step": int(step), "episodes": {s: len(g) for s, g in walked.items()}}
    fileio.write_json(out / "info.json", info, indent=1)


def best_episodes(workdir: Path, split: str, count: int) -> list[dict] | None:
    """The episode logs of ``split`` that the validation of ``W/best`` walked, if it walked
    ``count`` of them and ``best.json`` names its step; else None (walk them again)."""
    from bevbert_jax.evaluation.submission import load_json_or_jsonl

    workdir = Path(workdir)
    try:
        best = json.loads((workdir / "best.json").read_text())
        info = json.loads((workdir / BEST_EPISODES / "info.json").read_text())
        if int(info["step"]) != int(best["step"]) or info["episodes"].get(split) != count:
            return None
        got = load_json_or_jsonl(workdir / BEST_EPISODES / f"episodes_{split}.jsonl")
    except (OSError, ValueError, KeyError, TypeError, AttributeError):  # DataError too
        return None
    return got if len(got) == count else None
