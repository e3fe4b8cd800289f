"""``bevbert-jax demo``: the whole pipeline on the built-in synthetic world, in one workdir.

Stages (each resumes when its output is already there, so an interrupted demo continues):

1. **world** and **maps**: the synthetic world (``{W}/world``) and its hybrid maps, made when
   absent;
2. **pretrain**: MLM, HSAP and MSI (5:5:1) -> ``{W}/pretrain`` (its ``best`` export);
3. **finetune**: the agent, initialised from the pre-training export -> ``{W}/finetune``;
4. **baseline agents**, fine-tuned the same way: without pre-training (``{W}/finetune_scratch``)
   and instruction-blind (every instruction ``[CLS] [SEP]``, ``{W}/finetune_blind``); skipped
   with ``demo.baseline_agents=False`` (ablation sweeps);
5. **evaluate**: every agent's greedy episodes on val_seen and val_unseen (the fine-tuning run's
   last validation, over every episode), beside a random walker and a shortest path to a random
   node (``demo.seeds`` seeds each), as a table (printed, ``{W}/results.md``, ``{W}/results.json``);
   the fine-tuned agent's val_unseen submission and episode logs under ``{W}/eval`` (those of
   the validation that chose ``{W}/finetune/best``, when it walked every episode, else a new
   walk of that export), and a picture of a few of its val_unseen episodes,
   ``{W}/episodes_val_unseen.png``.

Everything goes under the workdir ``W``, the resolved configs of both stages too
(``{W}/config.json``), and JAX's compilation cache (``{W}/jax_cache``, unless one is configured:
:func:`compilation_cache`). ``--config.KEY=VALUE`` overrides apply to both stages, except
``tasks.*`` (the pre-training proxy tasks, e.g. the paper's Table 6 ablation), which only
pre-training reads; ``--config.finetune.KEY=VALUE`` (``--config.pretrain.KEY=VALUE``) applies
to that stage alone. The budgets are the config's (``configs/synthetic.py``: its pretrain
and finetune stages' ``schedule.total_steps``); ``--quick`` shrinks them for a smoke run.
"""

from __future__ import annotations

import json
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bevbert_jax import fileio, logs
from bevbert_jax.config import load as config_lib
from bevbert_jax.errors import ConfigError
from bevbert_jax.evaluation import stats
from bevbert_jax.evaluation.submission import Prediction
from bevbert_jax.navigate import baselines as B
from bevbert_jax.navigate.env import NavEnv
from bevbert_jax.world.inputs import load_graph

# jax, the stages and matplotlib are imported where they are used (# lazy: start-up):
# launch/collect_seeds.py and launch/sweep.py read this module's table and overrides only

TABLE_METRICS = ("sr", "spl", "ndtw", "ne")
AGENTS = (
    ("bevbert", "BEVBert agent (pre-trained + fine-tuned)", "finetune"),
    ("scratch", "same agent, no pre-training", "finetune_scratch"),
    ("blind", "instruction-blind agent", "finetune_blind"),
)
QUICK = dict(pretrain=20, finetune=4, eval_episodes=16)


STAGE_PREFIXES = ("pretrain", "finetune")  # --config.finetune.KEY=VALUE: that stage alone


def stage_overrides(overrides: Sequence[str], stage: str) -> list[str]:
    """The demo's ``KEY=VALUE`` overrides that reach ``stage`` (pretrain | finetune).

    A plain key reaches both stages, except ``tasks.*`` (the pre-training proxy tasks, the
    paper's Table 6: the agent always trains its navigation task), which reaches pre-training
    only. ``pretrain.KEY`` / ``finetune.KEY`` reach that stage only, as ``KEY``
    (``finetune.optim.lr=1e-5``: the fine-tuning lr alone), and win over a plain ``KEY``.
    """
    out, own = [], []
    for o in overrides:
        key, eq, value = o.partition("=")
        key = key.removeprefix("config.")
        head, _, rest = key.partition(".")
        if head in STAGE_PREFIXES:
            if not rest:
                raise ConfigError(
                    f"--config.{key}: name a key after '{head}.', e.g. {head}.optim.lr=1e-5"
                )
            if head == stage:
                own.append(f"{rest}{eq}{value}")
        elif not (stage == "finetune" and head == "tasks"):
            out.append(f"{key}{eq}{value}")
    return out + own


