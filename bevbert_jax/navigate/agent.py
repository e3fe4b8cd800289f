"""The agent of an export: load it, walk a split greedily, score the walk, write the submission.

``bevbert-jax evaluate --export`` and ``show-episode --export`` run an export's agent
through :func:`agent_config`, :func:`load_agent` and :func:`agent_on_split` /
:func:`agent_episode`; fine-tuning's validation walks and scores its splits with
:func:`run_agent` and :func:`score_items`.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from bevbert_jax import export as export_lib
from bevbert_jax import fileio, logs
from bevbert_jax.config import load as config_lib
from bevbert_jax.errors import DataError
from bevbert_jax.evaluation import evaluate as evaluate_lib
from bevbert_jax.evaluation import submission
from bevbert_jax.models import bevbert, ops
from bevbert_jax.navigate.env import NavEnv, episodes_from_items
from bevbert_jax.navigate.policy import Policy
from bevbert_jax.navigate.rollout import rollout
from bevbert_jax.train.start import params_from_export
from bevbert_jax.world import inputs as inputs_lib
from bevbert_jax.world import instructions, layout


# ---- data -------------------------------------------------------------------------------------
def load_split(cfg, split: str) -> tuple[list, list]:
    """(instruction items, :class:`~bevbert_jax.navigate.env.Episode` s) of one split."""
    items = inputs_lib.load_items(cfg, split, max_len=int(cfg.model.max_text_len))
    eps = episodes_from_items(
        items, int(cfg.model.max_text_len), int(cfg.model.pad_token_id), bool(cfg.agent.blind)
    )
    return items, eps


def scoring_dataset(cfg) -> str:
    return "r2r" if str(cfg.data.dataset) == "synthetic" else str(cfg.data.dataset)


def _bboxes(cfg):
    return instructions.load_bboxes(layout.bboxes(cfg).get())


# ---- the agent on a split ---------------------------------------------------------------------
def run_agent(
    policy, params, env, episodes, *, progress: bool = False, desc: str = "episodes"
) -> list[dict[str, Any]]:
    """Greedy rollouts of every episode, ``cfg.batch_size`` at a time; the episode logs."""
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
    out = []
    for e in episode_logs:
        obj = e.get("pred_obj_id")
        if dataset == "reverie" and obj is None:
            obj = -1
        out.append(submission.Prediction(e["instr_id"], [tuple(s) for s in e["trajectory"]], obj))
    return out


def score(cfg, env, items, preds, split: str) -> dict[str, float]:
    """The scorer's aggregate metrics of predictions on a split with expert paths."""
    return score_items(cfg, env, items, preds, split)[0]


def score_items(cfg, env, items, preds, split: str):
    """The scorer's ``(aggregate, per-item)`` metrics of predictions on a split."""
    dataset = scoring_dataset(cfg)
    return evaluate_lib.evaluate(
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
    shape, dtype = env.store.fields["grid_feats"][:2]
    return Policy(cfg, model, np.dtype(dtype), int(shape[1]))


# ---- an export as an agent (``bevbert-jax evaluate --export``) -----------------------------
def agent_config(export_path, spec: str | None = None, overrides=()):
    """The config to run an export's agent with: ``spec`` (a fine-tuning config the export must
    fit) when given, else the export's own config (which must be a fine-tuning one), with the
    ``key=value`` overrides applied."""
    if spec:
        return config_lib.load_config(spec, overrides, stage="finetune")
    _, ecfg, _ = export_lib.load_export(export_path)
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
    fits: :func:`bevbert_jax.train.start.check_fits`). Every parameter the agent needs must be
    in the export."""
    ops.select(cfg.model.kernels)  # the run's kernel set, before anything is traced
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
    dataset = scoring_dataset(cfg)
    submission.write_predictions(submission_path, predictions(got, dataset), dataset)
    fileio.write_jsonl(episodes_path, got)
