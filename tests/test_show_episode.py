"""``show-episode`` and :func:`bevbert_jax.navigate.plot.draw_episode`: a hand-made episode log
(an R2R expert path of the tiny synthetic world with one detour) is drawn over its floor plan,
and every mistake a user can make is one line on stderr; a real Matterport graph (no floor
plan) where ../shared/data is present."""

from __future__ import annotations

import json

import numpy as np
import pytest

from bevbert_jax import main as cli
from bevbert_jax import testing
from bevbert_jax.cli import show_episode
from bevbert_jax.config import load as config_lib
from bevbert_jax.errors import DataError
from bevbert_jax.navigate import plot
from bevbert_jax.world import scenes

WORLD_FLAGS = [f"--config.{o}" for o in testing.TINY_WORLD]


def episode_log(graph: scenes.NavGraph, rec: dict, k: int = 0) -> dict:
    """The log of a walk along ``rec``'s expert path with a detour: at the second viewpoint
    the agent steps to a neighbour off the path and back. The map is what it would have seen:
    the walked viewpoints visited, their other neighbours ghosts."""
    path = rec["path"]
    detour = next(v for v in graph.neighbors(path[1]) if v not in path)
    walk = [path[0], path[1], detour, path[1], *path[2:]]
    visited = list(dict.fromkeys(walk))
    ghosts = sorted({n for v in visited for n in graph.neighbors(v)} - set(visited))
    seen = set(visited) | set(ghosts)
    return dict(
        instr_id=f"{rec['path_id']}_{k}",
        scan=rec["scan"],
        instruction=rec["instructions"][k],
        trajectory=[[v, 0.0, 0.0] for v in walk],
        decisions=walk[:-1],
        stop_reason="stop",
        pred_obj_id=None,
        nodes=[
            {"vp": v, "position": graph.position(v).tolist(), "kind": kind}
            for vs, kind in ((visited, "visited"), (ghosts, "ghost"))
            for v in vs
        ],
        edges=[
            [a, b]
            for a in visited
            for b in graph.neighbors(a)
            if b in seen and (b not in visited or a < b)
        ],
        expert_path=path,
        stop_probs={v: 0.25 for v in visited},
    )


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """(data root, config, graph, R2R records, episodes.jsonl) of a tiny synthetic world."""
    from bevbert_jax import synthetic

    base = tmp_path_factory.mktemp("show_episode")
    root = base / "world"
    cfg = config_lib.load_config("tiny", [*testing.TINY_WORLD, f"data.root={root}"])
    synthetic.make_world(cfg, root, progress=False, log=None)
    recs = json.loads((root / "R2R" / "R2R_train.json").read_text())
    graph = scenes.load_graph(root / "connectivity", recs[0]["scan"])
    logs = [episode_log(graph, recs[0], 0), episode_log(graph, recs[0], 1)]
    eps = base / "episodes.jsonl"
    eps.write_text("".join(json.dumps(e) + "\n" for e in logs))
    return root, cfg, graph, recs, eps


def args(world, *extra, out=None) -> list[str]:
    root, _, _, _, eps = world
    argv = ["show-episode", "--episodes", str(eps), "--config", "tiny", *WORLD_FLAGS]
    argv += [f"--config.data.root={root}", *extra]
    return argv + (["--out", str(out)] if out else [])


def read_image(path) -> np.ndarray:
    import matplotlib.pyplot as plt

    return plt.imread(path)


def assert_drawn(path, dpi: int) -> None:
    img = read_image(path)
    w, h = (round(s * dpi) for s in plot.FIGSIZE)
    assert img.shape[:2] == (h, w)
    assert img[..., :3].std() > 0.05  # not a blank page
    assert not path.with_name(path.name + ".tmp").exists()


def test_draw_episode_with_the_floor_plan(world, tmp_path):
    root, _, graph, _, eps = world
    ep = show_episode.load_episode(eps, index=0)
    house = plot.find_house(root, ep["scan"], graph)
    assert house is not None and list(house.vp_ids) == graph.ids
    out = plot.draw_episode(ep, graph, tmp_path / "sub" / "ep.png", house=house, dpi=40)
    assert out == tmp_path / "sub" / "ep.png"
    assert_drawn(out, 40)
    # the floor plan is the room colours: many more distinct colours than on a bare graph
    bare = plot.draw_episode(ep, graph, tmp_path / "bare.png", dpi=40)
    assert len(np.unique(read_image(out)[..., :3].reshape(-1, 3), axis=0)) > len(
        np.unique(read_image(bare)[..., :3].reshape(-1, 3), axis=0)
    )