def configs(spec: str, overrides: Sequence[str], workdir: Path, quick: bool = False):
    """(pretrain config, finetune config) of the demo: data under ``{W}/world`` unless the
    overrides point ``data.root`` elsewhere (then the maps still go under ``{W}``).
    :func:`stage_overrides` says which override reaches which stage."""
    ov_pre, ov_ft = stage_overrides(overrides, "pretrain"), stage_overrides(overrides, "finetune")
    keys = {o.partition("=")[0] for o in ov_pre}
    extra = []
    if "data.root" not in keys:
        extra.append(f"data.root={workdir / 'world'}")
    elif "data.maps_dir" not in keys:
        extra.append(f"data.maps_dir={workdir / 'maps'}")
    pre = config_lib.load_config(spec, [*extra, *ov_pre], stage="pretrain", validate_config=False)
    ft = config_lib.load_config(spec, [*extra, *ov_ft], stage="finetune", validate_config=False)
    if quick:
        _quick(pre, ft)
    if "eval.every" not in keys:  # pre-training validates once, at its end (the best export)
        pre.unlock()
        pre.eval.every = int(pre.schedule.total_steps)
        pre.lock()
    ft.unlock()
    ft.ckpt.init = str(workdir / "pretrain" / "best")
    ft.eval.every = int(ft.schedule.total_steps)  # one validation, at the end, on every episode
    ft.lock()
    return config_lib.validate(pre), config_lib.validate(ft)


def _quick(pre, ft) -> None:
    for c in (pre, ft):
        c.unlock()
    pre.schedule.total_steps = QUICK["pretrain"]
    pre.schedule.warmup_steps = 2
    pre.eval.every = QUICK["pretrain"]
    ft.schedule.total_steps = QUICK["finetune"]
    ft.agent.eval_episodes = QUICK["eval_episodes"]
    for c in (pre, ft):
        c.lock()


def _variant(cfg, **changes):
    c = config_lib.from_json_dict(config_lib.to_json_dict(cfg))
    c.unlock()
    for k, v in changes.items():
        group, _, key = k.partition(".")
        c[group][key] = v
    c.lock()
    return config_lib.validate(c)


def _final_eval(workdir: Path) -> dict[str, float]:
    out: dict[str, float] = {}
    for row in logs.read_metrics(workdir):
        out.update({k: v for k, v in row.items() if k.startswith("eval/")})
    return out


def compilation_cache(workdir: Path) -> Path | None:
    """Turns on JAX's persistent compilation cache in ``{W}/jax_cache`` (the three fine-tunings
    share their shapes, so the second and third load the first one's executables instead of
    compiling again; a resumed demo loads them all) and returns it; None, changing nothing,
    where a cache is already configured (``JAX_COMPILATION_CACHE_DIR`` or
    ``jax_compilation_cache_dir``). The executables are the ones a compilation would make, so
    the results do not change."""
    import jax  # lazy: start-up

    if jax.config.jax_compilation_cache_dir:
        return None
    cache = workdir / "jax_cache"
    cache.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(cache))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    return cache


def _done(workdir: Path, total: int) -> bool:
    from bevbert_jax import checkpoint  # lazy: start-up

    if not (workdir / "checkpoints").is_dir():
        return False
    ck = checkpoint.Checkpoints(checkpoint.checkpoint_dir(workdir))
    try:
        return ck.latest_step() == total
    finally:
        ck.close()


def _submission(cfg, run: Path, split: str, sub: Path, logs_file: Path, say) -> None:
    """The agent's submission and episode logs of ``split``: those of the validation that
    chose ``run/best`` when it walked the whole split (the same greedy walks with the same
    parameters), else a new walk of the export."""
    from bevbert_jax.navigate import agent, finetune  # lazy: start-up

    _, eps = agent.load_split(cfg, split)
    got = finetune.best_episodes(run, split, len(eps))
    if got is None:
        agent.agent_on_split(cfg, run / "best", split, sub, logs_file)
        return
    say(f"the {split} episodes of the validation that chose {run / 'best'}, not walked again")
    agent.write_walk(cfg, got, sub, logs_file)


