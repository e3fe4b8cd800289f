"""Online fine-tuning (``bevbert-jax finetune``): the loop, its validation walks, its best
episodes (the agent of an export is :mod:`bevbert_jax.navigate.agent`).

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
``eval/val_unseen/sr+spl``) are exported to ``W/best``. The train state, the update, the
resume order and the bookkeeping are the shared training layer's (:mod:`bevbert_jax.train`):
the workdir's latest checkpoint > ``ckpt.resume`` > ``ckpt.init`` (a pre-training export;
only the parameters the fine-tuning model has are taken) > scratch.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils

from bevbert_jax import fileio, locks, parallel, prepare
from bevbert_jax.config import checks as config_checks
from bevbert_jax.config import load as config_lib
from bevbert_jax.errors import ConfigError, DataError
from bevbert_jax.evaluation import metrics as M
from bevbert_jax.evaluation.submission import load_json_or_jsonl
from bevbert_jax.models import bevbert, ops
from bevbert_jax.navigate import agent as agent_lib
from bevbert_jax.navigate.env import NavEnv
from bevbert_jax.navigate.policy import make_train_step
from bevbert_jax.navigate.rollout import rollout
from bevbert_jax.pretrain.input import to_global
from bevbert_jax.train import loop
from bevbert_jax.train.best import BEST_FILE
from bevbert_jax.train.loop import RunLog, Window, last_update
from bevbert_jax.train.optim import OptimSpec, lr_schedule, make_optimizer
from bevbert_jax.train.start import initial_state
from bevbert_jax.train.state import state_shardings

log = logging.getLogger(__name__)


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
    cfg, policy, params, env, splits: dict, walked: dict | None = None
) -> dict[str, float]:
    """``eval/<split>/<metric>`` of greedy rollouts on the validation splits. With several
    processes each walks its share of the episodes and the metrics' sums are combined.
    ``walked``, a dict, receives each split's episode logs (this process's share)."""
    out: dict[str, float] = {}
    limit = int(cfg.agent.eval_episodes)
    n_proc, me = jax.process_count(), jax.process_index()
    dataset = agent_lib.scoring_dataset(cfg)
    names = M.REVERIE_METRICS if dataset == "reverie" else M.R2R_METRICS
    for split, (items, eps) in splits.items():
        if limit:
            items, eps = items[:limit], eps[:limit]
        items, eps = items[me::n_proc], eps[me::n_proc]
        got = agent_lib.run_agent(policy, params, env, eps)
        if walked is not None:
            walked[split] = got
        sums = np.zeros((len(names) + 1, 2), np.float64)  # (sum, count) per metric; steps
        if got:
            _, per_item = agent_lib.score_items(
                cfg, env, items, agent_lib.predictions(got, dataset), split
            )
            for j, name in enumerate(names):
                vals = [it.get(name) for it in per_item]
                if name in M.RATE_METRICS:
                    sums[j] = (sum(v or 0.0 for v in vals), len(vals))
                else:
                    ok = [v for v in vals if v is not None]
                    sums[j] = (sum(ok), len(ok))
            sums[-1] = (sum(len(e["decisions"]) for e in got), len(got))
        if n_proc > 1:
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

    Raises:
      DataError: another process is writing ``workdir`` (:func:`bevbert_jax.locks.hold`).
    """
    _check_stage(cfg)
    with locks.hold(workdir, "finetune", part=locks.process_part(), say=say):
        return _finetune(cfg, Path(workdir), say)