def test_the_house_is_rebuilt_when_the_floor_plan_file_is_gone(world, tmp_path):
    root, _, graph, _, _ = world
    import shutil

    copy = tmp_path / "w"
    copy.mkdir()
    shutil.copy(root / "world.json", copy / "world.json")  # the config, without floorplans/
    house = plot.find_house(copy, graph.scan, graph)
    assert house is not None and list(house.vp_ids) == graph.ids
    assert plot.find_house(tmp_path / "nothing", graph.scan, graph) is None


def test_outcome_is_the_stops_distance_to_the_goal(world):
    _, _, graph, recs, eps = world
    ep = show_episode.load_episode(eps, index=0)
    o = plot.outcome(ep, graph)
    path = recs[0]["path"]
    detour = ep["trajectory"][2][0]
    assert o["distance"] == 0.0 and o["success"]
    assert o["moves"] == len(path) + 1  # two detour moves on top of the path's len - 1
    hop = float(np.linalg.norm(graph.position(path[1]) - graph.position(detour)))
    assert o["length"] == pytest.approx(graph.path_length(path) + 2 * hop)
    short = dict(ep, trajectory=ep["trajectory"][:1])  # stopping at the start
    o = plot.outcome(short, graph)
    assert o["distance"] == pytest.approx(graph.distance(path[0], path[-1]))
    assert o["success"] == (o["distance"] < 3.0)
    assert plot.outcome(dict(ep, expert_path=[]), graph)["distance"] is None


def test_the_command_draws_by_instr_id_and_by_index(world, tmp_path, capsys):
    root, _, _, recs, _ = world
    out = tmp_path / "a.png"
    assert cli.main(args(world, "--instr-id", f"{recs[0]['path_id']}_1", out=out)) == 0
    assert f"wrote {out}" in capsys.readouterr().out
    assert_drawn(out, 120)
    out = tmp_path / "b.png"
    assert cli.main(args(world, "--index", "0", "--dpi", "30", out=out)) == 0
    assert_drawn(out, 30)