def baselines(cfg, env, splits: dict, seeds: int, per: dict | None = None):
    """``{name: {eval/<split>/<metric>: [one value per seed]}}`` of the model-free baselines:
    a random walk of the expert paths' mean number of moves, and the shortest path to a random
    node of the house. ``per``, a dict, receives ``{name: {split: episode_sr}}`` of seed 0."""
    from bevbert_jax.navigate import agent  # lazy: start-up

    out: dict[str, dict[str, list[float]]] = {"random_walk": {}, "random_node": {}}
    per = {} if per is None else per
    for split, (items, eps) in splits.items():
        moves = int(round(np.mean([len(e.path) - 1 for e in eps])))
        for seed in range(seeds):
            rng = np.random.default_rng([seed, 3])
            for name, walk in (
                ("random_walk", lambda e, rng=rng, m=moves: B.random_walk(env, e, m, rng)),
                ("random_node", lambda e, rng=rng: B.random_node(env, e, rng)),
            ):
                preds = [Prediction(e.instr_id, list(walk(e))) for e in eps]
                agg, items_sr = agent.score_items(cfg, env, items, preds, split)
                for k, v in agg.items():
                    out[name].setdefault(f"eval/{split}/{k}", []).append(float(v))
                if seed == 0:
                    per.setdefault(name, {})[split] = {
                        str(it["instr_id"]): float(it["sr"] or 0.0) for it in items_sr
                    }
    return out


def episode_sr(cfg, env, items, got: list[dict], split: str) -> dict[str, float]:
    """``{instr_id: 1.0 | 0.0}``: the scorer's success of each walked episode."""
    from bevbert_jax.navigate import agent  # lazy: start-up

    if not got:
        return {}
    _, per_item = agent.score_items(
        cfg, env, items, agent.predictions(got, agent.scoring_dataset(cfg)), split
    )
    return {str(it["instr_id"]): float(it["sr"] or 0.0) for it in per_item}


def walked(cfg, env, splits: dict, run: Path, say) -> dict[str, dict[str, float]]:
    """``{split: episode_sr}`` of a fine-tuned run's agent: the episodes of the validation
    that chose ``run/best`` (every episode of the split), else a new greedy walk of it."""
    from bevbert_jax.navigate import agent, finetune  # lazy: start-up

    out = {}
    policy = params = None
    for split, (items, eps) in splits.items():
        got = finetune.best_episodes(run, split, len(eps))
        if got is None:
            if policy is None:
                policy, params, _ = agent.load_agent(cfg, run / "best")
            say(f"walking {split} again with {run / 'best'}")
            got = agent.run_agent(policy, params, env, eps)
        out[split] = episode_sr(cfg, env, items, got, split)
    return out


def blind_bounds(cfg, env, splits: dict) -> tuple[dict[str, dict[str, float]], dict]:
    """The blind bound (:func:`~bevbert_jax.navigate.baselines.best_blind_stop`): per split,
    each episode's success, and ``{eval/<split>/sr_all_pairs: expected SR over every pair
    the path prior allows in the split's houses}`` (free of which paths were drawn)."""
    lo, hi = int(cfg.world.path_min_edges), int(cfg.world.path_max_edges)
    per, expect = {}, {}
    for split, (items, eps) in splits.items():
        preds = [Prediction(e.instr_id, list(B.blind_stop(env, e, lo, hi))) for e in eps]
        got = [dict(instr_id=p.instr_id, trajectory=p.trajectory) for p in preds]
        per[split] = episode_sr(cfg, env, items, got, split)
        hits = pairs = 0.0
        for scan in sorted({e.scan for e in eps}):
            p, n = B.blind_bound_all_pairs(env.graph(scan), lo, hi)
            hits, pairs = hits + p * n, pairs + n
        expect[f"eval/{split}/sr_all_pairs"] = hits / pairs if pairs else float("nan")
    return per, expect