def _finetune(cfg, workdir: Path, say: Callable[[str], None]) -> dict[str, float]:
    config_checks.one_train_split(cfg, "fine-tuning")
    prepare.ensure_world(cfg, progress=bool(cfg.log.progress), say=say)
    env = NavEnv.from_config(cfg)
    train_eps, evals = _splits(cfg)
    mesh = parallel.make_mesh(cfg)
    ops.select(cfg.model.kernels)  # the run's kernel set, before anything is traced
    model = bevbert.from_config(cfg)
    spec = OptimSpec.from_config(cfg)
    tx = make_optimizer(spec)
    shardings = state_shardings(cfg, model, mesh, tx)
    rng = jax.random.key(int(cfg.seed))
    begin = initial_state(
        cfg, workdir, model, mesh, tx, shardings, rng, stage="finetune", fit="partial"
    )
    _check_processes(cfg)
    say(
        f"{begin.where}; fine-tuning iterations {begin.step}..{int(cfg.schedule.total_steps)} "
        f"on {mesh.devices.size} device(s), {int(cfg.batch_size)} episodes x (teacher + "
        f"{cfg.agent.student}) per iteration, {len(train_eps)} training episodes"
    )
    if jax.process_index() == 0:
        config_lib.write_config(cfg, workdir)
    optim = (tx, shardings, lr_schedule(spec))
    stage = _Finetune(cfg, workdir, model, mesh, env, optim, (train_eps, evals), rng)
    run_log = RunLog(cfg, workdir, begin.step, int(cfg.schedule.total_steps))
    return loop.run_stage(stage, run_log, begin.state, begin.step, say, "iteration")


def _splits(cfg) -> tuple[list, dict]:
    """The training episodes and the validation splits' (items, episodes)."""
    train_split = str(cfg.data.train_splits[0])
    _, train_eps = agent_lib.load_split(cfg, train_split)
    if not train_eps:
        raise DataError(f"the {train_split} split has no episodes")
    evals = {s: agent_lib.load_split(cfg, s) for s in cfg.eval.splits}
    for s, (items, _) in evals.items():
        if not agent_lib.has_paths(items):
            raise ConfigError(
                f"eval.splits holds {s!r}, which has no expert paths to score (a test split?); "
                "validate on splits with references"
            )
    return train_eps, evals


def _check_processes(cfg) -> None:
    b, n_proc = int(cfg.batch_size), jax.process_count()
    if b % n_proc:
        raise ConfigError(f"batch_size={b} does not split over {n_proc} processes")
    if n_proc > 1 and int(cfg.mesh.model) != 1:
        raise ConfigError(
            "multi-process fine-tuning replicates the parameters (each process rolls out on its "
            f"own device); set mesh.model=1 (now {cfg.mesh.model})"
        )