def test_the_default_out_is_named_for_the_episode(world, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert cli.main(args(world, "--index", "1", "--dpi", "20")) == 0
    _, _, _, recs, _ = world
    assert (tmp_path / f"episode_{recs[0]['path_id']}_1.png").is_file()


def fails(capsys, argv, *needles) -> str:
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    for n in needles:
        assert n in lines[0], (n, lines[0])
    return lines[0]


def test_a_missing_episode_log(world, tmp_path, capsys):
    argv = args(world, "--index", "0", out=tmp_path / "x.png")
    argv[argv.index("--episodes") + 1] = str(tmp_path / "nope.jsonl")
    fails(capsys, argv, "--episodes", "nope.jsonl", "does not exist")
    argv = [a for a in argv if a not in ("--episodes", str(tmp_path / "nope.jsonl"))]
    fails(capsys, argv, "--episodes FILE")
    assert not (tmp_path / "x.png").exists()


def test_a_malformed_line_is_named(world, tmp_path, capsys):
    _, _, _, _, eps = world
    bad = tmp_path / "bad.jsonl"
    bad.write_text(eps.read_text() + "\n" + '{"instr_id": "9_0", "scan": \n')
    argv = args(world, "--index", "0", out=tmp_path / "x.png")
    argv[argv.index("--episodes") + 1] = str(bad)
    fails(capsys, argv, f"{bad}:4:", "not valid JSON")
    bad.write_text(json.dumps([{"instr_id": "0_0"}]) + "\n")
    fails(capsys, argv, f"{bad}:1:", "a list")
    bad.write_text(json.dumps({"instr_id": "0_0", "scan": "syn0000"}) + "\n")
    fails(capsys, argv, f"{bad}:1:", "lacks trajectory")
    bad.write_text(json.dumps({"instr_id": "0_0", "scan": "syn0000", "trajectory": [[3]]}) + "\n")
    fails(capsys, argv, f"{bad}:1:", "trajectory entry 0")


def test_an_unknown_instr_id_lists_close_ones(world, tmp_path, capsys):
    _, _, _, recs, _ = world
    pid = recs[0]["path_id"]
    line = fails(
        capsys,
        args(world, "--instr-id", f"{pid}_7", out=tmp_path / "x.png"),
        f"--instr-id {pid}_7",
        "2 episodes",
        f"{pid}_0, {pid}_1",
    )
    assert "close ids" in line
    line = fails(capsys, args(world, "--instr-id", "zzz", out=tmp_path / "x.png"), "first ids")
    fails(capsys, args(world, "--index", "2", out=tmp_path / "x.png"), "--index 2", "(0..1)")


def test_a_viewpoint_not_in_the_graph(world, tmp_path, capsys):
    _, _, graph, _, eps = world
    ep = show_episode.load_episode(eps, index=0)
    ep["trajectory"][2][0] = "not-a-viewpoint"
    bad = tmp_path / "bad.jsonl"
    bad.write_text(json.dumps(ep) + "\n")
    argv = args(world, "--index", "0", out=tmp_path / "x.png")
    argv[argv.index("--episodes") + 1] = str(bad)
    fails(capsys, argv, "trajectory step 2", "'not-a-viewpoint'", graph.scan)
    ep = show_episode.load_episode(eps, index=0)
    ep["trajectory"] = [ep["trajectory"][0], ep["trajectory"][-1]]  # a jump, not an edge
    bad.write_text(json.dumps(ep) + "\n")
    fails(capsys, argv, "trajectory step 1", "not an edge")
    ep["scan"] = "syn9999"
    bad.write_text(json.dumps(ep) + "\n")
    fails(capsys, argv, "unknown scan 'syn9999'")
    assert not (tmp_path / "x.png").exists()


def test_a_bad_out_or_data_root(world, tmp_path, capsys):
    fails(capsys, args(world, "--index", "0", out=tmp_path / "x.txt"), "--out", ".txt")
    argv = args(world, "--index", "0", f"--config.data.root={tmp_path / 'none'}")
    fails(capsys, argv + ["--out", str(tmp_path / "x.png")], "data root", "does not exist")


def test_load_episode_refuses_both_or_neither_selector(world):
    _, _, _, _, eps = world
    with pytest.raises(ValueError):
        show_episode.load_episode(eps)
    with pytest.raises(ValueError):
        show_episode.load_episode(eps, instr_id="0_0", index=0)
    with pytest.raises(DataError, match="holds no episodes"):
        empty = eps.with_name("empty.jsonl")
        empty.write_text("\n")
        show_episode.load_episode(empty, index=0)


# ---- real data ------------------------------------------------------------------------------


def test_a_matterport_episode_without_a_floor_plan(tmp_path, capsys):
    from conftest import shared_path

    conn = shared_path("matterport", "connectivity")
    rec = json.loads(shared_path("R2R", "R2R_val_seen.json").read_text())[0]
    graph = scenes.load_graph(conn, rec["scan"])
    eps = tmp_path / "episodes.jsonl"
    eps.write_text(json.dumps(episode_log(graph, rec)) + "\n")
    out = tmp_path / "mp.png"
    argv = [
        "show-episode",
        "--episodes",
        str(eps),
        "--index",
        "0",
        "--config",
        "tiny",
        f"--config.data.root={tmp_path / 'no-world'}",
        f"--config.data.connectivity_dir={conn}",
        "--dpi",
        "40",
        "--out",
        str(out),
    ]
    assert cli.main(argv) == 0, capsys.readouterr().err
    assert plot.find_house(tmp_path / "no-world", rec["scan"], graph) is None
    assert_drawn(out, 40)


def _ep(instr_id):
    return {"instr_id": instr_id}


@pytest.mark.parametrize(
    "wins, n, want",
    [
        # paths 1..6; path 1 has three instructions, whose repeats come last
        ({"1_0", "3_0", "5_0"}, 4, ["1_0", "3_0", "2_0", "4_0"]),
        ({"2_0"}, 4, ["2_0", "1_0", "3_0", "4_0"]),  # one success: three failures
        ({"1_0", "2_0", "3_0", "4_0", "5_0"}, 4, ["1_0", "2_0", "3_0", "6_0"]),  # one failure
        ({"1_0", "3_0", "5_0"}, 3, ["1_0", "3_0", "2_0"]),  # odd: the extra one a success
        (set(), 2, ["1_0", "2_0"]),
    ],
)
def test_demo_picture_shows_successes_and_failures_of_different_paths(wins, n, want):
    from bevbert_jax import demo

    logs = [_ep(i) for i in ("1_0", "1_1", "2_0", "1_2", "3_0", "4_0", "5_0", "6_0")]
    got = demo.shown_episodes(logs, n, lambda ep: ep["instr_id"] in wins)
    assert [ep["instr_id"] for ep in got] == want


def test_demo_picture_fills_up_with_repeated_paths():
    from bevbert_jax import demo

    logs = [_ep(i) for i in ("7_0", "7_1", "7_2", "8_0")]
    got = demo.shown_episodes(logs, 4, lambda ep: ep["instr_id"] == "8_0")
    assert [ep["instr_id"] for ep in got] == ["8_0", "7_0", "7_1", "7_2"]