def reader_walks(cfg, env, splits: dict) -> dict[str, dict[str, float]]:
    """Per split, each episode's success for the scripted reader
    (:mod:`~bevbert_jax.navigate.reader`) of the text the model reads (the instruction cut at
    ``model.max_text_len``): what reading this world's instructions is worth."""
    from bevbert_jax.navigate import reader  # lazy: start-up
    from bevbert_jax.world.tokenizers import tokenizer_from_config  # lazy: start-up

    rd, tok = reader.from_config(cfg, env), tokenizer_from_config(cfg)
    out = {}
    for split, (items, eps) in splits.items():
        got = [
            dict(instr_id=e.instr_id, trajectory=rd.trajectory(env, e, reader.model_text(e, tok)))
            for e in eps
        ]
        out[split] = episode_sr(cfg, env, items, got, split)
    return out


def stats_table(
    rows: list[tuple[str, dict[str, dict[str, float]]]], splits: Sequence[str]
) -> tuple[str, dict]:
    """A markdown table of SR with its standard error per split (clustered by path,
    :mod:`~bevbert_jax.evaluation.stats`) and the first row's SR minus each other row's on the
    same episodes (paired), and the same numbers as a dict."""
    head = ["agent"] + [f"{s} SR" for s in splits]
    head += [f"{s}: {rows[0][0].split(' (')[0]} minus row" for s in splits]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    out: dict[str, dict[str, float]] = {}
    for k, (name, per) in enumerate(rows):
        cells, vals = [name], {}
        for s in splits:
            ep = per.get(s, {})
            m, se = stats.clustered_mean(list(ep.values()), [stats.path_of(i) for i in ep])
            vals[f"{s}/sr"], vals[f"{s}/sr_se"] = m, se
            cells.append(f"{100 * m:.1f} ± {100 * se:.1f}" if ep else "-")
        for s in splits:
            if k == 0 or not per.get(s):
                cells.append("-")
                continue
            d, se, n = stats.paired_difference(rows[0][1].get(s, {}), per[s])
            vals[f"{s}/paired_diff"], vals[f"{s}/paired_diff_se"] = d, se
            cells.append(f"{100 * d:+.1f} ± {100 * se:.1f}")
        out[name] = vals
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines), out