class _Finetune:
    """Fine-tuning as a :class:`~bevbert_jax.train.loop.Stage`: the policy, the episodes, the
    rollouts of an iteration and the validation walks (see the module doc)."""

    def __init__(self, cfg, workdir: Path, model, mesh, env, optim, episodes, rng):
        tx, shardings, schedule = optim
        self.cfg, self.workdir, self.mesh, self.env, self.rng = cfg, Path(workdir), mesh, env, rng
        self.train_eps, self.evals = episodes
        self.b_local = int(cfg.batch_size) // jax.process_count()
        self.policy = agent_lib.make_policy(cfg, model, env)
        self.train_step = make_train_step(self.policy, mesh, tx, shardings, schedule)
        self.rollouts: list[tuple[float, float]] = []  # (rollout seconds, student SR)

    def step(self, state, it: int, window: Window):
        """Iteration ``it``: this process's episodes rolled out (teacher, then student) and
        one update on every process's."""
        cfg, b, me = self.cfg, int(self.cfg.batch_size), jax.process_index()
        idx = batch_indices(int(cfg.seed), it, b, len(self.train_eps))
        mine = range(me * self.b_local, (me + 1) * self.b_local)
        eps = [self.train_eps[idx[k]] for k in mine]
        np_rng = [np.random.default_rng([int(cfg.seed), 11, it, k]) for k in mine]
        params = local_params(state.params)
        t0 = time.perf_counter()
        parts = []
        kw = dict(record=True, batch_size=self.b_local)
        tw = float(cfg.agent.teacher_weight)
        if tw > 0:
            _, rec = rollout(self.policy, params, self.env, eps, mode="teacher", **kw)
            parts.append(rec.episodes(tw))
        student = str(cfg.agent.student)
        got, rec = rollout(self.policy, params, self.env, eps, mode=student, rng=np_rng, **kw)
        parts.append(rec.episodes(1.0))
        t_roll = time.perf_counter() - t0
        state, m = self.train_step(state, _to_train_input(parts, self.mesh), self.rng)
        jax.block_until_ready(m)  # the next rollout waits for the update anyway
        sr = float(np.mean([_success(self.env, e) for e in got]))
        window.pending.append((it + 1, "finetune", m, ()))
        self.rollouts.append((t_roll, sr))
        return state

    def log_values(self, window: Window, fetched: list[dict]) -> tuple[dict, dict]:
        dt = window.seconds()
        out = {
            "train/loss": float(np.mean([float(m["loss"]) for m in fetched])),
            "train/nav_loss": float(np.mean([float(m["nav_loss"]) for m in fetched])),
            **last_update(fetched),
            "train/student_sr": float(np.nanmean([sr for _, sr in self.rollouts])),
            "perf/episodes_per_sec": len(window.pending) * int(self.cfg.batch_size) / dt,
            "perf/rollout_share": float(sum(t for t, _ in self.rollouts)) / dt,
        }
        if any(float(m["og_loss"]) for m in fetched):
            out["train/og_loss"] = float(np.mean([float(m["og_loss"]) for m in fetched]))
        self.rollouts = []
        return out, dict(loss=out["train/loss"])

    def evaluate(self, state, done: int):
        """Walks the validation splits; with one process, a new best also keeps the walked
        episodes."""
        walked: dict[str, list] = {}
        scores = evaluate_splits(
            self.cfg, self.policy, local_params(state.params), self.env, self.evals, walked=walked
        )
        also = None
        if jax.process_count() == 1:  # with several, each process walked only its share
            also = lambda: write_best_episodes(self.workdir, walked, done)
        return scores, best_value(self.cfg, scores), also

    def summary(self, done: int, scores: dict) -> str:
        return summary(done, scores, self.cfg)

    def data_state(self, done: int) -> dict:
        return {"iteration": done}


def _success(env, e: dict) -> float:
    if not e["expert_path"]:
        return float("nan")
    g = env.graph(e["scan"])
    return float(g.distance(e["trajectory"][-1][0], e["expert_path"][-1]) <= 3.0)


def summary(step: int, scores: dict[str, float], cfg) -> str:
    """The line a validation says: SR, SPL, nDTW (and RGS) of every split."""
    parts = []
    for split in cfg.eval.splits:
        keys = ("sr", "spl", "ndtw") + (
            ("rgs",) if agent_lib.scoring_dataset(cfg) == "reverie" else ()
        )
        vals = ", ".join(
            f"{k.upper()} {scores[f'eval/{split}/{k}']:.3f}"
            for k in keys
            if f"eval/{split}/{k}" in scores
        )
        parts.append(f"{split}: {vals}")
    return f"iteration {step}: " + "; ".join(parts)


BEST_EPISODES = "best_episodes"


def write_best_episodes(workdir: Path, walked: dict[str, list], step: int) -> None:
    """``W/best_episodes/episodes_<split>.jsonl``: the episode logs of the validation whose
    parameters ``W/best`` holds, and ``info.json`` (``step``, episodes per split). ``info.json``
    goes first and comes back last, all before ``best.json`` names the step, so an
    interrupted write is never taken for the best one's (:func:`best_episodes` checks the
    step)."""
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
    workdir = Path(workdir)
    try:
        best = json.loads((workdir / BEST_FILE).read_text())
        info = json.loads((workdir / BEST_EPISODES / "info.json").read_text())
        if int(info["step"]) != int(best["step"]) or info["episodes"].get(split) != count:
            return None
        got = load_json_or_jsonl(workdir / BEST_EPISODES / f"episodes_{split}.jsonl")
    except (OSError, ValueError, KeyError, TypeError, AttributeError):  # DataError too
        return None
    return got if len(got) == count else None
