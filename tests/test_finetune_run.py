"""The fine-tuning and agent commands end to end on a tiny world (``bevbert_jax.main.main``).

A tiny ``pretrain`` run and its ``export`` are the initialisation; ``finetune`` runs from it
(2 iterations; 0 iterations for the initial state; slow: 4 iterations uninterrupted and
killed after 2 then resumed), ``evaluate --export`` runs the agent
and writes a submission which ``evaluate --predictions`` scores again, ``show-episode`` draws
one episode. The expected values come from elsewhere: the export's own parameters, the graph
(adjacency, success by distance), the uninterrupted run, the scorer on the written file.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from bevbert_jax import checkpoint, logs, testing
from bevbert_jax import export as export_lib
from bevbert_jax.main import main
from bevbert_jax.navigate import agent, finetune
from bevbert_jax.world import scenes

SHIFT = 0.25  # added to the exported parameters
FINETUNE = [
    "log.progress=False",
    "mesh.data=4",  # the tests' 8 fake devices; batch_size=4
    "mesh.model=2",
    "eval.splits=('val_unseen',)",
    "agent.eval_episodes=4",
]


def _world(root):
    return [*[f"--config.{o}" for o in testing.TINY_WORLD], f"--config.data.root={root}"]


def _finetune(root, workdir, total, *extra):
    return main(
        [
            "finetune",
            "--config",
            "configs/tiny.py",
            "--workdir",
            str(workdir),
            *_world(root / "world"),
            *[f"--config.{o}" for o in FINETUNE],
            f"--config.ckpt.init={root / 'export'}",
            f"--config.schedule.total_steps={total}",
            *extra,
        ]
    )


def _flat(tree, prefix=()):
    if isinstance(tree, dict):
        for k, v in tree.items():
            yield from _flat(v, prefix + (k,))
    else:
        yield "/".join(prefix), np.asarray(tree)


def _pretraining_export(root):
    """A pre-training export (stage pretrain, MLM head) of random parameters shifted by
    :data:`SHIFT`, so that no fresh initialisation can match them by chance."""
    import jax

    from bevbert_jax.config import load as config_lib
    from bevbert_jax.models import bevbert

    cfg = config_lib.load_config(
        "tiny", [*testing.TINY_WORLD, f"data.root={root / 'world'}"], stage="pretrain"
    )
    model = bevbert.from_config(cfg)
    rng = np.random.default_rng(7)  # numpy draws: no compilation of the initialiser
    params = jax.tree.map(
        lambda s: (0.02 * rng.standard_normal(s.shape) + SHIFT).astype(s.dtype),
        bevbert.param_shapes(model, cfg),
    )
    export_lib.export({"params": params}, root / "export", cfg, step=0)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    from bevbert_jax import synthetic
    from bevbert_jax.config import load as config_lib

    root = tmp_path_factory.mktemp("finetune")
    cfg = config_lib.load_config(
        "tiny", [*testing.TINY_WORLD, f"data.root={root / 'world'}"], stage="finetune"
    )
    synthetic.make_world(cfg, root / "world", progress=False, log=None)
    _pretraining_export(root)
    assert _finetune(root, root / "run", 2) == 0
    assert _finetune(root, root / "start", 0) == 0  # 0 iterations: the initial state
    with checkpoint.Checkpoints(checkpoint.checkpoint_dir(root / "start")) as ck:
        initial, step = ck.restore_params(0)
    assert step == 0
    return dict(root=root, initial=dict(_flat(initial)))


@pytest.fixture(scope="module")
def resumed(runs):
    """An uninterrupted 4-iteration run, and the same run killed during iteration 3 (after
    the checkpoint of iteration 2) and started again."""
    root = runs["root"]
    assert _finetune(root, root / "whole", 4) == 0
    real = finetune.batch_indices

    def killed_after_two(seed, iteration, *a):
        if iteration == 2:
            raise KeyboardInterrupt
        return real(seed, iteration, *a)

    finetune.batch_indices = killed_after_two
    try:
        assert _finetune(root, root / "legs", 4) == 130
    finally:
        finetune.batch_indices = real
    with checkpoint.Checkpoints(checkpoint.checkpoint_dir(root / "legs")) as ck:
        assert ck.all_steps()[-1] == 2
    assert _finetune(root, root / "legs", 4) == 0  # resumes at iteration 2
    return root


def _rows(workdir):
    out = {}
    for row in logs.read_metrics(workdir):
        out.setdefault(row["step"], {}).update(row)
    return out


def test_finetune_leaves_metrics_best_and_checkpoints(runs):
    w = runs["root"] / "run"
    rows = _rows(w)
    evals = [r for r in rows.values() if "eval/val_unseen/sr" in r]
    assert [r["step"] for r in evals] == [2]  # eval.every=2 in the tiny config
    for r in evals:
        assert 0.0 <= r["eval/val_unseen/sr"] <= 1.0 and 0.0 <= r["eval/val_unseen/spl"] <= 1.0
        assert r["eval/val_unseen/spl"] <= r["eval/val_unseen/sr"] + 1e-9  # SPL <= SR
    assert all(np.isfinite(rows[s]["train/loss"]) and rows[s]["train/loss"] > 0 for s in (1, 2))
    _, ecfg, manifest = export_lib.load_export(w / "best")
    assert str(ecfg.stage) == "finetune" and manifest["step"] == 2
    best = json.loads((w / "best.json").read_text())
    at = rows[best["step"]]
    assert best["value"] == pytest.approx(at["eval/val_unseen/sr"] + at["eval/val_unseen/spl"])
    with checkpoint.Checkpoints(checkpoint.checkpoint_dir(w)) as ck:
        assert ck.latest_step() == 2


def test_finetune_starts_from_the_pretraining_export(runs):
    params, ecfg, _ = export_lib.load_export(runs["root"] / "export")
    assert str(ecfg.get("stage", "pretrain")) == "pretrain"
    exported = dict(_flat(params))
    initial = runs["initial"]
    shared = sorted(set(exported) & set(initial))
    emb = [k for k in shared if "word_embeddings" in k]
    assert emb, shared[:10]
    for k in shared:  # every parameter the two models share is the export's at iteration 0
        np.testing.assert_array_equal(initial[k], exported[k], err_msg=k)
    mlm = [k for k in exported if "mlm" in k.lower()]
    assert mlm  # the pre-training export has an MLM head ...
    assert not [k for k in initial if "mlm" in k.lower()]  # ... the agent does not


def test_a_mismatched_config_is_refused_in_one_line(runs, capsys, tmp_path):
    capsys.readouterr()
    rc = _finetune(runs["root"], tmp_path / "bad", 2, "--config.maps.map_scale=5")
    err = capsys.readouterr().err
    assert rc != 0
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "maps.map_scale" in lines[0], err
    assert "Traceback" not in err
    assert not (tmp_path / "bad" / "checkpoints").exists()


@pytest.mark.slow
def test_resumed_run_logs_the_losses_of_the_uninterrupted_one(resumed):
    whole, legs = _rows(resumed / "whole"), _rows(resumed / "legs")
    for step in (1, 2, 3, 4):
        assert legs[step]["train/loss"] == pytest.approx(whole[step]["train/loss"], rel=1e-5)
        grad_norm = legs[step]["train/grad_norm"]
        assert grad_norm == pytest.approx(whole[step]["train/grad_norm"], rel=1e-4)
    with checkpoint.Checkpoints(checkpoint.checkpoint_dir(resumed / "legs")) as ck:
        assert ck.all_steps()[-1] == 4
    assert legs[4]["eval/val_unseen/sr"] == pytest.approx(whole[4]["eval/val_unseen/sr"])


@pytest.fixture(scope="module")
def evaluated(runs, tmp_path_factory):
    root = runs["root"]
    out = tmp_path_factory.mktemp("scores")
    args = [
        "evaluate",
        "--export",
        str(root / "run" / "best"),
        "--split",
        "val_unseen",
        "--out",
        str(out / "scores.json"),
        f"--config.data.root={root / 'world'}",
    ]
    assert main(args) == 0
    return out


def _jsonl(path):
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def test_the_best_validation_keeps_its_episodes(runs, evaluated, tmp_path):
    """The run's last validation (agent.eval_episodes=4: the tiny world's whole val_unseen)
    chose ``best``; its episode logs are kept, and they are the walks of the export that
    ``evaluate`` loads and walks again."""
    import shutil

    run = runs["root"] / "run"
    best = json.loads((run / "best.json").read_text())
    info = json.loads((run / "best_episodes" / "info.json").read_text())
    assert info == {"step": best["step"], "episodes": {"val_unseen": 4}}
    kept = _jsonl(run / "best_episodes" / "episodes_val_unseen.jsonl")
    walked = _jsonl(evaluated / "episodes_val_unseen.jsonl")
    assert len(walked) == 4 and kept == walked
    assert finetune.best_episodes(run, "val_unseen", 4) == kept
    assert finetune.best_episodes(run, "val_unseen", 5) is None  # another count of episodes
    assert finetune.best_episodes(run, "val_seen", 4) is None  # not validated
    stale = tmp_path / "stale"  # best.json names another step: not the best one's episodes
    shutil.copytree(run / "best_episodes", stale / "best_episodes")
    (stale / "best.json").write_text(json.dumps({**best, "step": best["step"] + 1}))
    assert finetune.best_episodes(stale, "val_unseen", 4) is None


def test_evaluate_checkpoint_writes_a_valid_submission(runs, evaluated):
    root = runs["root"]
    sub = json.loads((evaluated / "submission_val_unseen.json").read_text())
    cfg, _ = _finetune_cfg(root)
    items, _ = agent.load_split(cfg, "val_unseen")
    by_id = {it.instr_id: it for it in items}
    assert sorted(e["instr_id"] for e in sub) == sorted(by_id)  # every episode, once
    graphs = scenes.Scenes(root / "world" / "connectivity")
    success = []
    for e in sub:
        it = by_id[e["instr_id"]]
        traj = e["trajectory"]
        assert traj[0][0] == it.path[0]
        g = graphs[it.scan]
        for (a, *_), (b, *_) in zip(traj[:-1], traj[1:]):
            assert g.has_edge(a, b), (e["instr_id"], a, b)  # one entry per viewpoint reached
        assert all(len(s) == 3 and s[2] == 0.0 for s in traj)
        success.append(g.distance(traj[-1][0], it.path[-1]) <= 3.0)
    scores = json.loads((evaluated / "scores.json").read_text())
    assert scores["aggregate"]["sr"] == pytest.approx(np.mean(success))


def _finetune_cfg(root):
    from bevbert_jax.config import load as config_lib

    cfg = config_lib.load_config(
        "tiny", [*testing.TINY_WORLD, f"data.root={root / 'world'}"], stage="finetune"
    )
    return cfg, None


def test_the_submission_scores_the_same_as_the_predictions_command(runs, evaluated):
    root = runs["root"]
    args = [
        "evaluate",
        "--predictions",
        str(evaluated / "submission_val_unseen.json"),
        "--split",
        "val_unseen",
        "--config",
        "tiny",
        f"--config.data.root={root / 'world'}",
        "--out",
        str(evaluated / "rescored.json"),
    ]
    assert main(args) == 0
    a = json.loads((evaluated / "scores.json").read_text())["aggregate"]
    b = json.loads((evaluated / "rescored.json").read_text())["aggregate"]
    assert set(a) == set(b) and {"sr", "spl", "ndtw"} <= set(a)
    for k in a:
        assert b[k] == pytest.approx(a[k], nan_ok=True), k


def test_show_episode_draws_an_evaluated_episode(runs, evaluated):
    png = evaluated / "x.png"
    args = [
        "show-episode",
        "--episodes",
        str(evaluated / "episodes_val_unseen.jsonl"),
        "--index",
        "0",
        "--out",
        str(png),
        "--config",
        "tiny",
        f"--config.data.root={runs['root'] / 'world'}",
    ]
    assert main(args) == 0
    data = png.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000


def test_evaluate_refuses_to_write_into_the_export(runs, capsys):
    root = runs["root"]
    export = root / "run" / "best"
    before = sorted(p.name for p in export.iterdir())
    rc = main(
        [
            "evaluate",
            "--export",
            str(export),
            "--split",
            "val_unseen",
            "--out",
            str(export / "scores.json"),
            *_world(root / "world"),
        ]
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert rc != 0 and len(err) == 1 and "inside the export" in err[0]
    assert sorted(p.name for p in export.iterdir()) == before