def table(rows: list[tuple[str, dict[str, Any]]], splits: Sequence[str]) -> str:
    """A markdown table: one row per agent, SR / SPL / nDTW / NE per split (mean +- std over
    seeds where a row has several)."""
    head = ["agent"] + [f"{s} {m.upper()}" for s in splits for m in TABLE_METRICS]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, vals in rows:
        cells = [name]
        for s in splits:
            for m in TABLE_METRICS:
                v = vals.get(f"eval/{s}/{m}")
                if v is None:
                    cells.append("-")
                    continue
                v = np.atleast_1d(np.asarray(v, np.float64))
                scale, unit = (1.0, " m") if m == "ne" else (100.0, "")
                text = f"{scale * v.mean():.1f}{unit}"
                if len(v) > 1:
                    text += f" ± {scale * v.std():.1f}"
                cells.append(text)
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def shown_episodes(logs: list[dict], n: int, success) -> list[dict]:
    """The ``n`` episodes of the picture: successes and failures half and half where the logs
    have both (successes first, the extra one when ``n`` is odd), each from another path, in
    the logs' order; then what is left, in that order, where one kind runs short.

    ``success(ep)`` says whether episode ``ep`` succeeded (None: no goal to score, a failure
    here). An ``instr_id`` ``{path}_{k}`` names its path (the episode itself otherwise)."""
    seen, wins, losses, rest = set(), [], [], []
    for ep in logs:
        path = str(ep.get("instr_id", id(ep))).rsplit("_", 1)[0]
        if path in seen:
            rest.append(ep)
            continue
        seen.add(path)
        (wins if success(ep) else losses).append(ep)
    n_win = min(len(wins), max(n - len(losses), (n + 1) // 2))
    chosen = wins[:n_win] + losses[: n - n_win]
    extra = wins[n_win:] + losses[n - n_win :] + rest
    return chosen + extra[: n - len(chosen)]


def picture(cfg, logs: list[dict], out: Path, n: int = 4) -> Path:
    """A grid of ``n`` episodes (floor plan, the agent's path, the expert path, the
    instruction) as one PNG: successes and failures half and half, each from another path
    (:func:`shown_episodes`)."""
    import matplotlib  # lazy: start-up

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # lazy: start-up

    from bevbert_jax.navigate.plot import outcome, render_episode  # lazy: start-up

    graphs = {}

    def success(ep):
        if ep["scan"] not in graphs:
            graphs[ep["scan"]] = load_graph(cfg, ep["scan"])
        return outcome(ep, graphs[ep["scan"]])["success"]

    chosen = shown_episodes(logs, n, success)
    cols = 2
    rows = (len(chosen) + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(cols * 8, rows * 8), squeeze=False)
    with tempfile.TemporaryDirectory() as tmp:
        for k, ep in enumerate(chosen):
            p = render_episode(cfg, ep, Path(tmp) / f"{k}.png", dpi=100)
            ax = axes[k // cols][k % cols]
            ax.imshow(plt.imread(p))
            ax.axis("off")
    for k in range(len(chosen), rows * cols):
        axes[k // cols][k % cols].axis("off")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp_out = out.with_name(out.name + ".tmp.png")
    fig.savefig(tmp_out, dpi=100)
    plt.close(fig)
    tmp_out.replace(out)
    return out


def sr_stats(cfg, env, splits: dict, runs: list[tuple[str, Path]], per_base: dict, say):
    """(markdown, values, all-pairs blind bound) of the SR table with standard errors: every
    fine-tuned run's agent (``runs``: label, workdir), the scripted reader, the blind bound
    and the random baselines' seed 0 (``per_base``, from :func:`baselines`)."""
    per_agent = [(label, walked(cfg, env, splits, run, say)) for label, run in runs]
    bound, bound_all = blind_bounds(cfg, env, splits)
    per_agent += [
        (
            "scripted reader of the world's grammar (the text the model reads)",
            reader_walks(cfg, env, splits),
        ),
        ("blind bound (knows the graph and the path prior, not the text)", bound),
        ("random walker (seed 0)", per_base["random_walk"]),
        ("shortest path to a random node (seed 0)", per_base["random_node"]),
    ]
    text, vals = stats_table(per_agent, list(splits))
    return text, vals, bound_all


def results_markdown(workdir, text, stats_text, splits, bound_all, times, total, earlier) -> str:
    """``results.md``: both tables, the splits' sizes, the stage times, the all-pairs bound."""
    paths = {s: len({stats.path_of(e.instr_id) for e in splits[s][1]}) for s in splits}
    all_pairs = ", ".join(f"{s} {100 * bound_all[f'eval/{s}/sr_all_pairs']:.1f} %" for s in splits)
    return (
        f"# bevbert-jax demo ({workdir})\n\n{text}\n\nSR, SPL, nDTW in %, NE in metres; "
        f"greedy agents; "
        + ", ".join(f"{s}: {len(splits[s][1])} episodes of {paths[s]} paths" for s in splits)
        + ". Stage times: "
        + ", ".join(f"{k} {v:.0f} s" for k, v in times.items())
        + f"; total {total:.0f} s"
        + (f" (done by an earlier run, not timed here: {', '.join(earlier)})" if earlier else "")
        + f".\n\n{stats_text}\n\nSR ± its standard error, in %; the episodes of a path "
        "count as one sample (an agent that ignores the text walks them alike); the margins "
        "are paired: the first row's SR minus the row's, on the same episodes. The blind "
        "bound over every pair the path prior allows in the split's houses (not only the "
        f"drawn paths): {all_pairs}.\n"
    )


def run(
    spec: str,
    overrides: Sequence[str],
    workdir: str | Path,
    *,
    quick: bool = False,
    say: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Runs (or resumes) every stage; returns the results table's values."""
    from bevbert_jax import prepare  # lazy: start-up
    from bevbert_jax.navigate import agent, finetune  # lazy: start-up
    from bevbert_jax.pretrain import train  # lazy: start-up

    workdir = Path(workdir)
    pre, ft = configs(spec, overrides, workdir, quick)  # a bad override leaves no folder behind
    workdir.mkdir(parents=True, exist_ok=True)
    compilation_cache(workdir)
    fileio.write_json(
        workdir / "config.json",
        {"pretrain": config_lib.to_json_dict(pre), "finetune": config_lib.to_json_dict(ft)},
        indent=1,
    )
    t0 = time.perf_counter()
    times: dict[str, float] = {}
    earlier: list[str] = []  # stages that an earlier run of this workdir finished

    def stage(name: str, fn: Callable[[], Any]) -> Any:
        say(f"== {name}")
        t = time.perf_counter()
        got = fn()
        times[name] = time.perf_counter() - t
        say(f"== {name}: {times[name]:.0f} s")
        return got

    stage(
        "world and maps",
        lambda: prepare.prepare_maps(pre, progress=bool(pre.log.progress), say=say),
    )
    if not _done(workdir / "pretrain", int(pre.schedule.total_steps)):
        stage("pretrain", lambda: train.train(pre, workdir / "pretrain", say=say))
    else:
        earlier.append("pretrain")
    variants = {
        "bevbert": ft,
        "scratch": _variant(ft, **{"ckpt.init": ""}),
        "blind": _variant(ft, **{"agent.blind": True}),
    }
    seeds = int(ft.demo.seeds)
    results: list[tuple[str, dict[str, Any]]] = []
    agents = AGENTS if bool(ft.demo.baseline_agents) else AGENTS[:1]
    for key, label, folder in agents:
        w = workdir / folder
        if not _done(w, int(ft.schedule.total_steps)):
            stage(
                f"finetune: {label}", lambda c=variants[key], w=w: finetune.finetune(c, w, say=say)
            )
        else:
            earlier.append(f"finetune: {label}")
        results.append((label, _final_eval(w)))
    env = NavEnv.from_config(ft)
    limit = int(ft.agent.eval_episodes)
    splits = {}
    for s in ft.eval.splits:
        items, eps = agent.load_split(ft, s)
        splits[s] = (items[:limit], eps[:limit]) if limit else (items, eps)
    per_base: dict = {}
    base = stage("baselines", lambda: baselines(ft, env, splits, seeds, per_base))
    results.append((f"random walker ({seeds} seeds)", base["random_walk"]))
    results.append((f"shortest path to a random node ({seeds} seeds)", base["random_node"]))
    stats_text, stats_vals, bound_all = stage(
        "standard errors",
        lambda: sr_stats(
            ft, env, splits, [(lb, workdir / f) for _, lb, f in agents], per_base, say
        ),
    )
    # the agent's val_unseen submission, episode logs and scores, and a picture of a few
    split = "val_unseen" if "val_unseen" in splits else next(iter(splits))
    ev = workdir / "eval"
    sub, logs_file = ev / f"submission_{split}.json", ev / f"episodes_{split}.jsonl"
    stage("submission", lambda: _submission(ft, workdir / "finetune", split, sub, logs_file, say))
    logs = [json.loads(line) for line in logs_file.read_text().splitlines() if line.strip()]
    png = stage(
        "picture",
        lambda: picture(ft, logs, workdir / f"episodes_{split}.png", int(ft.demo.episodes_shown)),
    )
    text = table(results, list(splits))
    total = time.perf_counter() - t0
    md = results_markdown(workdir, text, stats_text, splits, bound_all, times, total, earlier)
    fileio.write_bytes(workdir / "results.md", md.encode())
    payload = {
        "rows": [{"agent": n, **{k: v for k, v in r.items()}} for n, r in results],
        "sr_stats": stats_vals,
        "blind_bound_all_pairs": bound_all,
        "seconds": times,
        "total_seconds": total,
        "done_earlier": earlier,
    }
    fileio.write_json(workdir / "results.json", payload, indent=1)
    say("\n" + text + "\n\n" + stats_text + "\n")
    say(f"wrote {workdir / 'results.md'}, {png} and the submission {sub}")
    return payload
