"""The paper's ablations as sweeps (configs/ablations/), the table that collects them
(launch/collect_ablations.py) and the spatial-reasoning analysis (benchmarks/spatial_reasoning.py)
on hand-made demo runs in the demo's layout, with hand-chosen numbers."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest

from bevbert_jax import demo
from bevbert_jax.config import load as config_lib
from bevbert_jax.errors import ConfigError
from bevbert_jax.world import scenes

ROOT = Path(__file__).resolve().parents[1]
ABLATIONS = sorted(
    p for p in (ROOT / "bevbert_jax" / "configs" / "ablations").glob("*.py") if p.stem[0] != "_"
)


def _script(rel: str):
    name = f"_script_{Path(rel).stem}"
    spec = importlib.util.spec_from_file_location(name, ROOT / rel)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


sweep = _script("launch/sweep.py")
collect = _script("launch/collect_ablations.py")
spatial = _script("benchmarks/spatial_reasoning.py")


# ---- the grids ---------------------------------------------------------------------------------
def test_one_grid_per_paper_table():
    assert [p.stem for p in ABLATIONS] == ["kappa", "map_scale", "map_variant", "proxy_tasks"]


@pytest.mark.parametrize("path", ABLATIONS, ids=lambda p: p.stem)
def test_every_ablation_expands_into_valid_demo_runs(path, tmp_path):
    module, _ = config_lib.load_module(str(path))
    assert module.STAGES == ("pretrain", "finetune")
    runs = []
    module.sweep(lambda **kw: runs.append(kw))
    cmds = sweep.expand(str(path), "demo", str(tmp_path), [])  # validates both stages
    assert len(cmds) == len(runs) >= 3
    for cmd in cmds:
        assert cmd[:3] == ["bevbert-jax", "demo", "--config"]
        rest, overrides = config_lib.split_config_args(cmd[1:])
        pre, ft = demo.configs(str(path), overrides, Path(rest[4]))
        assert pre.stage == "pretrain" and ft.stage == "finetune"
        assert ft.tasks.names == ("hsap",)  # tasks.* reach pre-training only
        # ablation runs fine-tune the main agent only; the proxy grid's full row also the
        # no-pre-training agent (Table 6's row "none")
        full_proxy = path.stem == "proxy_tasks" and "msi" in pre.tasks.names
        assert bool(ft.demo.baseline_agents) == full_proxy
        if pre.model.map_variant == "topo":
            assert "msi" not in pre.tasks.names


def test_a_demo_grid_takes_extra_overrides_for_one_stage(tmp_path):
    """``--config.finetune.KEY=VALUE`` after a demo grid reaches every run's fine-tuning only
    (the README's way to rerun the grids at the earlier feature dropout); one that sets a key
    the grid sweeps is refused."""
    path = ROOT / "configs" / "ablations" / "kappa.py"
    extra = ["config.finetune.model.feat_dropout=0.4"]
    cmds = sweep.expand(str(path), "demo", str(tmp_path), extra)
    assert len(cmds) == 3 and all(c[-1] == "--config.finetune.model.feat_dropout=0.4" for c in cmds)
    for cmd in cmds:
        rest, overrides = config_lib.split_config_args(cmd[1:])
        pre, ft = demo.configs(str(path), overrides, Path(rest[4]))
        assert (pre.model.feat_dropout, ft.model.feat_dropout) == (0.0, 0.4)
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # validating writes nothing
    with pytest.raises(ConfigError, match="sweeps"):
        sweep.expand(str(path), "demo", str(tmp_path), ["config.finetune.maps.kappa=2"])
    with pytest.raises(ConfigError, match="unknown config key"):
        sweep.expand(str(path), "pretrain", str(tmp_path), extra)  # one stage: no prefixes


def test_grid_values_and_the_packaged_name():
    def grid(stem):
        module, _ = config_lib.load_module(f"ablations/{stem}")  # found by its packaged name
        runs = []
        module.sweep(lambda **kw: runs.append(kw))
        return runs

    assert [r["maps.kappa"] for r in grid("kappa")] == [0, 1, 2]
    assert [r["model.map_variant"] for r in grid("map_variant")] == ["topo", "metric", "hybrid"]
    assert [(r["maps.map_scale"], r["maps.cell_size"]) for r in grid("map_scale")] == [
        (7, 0.5),
        (11, 0.5),
        (15, 0.5),
        (11, 1.0),
    ]
    assert [r["tasks.names"] for r in grid("proxy_tasks")] == [
        ("mlm",),
        ("mlm", "hsap"),
        ("mlm", "hsap", "msi"),
    ]
    assert (ROOT / "configs" / "ablations" / "kappa.py").is_file()  # configs/ is the package's


# ---- collect_ablations -------------------------------------------------------------------------
CONFIG = {  # the keys a demo's config.json holds that the table reads (a real one holds all)
    "stage": "finetune",
    "model": {"map_variant": "hybrid", "map_scale": 11},
    "maps": {"map_scale": 11, "cell_size": 0.5, "kappa": 1},
    "tasks": {"names": ["hsap"], "ratios": [1]},
    "data": {"root": "runs/x/world"},
    "schedule": {"total_steps": 300},
    "demo": {"baseline_agents": False},
}


def _metrics(split_values: dict[str, tuple[float, float, float, float]]) -> dict[str, float]:
    return {
        f"eval/{s}/{m}": v
        for s, vals in split_values.items()
        for m, v in zip(("sr", "spl", "ndtw", "ne"), vals)
    }


def make_run(folder: Path, *, results=None, final=None, scratch=None, **changes) -> Path:
    """A demo workdir: config.json (both stages; ``group.key=value`` changes), and
    results.json rows (``results``: the main agent, ``scratch``: the no-pre-training agent) or
    the fine-tuning run's metrics.jsonl with a validation at its last step (``final``)."""
    stages = {}
    for stage in ("pretrain", "finetune"):
        c = json.loads(json.dumps(CONFIG))
        c["stage"] = stage
        if stage == "pretrain":
            c["tasks"] = {"names": ["mlm", "hsap", "msi"], "ratios": [5, 5, 1]}
        for k, v in changes.items():
            group, key = k.split("__")
            if group != "tasks" or stage == "pretrain":
                c[group][key] = v
        c["model"]["map_scale"] = c["maps"]["map_scale"]
        stages[stage] = c
    folder.mkdir(parents=True)
    (folder / "config.json").write_text(json.dumps(stages))
    if results is not None:
        rows = [{"agent": collect.MAIN_AGENT, **_metrics(results)}]
        if scratch is not None:
            rows.append({"agent": collect.SCRATCH_AGENT, **_metrics(scratch)})
        rows.append({"agent": "random walker (3 seeds)", "eval/val_unseen/sr": [0.1, 0.2, 0.3]})
        (folder / "results.json").write_text(json.dumps({"rows": rows, "seconds": {}}))
    if final is not None:
        (folder / "finetune").mkdir()
        lines = [
            {"step": 100, **_metrics({"val_unseen": (0.9, 0.9, 0.9, 0.1)})},  # not the last
            {"step": 300, "train/loss": 1.0},
            {"step": 300, **_metrics(final)},
        ]
        (folder / "finetune" / "metrics.jsonl").write_text(
            "".join(json.dumps(r) + "\n" for r in lines) + '{"step": 3'  # a torn last line
        )
    return folder


def test_collect_a_kappa_grid(tmp_path, capsys):
    g = tmp_path / "kappa"
    make_run(
        g / "kappa=0",
        results={"val_seen": (0.5, 0.4, 0.6, 2.5), "val_unseen": (0.25, 0.2, 0.3, 4.0)},
        maps__kappa=0,
    )
    make_run(
        g / "kappa=1",
        results={"val_seen": (0.75, 0.5, 0.7, 1.5), "val_unseen": (0.5, 0.375, 0.5, 3.0)},
        maps__kappa=1,
    )
    make_run(
        g / "kappa=2",
        final={"val_seen": (0.625, 0.5, 0.75, 2.0), "val_unseen": (0.4, 0.3, 0.4, 3.5)},
        maps__kappa=2,
    )
    make_run(g / "kappa=3", maps__kappa=3)  # started, nothing finished
    (g / "world").mkdir()
    out = tmp_path / "t" / "table.md"
    assert collect.main(["--runs", str(g), "--out", str(out)]) == 0
    got = capsys.readouterr()
    head = (
        "| # | κ | val_seen SR | val_seen SPL | val_seen nDTW | val_seen NE | val_unseen SR "
        "| val_unseen SPL | val_unseen nDTW | val_unseen NE | run |"
    )
    assert got.out.splitlines()[:5] == [
        head,
        "|" + "---|" * 11,
        f"| 1 | 0 | 50.0 | 40.0 | 60.0 | 2.50 m | 25.0 | 20.0 | 30.0 | 4.00 m | {g}/kappa=0 |",
        f"| 2 | 1 | **75.0** | **50.0** | 70.0 | **1.50 m** | **50.0** | **37.5** | **50.0** "
        f"| **3.00 m** | {g}/kappa=1 |",
        f"| 3 | 2 | 62.5 | **50.0** | **75.0** | 2.00 m | 40.0 | 30.0 | 40.0 | 3.50 m "
        f"| {g}/kappa=2 (finetune/metrics.jsonl) |",
    ]
    assert f"skipped {g}/kappa=3: unfinished" in got.err
    assert f"skipped {g}/world: not a demo run" in got.err
    text = out.read_text()
    assert head in text and "kappa=3: unfinished" in text


def test_collect_proxy_tasks_adds_the_none_row_and_map_sizes(tmp_path, capsys):
    g = tmp_path / "proxy"
    r = {"val_seen": (0.5, 0.5, 0.5, 2.0), "val_unseen": (0.5, 0.5, 0.5, 2.0)}
    make_run(g / "a", results=r, tasks__names=["mlm"], tasks__ratios=[1])
    make_run(
        g / "b",
        results=r,
        scratch={"val_seen": (0.25, 0.25, 0.25, 5.0), "val_unseen": (0.0, 0.0, 0.1, 6.0)},
        demo__baseline_agents=True,
    )
    assert collect.main(["--runs", str(g)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("| # | proxy tasks | val_seen SR |")  # demo.* is no column
    assert [line.split(" | ")[1] for line in lines[2:5]] == ["none", "MLM", "MLM + HSAP + MSI"]
    assert lines[2].endswith(f"{g}/b (same agent, no pre-training) |")
    # Table 7: scale and cell size, and the map's extent
    g = tmp_path / "scale"
    make_run(g / "s7", results=r, maps__map_scale=7)
    make_run(g / "s11c1", results=r, maps__cell_size=1.0)
    assert collect.main(["--runs", str(g / "s7"), "--runs", str(g / "s11c1")]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("| # | scale | cell size | map size | val_seen SR |")
    assert [line.split(" | ")[1:4] for line in lines[2:4]] == [
        ["7×7", "0.5 m", "3.5 m"],
        ["11×11", "1 m", "11 m"],
    ]
    # one run: the column comes from the folder's name
    assert collect.main(["--runs", str(tmp_path / "kappa=2")]) == 2  # (missing)
    make_run(tmp_path / "kappa=2", results=r, maps__kappa=2)
    capsys.readouterr()
    assert collect.main(["--runs", str(tmp_path / "kappa=2")]) == 0
    assert capsys.readouterr().out.splitlines()[2].startswith("| 1 | 2 | 50.0 |")


def test_collect_errors_are_one_line(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    (tmp_path / "pre").mkdir()
    (tmp_path / "pre" / "config.json").write_text(json.dumps({"stage": "pretrain"}))
    for name, msg in (
        ("nope", "no such folder"),
        ("empty", "not a demo run (no config.json) nor a folder of demo runs"),
        ("pre", "not a demo run (its config.json has no 'pretrain' and 'finetune' stages"),
    ):
        assert collect.main(["--runs", str(tmp_path / name)]) == 2
        err = capsys.readouterr().err
        assert err.startswith("collect_ablations: error: --runs") and msg in err, err
        assert err.count("\n") == 1


# ---- spatial reasoning -------------------------------------------------------------------------
@pytest.mark.parametrize(
    "text, paper, words",
    [
        ("Walk forward and stop.", 0, 1),
        ("Turn left, then take the second door on your left.", 2, 3),
        # a phrase counts once, the longest first; 'nearest' is not also 'near'
        ("Stop to your left of the nearest chair, in front of the TV.", 3, 2),
        ("Pass the two stools between the bed and the end of the hallway.", 3, 2),
        ("Go through the door, turn right, walk past 3 chairs.", 1, 3),
        ("Leftmost door; LEFT SIDE OF the desk; bottom of the stairs", 3, 1),
    ],
)
def test_token_counts(text, paper, words):
    assert spatial.count_tokens(text) == paper
    assert spatial.count_tokens(text, spatial.WORDS) == words


def test_paper_tokens_are_the_appendix_table():
    # the paper's appendix lists 25 spatial phrases and 24 numerical tokens (8 ordinals, 8
    # number words, the digits 1..8)
    assert len(spatial.SPATIAL_TOKENS) == 25 and len(set(spatial.SPATIAL_TOKENS)) == 25
    assert len(spatial.NUMERICAL_TOKENS) == 24
    assert {"to your left", "rightmost", "next to", "bottom of"} <= set(spatial.SPATIAL_TOKENS)
    assert {"third", "five", "8"} <= set(spatial.NUMERICAL_TOKENS)


def test_buckets():
    b = spatial.parse_buckets("0-1,2,3,4,5+")
    assert [spatial.bucket_of(n, b) for n in (0, 1, 2, 4, 5, 17)] == [
        "0-1",
        "0-1",
        "2",
        "4",
        "5+",
        "5+",
    ]
    assert spatial.bucket_of(3, spatial.parse_buckets("0-1,4+")) is None
    for bad in ("0-1,1-2", "a", "3-1", "2+,5"):
        with pytest.raises(spatial.SpatialError):
            spatial.parse_buckets(bad)


def _line_world(root: Path) -> Path:
    """One scan: viewpoints v0..v5 on a line, 2 m apart."""
    conn = root / "world" / "connectivity"
    conn.mkdir(parents=True)
    ids = [f"v{k}" for k in range(6)]
    pos = np.array([[2.0 * k, 0.0, 1.5] for k in range(6)])
    data = scenes.to_connectivity(ids, pos, [(k, k + 1) for k in range(5)])
    (conn / "s0_connectivity.json").write_text(json.dumps(data))
    return conn


def _spatial_run(folder: Path, episodes: list[tuple[str, list[str]]]) -> Path:
    """A demo run whose val_unseen episodes all follow the expert path v0 -> v4 (goal v4) with
    the instruction and the walk given."""
    (folder / "eval").mkdir(parents=True)
    cfg = {"finetune": {"data": {"root": str(folder / "world"), "connectivity_dir": ""}}}
    (folder / "config.json").write_text(json.dumps({"pretrain": {}, **cfg}))
    logs = [
        {
            "instr_id": f"{k}_0",
            "scan": "s0",
            "instruction": text,
            "trajectory": [[v, 0.0, 0.0] for v in walk],
            "expert_path": ["v0", "v1", "v2", "v3", "v4"],
        }
        for k, (text, walk) in enumerate(episodes)
    ]
    logs.append({**logs[0], "instr_id": "x", "expert_path": []})  # no expert path: left out
    text = "".join(json.dumps(e) + "\n" for e in logs)
    (folder / "eval" / "episodes_val_unseen.jsonl").write_text(text)
    return folder


def test_spatial_reasoning_table(tmp_path, capsys):
    plain = "Walk forward and stop."  # 0 paper tokens
    two = "Take the second door on your left."  # 2
    five = "Go between the bed and the sofa, stop next to the first chair on your right, near it."
    assert [spatial.count_tokens(t) for t in (plain, two, five)] == [0, 2, 5]
    straight = ["v0", "v1", "v2", "v3", "v4"]  # success, SPL 1
    short = ["v0", "v1", "v2", "v3"]  # 2 m from the goal: a success, SPL 1
    far = ["v0", "v1", "v2"]  # 4 m: a failure
    detour = ["v0", "v1", "v2", "v3", "v4", "v5", "v4"]  # success, SPL 8 / 12
    hybrid = _spatial_run(
        tmp_path / "hybrid", [(plain, straight), (plain, far), (two, detour), (five, short)]
    )
    _line_world(hybrid)
    topo = _spatial_run(
        tmp_path / "topo", [(plain, straight), (plain, straight), (two, far), (five, far)]
    )
    conn = _line_world(tmp_path / "elsewhere")
    args = ["--runs", str(hybrid), str(topo), "--buckets", "0-1,2,3,4,5+"]
    assert spatial.main([*args, "--connectivity", str(conn)]) == 0
    got = capsys.readouterr()
    assert got.out.splitlines()[:9] == [
        "| paper tokens | episodes | hybrid SR | hybrid SPL | topo SR | topo SPL |",
        "|---|---|---|---|---|---|",
        "| 0-1 | 2 | 50.0 | 50.0 | 100.0 | 100.0 |",
        "| 2 | 1 | 100.0 | 66.7 | 0.0 | 0.0 |",
        "| 3 | 0 | - | - | - | - |",
        "| 4 | 0 | - | - | - | - |",
        "| 5+ | 1 | 100.0 | 100.0 | 0.0 | 0.0 |",
        "| all | 4 | 75.0 | 66.7 | 50.0 | 50.0 |",
        "",
    ]
    assert "hybrid: 1 episodes without an expert path left out" in got.err
    # the run's own connectivity (config.json's data.root); topo's has none there
    assert spatial.main(["--runs", str(hybrid), "--min-episodes", "1"]) == 0
    out = capsys.readouterr().out
    assert "| 3 |" not in out and "| 5+ | 1 | 100.0 | 100.0 |" in out
    assert spatial.main(["--runs", str(topo)]) == 2
    assert "pass --connectivity DIR" in capsys.readouterr().err
    assert spatial.main(["--runs", str(tmp_path / "nope")]) == 2
    assert "no such folder" in capsys.readouterr().err
    (tmp_path / "half").mkdir()
    assert spatial.main(["--runs", str(tmp_path / "half")]) == 2
    assert "has no eval/episodes_val_unseen.jsonl" in capsys.readouterr().err


# ---- seeds of the demo (launch/collect_seeds.py) ---------------------------------------------

seeds = _script("launch/collect_seeds.py")


def _seed_run(folder: Path, main_sr: float, blind_sr: float, walk: list[float]) -> Path:
    folder.mkdir(parents=True)
    rows = [
        {"agent": seeds.MAIN_AGENT, "eval/val_unseen/sr": main_sr, "eval/val_unseen/ne": 7.0},
        {"agent": "instruction-blind agent", "eval/val_unseen/sr": blind_sr},
        {"agent": "random walker (3 seeds)", "eval/val_unseen/sr": walk},
    ]
    (folder / "results.json").write_text(json.dumps({"rows": rows}))
    return folder


def test_collect_seeds_table_and_margins(tmp_path, capsys):
    runs = [
        _seed_run(tmp_path / "s0", 0.30, 0.20, [0.05, 0.10, 0.15]),
        _seed_run(tmp_path / "s1", 0.40, 0.10, [0.05, 0.10, 0.15]),
    ]
    out = tmp_path / "seeds.md"
    assert seeds.main(["--runs", *map(str, runs), "--out", str(out)]) == 0
    md = out.read_text()
    # main: mean of 30 and 40 = 35.0, population std 5.0; blind 15.0 +- 5.0; the walker's
    # six seeds 5, 10, 15, 5, 10, 15: mean 10.0, population std sqrt(50 / 3) = 4.08
    assert "| BEVBert agent (pre-trained + fine-tuned) | 35.0 ± 5.0 | - | - | 7.0 m ± 0.0 |" in md
    assert "| instruction-blind agent | 15.0 ± 5.0 |" in md
    assert "| random walker (3 seeds) | 10.0 ± 4.1 |" in md
    # margins by run: blind 30-20 = +10, 40-10 = +30 (min +10, mean +20); walker (its mean in
    # a run, 10) +20, +30
    assert "| instruction-blind agent | +10.0 | +30.0 | +10.0 | +20.0 |" in md
    assert "| random walker (3 seeds) | +20.0 | +30.0 | +20.0 | +25.0 |" in md
    assert md in capsys.readouterr().out


def test_collect_seeds_paired_margins_from_the_runs_stats(tmp_path, capsys):
    runs = [
        _seed_run(tmp_path / "s0", 0.30, 0.20, [0.1]),
        _seed_run(tmp_path / "s1", 0.40, 0.10, [0.1]),
    ]
    stats = {seeds.MAIN_AGENT: {}, "instruction-blind agent": {}}
    for run, (d, se) in zip(runs, [(0.1, 0.02), (0.3, 0.025)]):
        stats["instruction-blind agent"] = {
            "val_unseen/paired_diff": d,
            "val_unseen/paired_diff_se": se,
        }
        payload = json.loads((run / "results.json").read_text())
        payload["sr_stats"] = stats
        (run / "results.json").write_text(json.dumps(payload))
    assert seeds.main(["--runs", *map(str, runs)]) == 0
    out = capsys.readouterr().out
    assert "| instruction-blind agent | +10.0 ± 2.0 | +30.0 ± 2.5 |" in out
    # a run from before the demo wrote them has none: the section is left out
    assert seeds.paired_section([tmp_path / "nope"], "val_unseen") == ""


def test_collect_seeds_errors_are_one_line(tmp_path, capsys):
    ok = _seed_run(tmp_path / "ok", 0.3, 0.2, [0.1])
    (tmp_path / "unfinished").mkdir()
    assert seeds.main(["--runs", str(ok), str(tmp_path / "unfinished")]) == 2
    err = capsys.readouterr().err
    assert "has no results.json: not a finished demo run" in err and "Traceback" not in err
    other = tmp_path / "other"
    other.mkdir()
    (other / "results.json").write_text(json.dumps({"rows": [{"agent": seeds.MAIN_AGENT}]}))
    assert seeds.main(["--runs", str(ok), str(other)]) == 2
    assert "collect runs of the same demo" in capsys.readouterr().err
    (other / "results.json").write_text("{not json")
    assert seeds.main(["--runs", str(other)]) == 2
    assert "is not a demo's results.json" in capsys.readouterr().err
    (other / "results.json").write_text(json.dumps({"rows": [1, 2]}))
    assert seeds.main(["--runs", str(other)]) == 2
    assert "its rows are not objects" in capsys.readouterr().err
    before = (ok / "results.json").read_text()
    assert seeds.main(["--runs", str(ok), "--out", str(ok / "results.json")]) == 2
    assert "is one of the runs' results.json" in capsys.readouterr().err
    assert (ok / "results.json").read_text() == before


def test_the_demo_validates_pretraining_once_at_its_end(tmp_path):
    cfg = str(ROOT / "configs" / "synthetic.py")
    pre, ft = demo.configs(cfg, [], tmp_path)
    assert int(pre.eval.every) == int(pre.schedule.total_steps) == 19200
    assert int(ft.eval.every) == int(ft.schedule.total_steps) == 40
    pre, _ = demo.configs(cfg, ["eval.every=400"], tmp_path)
    assert int(pre.eval.every) == 400 and int(pre.schedule.total_steps) == 19200


def test_demo_overrides_reach_one_stage_with_its_prefix(tmp_path):
    cfg = str(ROOT / "configs" / "synthetic.py")
    pre, ft = demo.configs(cfg, ["config.finetune.optim.lr=1e-5"], tmp_path)
    assert float(ft.optim.lr) == 1e-5 and float(pre.optim.lr) == 1e-3  # synthetic.py's own
    pre, ft = demo.configs(cfg, ["pretrain.schedule.total_steps=300", "optim.lr=2e-4"], tmp_path)
    assert int(pre.schedule.total_steps) == 300 == int(pre.eval.every)
    assert int(ft.schedule.total_steps) == 40
    assert float(pre.optim.lr) == float(ft.optim.lr) == 2e-4  # a plain key reaches both
    _, ft = demo.configs(cfg, ["finetune.optim.lr=3e-5", "optim.lr=2e-4"], tmp_path)
    assert float(ft.optim.lr) == 3e-5  # the stage's own override wins
    with pytest.raises(ConfigError, match="name a key after 'finetune.'"):
        demo.configs(cfg, ["finetune=3"], tmp_path)
    with pytest.raises(ConfigError, match="optim.lrr"):
        demo.configs(cfg, ["finetune.optim.lrr=3"], tmp_path)
    with pytest.raises(ConfigError):  # refused before anything is written
        demo.run(cfg, ["finetune=3"], tmp_path / "w", say=lambda _: None)
    assert not (tmp_path / "w").exists()


_CACHE_PROBE = """
import sys
from pathlib import Path
import jax, jax.numpy as jnp
from bevbert_jax import demo
got = demo.compilation_cache(Path(sys.argv[1]))
print("cache", got)
if got is not None:
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)  # cache even this one
jax.jit(lambda x: jnp.tanh(x @ x.T).sum())(jnp.ones((8, 8))).block_until_ready()
"""


def _probe(workdir, **env):
    import os
    import subprocess

    e = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    e.update(env)
    r = subprocess.run(
        [sys.executable, "-c", _CACHE_PROBE, str(workdir)],
        env=e,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    return r.stdout


@pytest.mark.slow  # 17 s on 2 cores: out of the default suite for CI's 10 minutes
def test_the_demo_caches_its_compilations_in_the_workdir_unless_a_cache_is_set(tmp_path):
    w = tmp_path / "w"
    assert f"cache {w / 'jax_cache'}" in _probe(w)
    entries = sorted(p.name for p in (w / "jax_cache").iterdir())
    assert entries  # the jitted function's executable was written there
    _probe(w)  # the same function again: loaded, nothing new written
    assert sorted(p.name for p in (w / "jax_cache").iterdir()) == entries
    mine = tmp_path / "mine"
    out = _probe(tmp_path / "w2", JAX_COMPILATION_CACHE_DIR=str(mine))
    assert "cache None" in out and not (tmp_path / "w2").exists()  # the user's cache is kept
