"""Every user error is one line on stderr and exit 2, never a traceback (issue 10).

Each test runs a bad input a user would type through ``bevbert_jax.main.main`` (or a
subprocess, where the shell matters) and checks the exit code, that stderr is a single line
naming the flag / key / path, and that no traceback leaked. A tiny synthetic world and its maps
are made once per module.
"""

import errno
import json
import subprocess
import sys
import types
from pathlib import Path

import pytest

from bevbert_jax import main as cli
from bevbert_jax.config import load as config_lib
from bevbert_jax.errors import ConfigError

REPO = Path(__file__).resolve().parents[1]
TINY = [
    "world.train_houses=2",
    "world.val_seen_houses=1",
    "world.val_unseen_houses=1",
    "world.rooms_min=3",
    "world.rooms_max=5",
    "world.paths_per_house=6",
    "world.val_paths_per_house=3",
    "world.reverie_paths_per_house=3",
    "world.reverie_val_paths_per_house=2",
    "world.instructions_per_path=2",
    "world.val_instructions_per_path=2",
    "model.grid_feat_dim=16",
    "model.view_feat_dim=8",
]
TINY_FLAGS = [f"--config.{o}" for o in TINY]
# a folder nobody may create files in, even root (sysfs)
UNWRITABLE = Path("/sys")


def one_line_error(capsys, *needles) -> str:
    """The single stderr line of a failed command; asserts it holds every needle."""
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    for n in needles:
        assert n in lines[0], (n, lines[0])
    return lines[0]


def fails(capsys, argv, *needles) -> str:
    assert cli.main(argv) == 2
    return one_line_error(capsys, *needles)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """(world root, maps folder with train / val_seen / val_unseen) of a tiny synthetic world."""
    from bevbert_jax import synthetic
    from bevbert_jax.maps import build

    base = tmp_path_factory.mktemp("errors")
    root = base / "world"
    cfg = config_lib.load_config("synthetic", TINY)
    synthetic.make_world(cfg, root, progress=False, log=None)
    cfg = config_lib.load_config("synthetic", [*TINY, f"data.root={root}"])
    maps = base / "maps"
    for split in ("train", "val_seen", "val_unseen"):
        build.build_maps(cfg, maps / split, split=split, progress=False)
    return root, maps


def expert_predictions(root: Path, split: str = "val_seen") -> list[dict]:
    """A predictions file that walks every R2R instruction's expert path."""
    recs = json.loads((root / "R2R" / f"R2R_{split}.json").read_text())
    return [
        {"instr_id": f"{r['path_id']}_{k}", "trajectory": [[v, 0.0, 0.0] for v in r["path"]]}
        for r in recs
        for k in range(len(r["instructions"]))
    ]


# ---- the general mechanism ----------------------------------------------------------------------
def test_argparse_errors_are_one_line(capsys):
    fails(capsys, ["nosuch"], "invalid choice", "--help")
    fails(capsys, ["pretrain"], "required: --workdir", "bevbert-jax pretrain --help")
    fails(capsys, ["config", "--config", "tiny", "--bogus"], "unrecognized arguments: --bogus")


@pytest.mark.parametrize(
    "argv,needle",
    [
        (["model-info", "--config", "tiny", "--batch-size", "0"], "--batch-size"),
        (["model-info", "--config", "tiny", "--batch-size", "-3"], "--batch-size"),
        (["show-world", "--world", "w", "--scan", "s", "--dpi", "0"], "--dpi"),
        (["show-world", "--world", "w", "--scan", "s", "--dpi", "x"], "--dpi"),
        (["make-world", "--workers", "0"], "--workers"),  # was silently 1
        (["build-maps", "--config", "synthetic", "--shard-size", "0"], "--shard-size"),  # was 512
        (["show-world", "--world", "w", "--scan", "s", "--path-id", "-1"], "--path-id"),
    ],
)
def test_numbers_out_of_range_are_refused_by_the_parser(argv, needle, capsys):
    line = fails(capsys, argv, needle)
    assert "expected a positive integer" in line or "expected an integer >= 0" in line


def _fake_command(monkeypatch, exc):
    mod = types.ModuleType("_fake_cmd")
    mod.add_arguments = lambda p: None

    def run(args):
        raise exc

    mod.run = run
    monkeypatch.setitem(sys.modules, "_fake_cmd", mod)
    monkeypatch.setitem(cli.COMMANDS, "fake", ("_fake_cmd", "raises"))


@pytest.mark.parametrize(
    "code,text",
    [
        (errno.EACCES, "Permission denied"),
        (errno.EROFS, "Read-only file system"),
        (errno.ENOSPC, "No space left on device"),
        (errno.ENOENT, "No such file or directory"),
    ],
)
def test_an_os_error_on_a_path_is_one_line(monkeypatch, capsys, code, text):
    _fake_command(monkeypatch, OSError(code, text, "/data/out/x.json"))
    fails(capsys, ["fake"], "bevbert-jax fake: error:", "/data/out/x.json", text)


def test_unexpected_errors_keep_their_traceback(monkeypatch):
    _fake_command(monkeypatch, RuntimeError("a bug"))
    with pytest.raises(RuntimeError, match="a bug"):
        cli.main(["fake"])
    _fake_command(monkeypatch, OSError(errno.EBADF, "Bad file descriptor", "x"))  # a bug too
    with pytest.raises(OSError, match="Bad file descriptor"):
        cli.main(["fake"])
    _fake_command(monkeypatch, OSError(errno.EACCES, "Permission denied", "x"))
    monkeypatch.setenv("BEVBERT_JAX_TRACEBACK", "1")
    with pytest.raises(PermissionError):
        cli.main(["fake"])


def test_a_closed_pipe_stops_quietly():
    """``bevbert-jax config ... | head``: the reader goes away before the JSON is written."""
    p = subprocess.Popen(
        [sys.executable, "-m", "bevbert_jax.main", "config", "--config", "tiny"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        cwd=REPO,
    )
    p.stdout.close()
    err = p.stderr.read().decode()
    p.wait(timeout=60)
    p.stderr.close()
    assert "Traceback" not in err and "BrokenPipe" not in err, err
    assert err == "" and p.returncode == 1


# ---- output paths -------------------------------------------------------------------------------
def _out_cases(tmp_path, world):
    root, maps = world
    return {
        "make-world": ["make-world", *TINY_FLAGS, "--no-progress", "--world"],
        "build-maps": [
            "build-maps",
            "--config",
            "synthetic",
            *TINY_FLAGS,
            f"--config.data.root={root}",
            "--no-progress",
            "--maps",
        ],
        "show-map": ["show-map", "--maps", str(maps / "train"), "--out"],
        "show-world": ["show-world", "--world", str(root), "--scan", "syn0000", "--out"],
        "config": ["config", "--config", "tiny", "--workdir"],
    }


@pytest.mark.parametrize(
    "command", ["make-world", "build-maps", "show-map", "show-world", "config"]
)
def test_unwritable_outputs_are_one_line(command, world, tmp_path, capsys, monkeypatch):
    if not UNWRITABLE.is_dir():
        pytest.skip("no /sys here")
    argv = _out_cases(tmp_path, world)[command]
    flag = argv[-1]
    name = "x.png" if command.startswith("show") else "x"
    fails(capsys, [*argv, str(UNWRITABLE / name)], flag, str(UNWRITABLE), "cannot write")
    fails(capsys, [*argv, f"/proc/bevbert-test/{name}"], flag, "/proc", "cannot write")
    afile = tmp_path / "afile"
    afile.write_text("not a folder")
    fails(capsys, [*argv, str(afile / name)], flag, "is a file, not a folder")
    # a read-only file system, as the probe sees it
    import tempfile

    def read_only(*a, **k):
        raise OSError(errno.EROFS, "Read-only file system")

    monkeypatch.setattr(tempfile, "mkstemp", read_only)
    fails(capsys, [*argv, str(tmp_path / "ro" / name)], flag, "Read-only file system")
    assert not (tmp_path / "ro").exists()


def test_an_output_folder_that_is_a_file(world, tmp_path, capsys):
    root, maps = world
    afile = tmp_path / "afile"
    afile.write_text("x")
    fails(capsys, ["make-world", "--world", str(afile)], "--world", "is a file, not a folder")
    fails(
        capsys,
        ["build-maps", "--config", "synthetic", f"--config.data.root={root}", "--maps", str(afile)],
        "is a file, not a folder",
    )
    fails(
        capsys,
        ["show-map", "--maps", str(maps / "train"), "--out", str(tmp_path)],
        "--out",
        "is a folder; give a file name",
    )


def test_an_output_file_that_is_a_pipe_or_device_is_refused(world, tmp_path, capsys):
    """Writing --out goes through a temp file renamed over it: over a device (/dev/full, as
    root) that would replace the device node. A FIFO stands in for it here."""
    import os

    root, maps = world
    fifo = tmp_path / "fifo.png"
    os.mkfifo(fifo)
    fails(
        capsys,
        ["show-map", "--maps", str(maps / "train"), "--out", str(fifo)],
        "--out",
        "not a regular file",
    )
    preds = tmp_path / "p.json"
    preds.write_text("[]")
    fails(
        capsys,
        [
            "evaluate",
            "--predictions",
            str(preds),
            "--split",
            "val_seen",
            f"--config.data.root={root}",
            "--out",
            str(fifo),
        ],
        "not a regular file",
    )
    assert fifo.is_fifo()


# ---- images -------------------------------------------------------------------------------------
MAGIC = {
    ".png": b"\x89PNG",
    ".jpg": b"\xff\xd8\xff",
    ".jpeg": b"\xff\xd8\xff",
    ".pdf": b"%PDF",
    ".svg": b"<?xml",
}


@pytest.mark.parametrize("suffix", [".jpg", ".pdf", ".svg"])
def test_images_are_written_in_the_format_their_suffix_names(world, tmp_path, capsys, suffix):
    pytest.importorskip("PIL") if suffix == ".jpg" else None
    root, maps = world
    house, sample = tmp_path / f"house{suffix}", tmp_path / f"map{suffix}"
    assert (
        cli.main(["show-world", "--world", str(root), "--scan", "syn0000", "--out", str(house)])
        == 0
    )
    assert cli.main(["show-map", "--maps", str(maps / "train"), "--out", str(sample)]) == 0
    for f in (house, sample):
        assert f.read_bytes().startswith(MAGIC[suffix]), f
    assert not list(tmp_path.glob("*.tmp*")) and not list(tmp_path.glob(".*"))


def test_unknown_image_suffixes_are_refused(world, tmp_path, capsys, monkeypatch):
    root, maps = world
    fails(
        capsys,
        ["show-map", "--maps", str(maps / "train"), "--out", str(tmp_path / "m.gif")],
        "--out",
        "'.gif'",
        ".png, .pdf, .svg",
    )
    fails(
        capsys,
        ["show-world", "--world", str(root), "--scan", "syn0000", "--out", str(tmp_path / "house")],
        "no suffix",
    )
    monkeypatch.setitem(sys.modules, "PIL", None)  # Pillow not installed
    fails(
        capsys,
        ["show-map", "--maps", str(maps / "train"), "--out", str(tmp_path / "m.jpg")],
        "JPEG needs Pillow",
        ".png, .pdf, .svg",
    )
    assert not list(tmp_path.iterdir())


# ---- show-map and show-world inputs -------------------------------------------------------------
def test_show_map_on_the_folder_build_maps_made_lists_its_splits(world, capsys, tmp_path):
    _, maps = world
    fails(
        capsys,
        ["show-map", "--maps", str(maps)],
        "holds the splits train, val_seen, val_unseen",
        "--split train",
    )
    fails(
        capsys,
        ["show-map", "--maps", str(maps), "--split", "test"],
        "no split 'test'",
        "train, val_seen, val_unseen",
    )
    fails(capsys, ["show-map", "--maps", str(maps / "train"), "--split", "test"], "names another")
    fails(capsys, ["show-map", "--maps", str(tmp_path / "nope")], "does not exist", "build-maps")
    (tmp_path / "empty").mkdir()
    fails(capsys, ["show-map", "--maps", str(tmp_path / "empty")], "not a maps folder")
    out = tmp_path / "m.png"
    assert (
        cli.main(["show-map", "--maps", str(maps), "--split", "val_seen", "--out", str(out)]) == 0
    )
    assert out.read_bytes().startswith(MAGIC[".png"])


def test_show_world_without_a_world(tmp_path, capsys):
    fails(
        capsys,
        [
            "show-world",
            "--world",
            str(tmp_path / "nowhere"),
            "--scan",
            "syn0000",
            "--out",
            str(tmp_path / "h.png"),
        ],
        "does not exist",
        "make-world",
    )


def test_candidates_beyond_the_window_are_drawn_there_not_on_its_edge(tmp_path, monkeypatch):
    """A 3x3 window of 0.5 m cells: every candidate 1.4 m away lies outside it. The plot puts
    such a node where it is (outside the image) and says so in the title."""
    import matplotlib
    import numpy as np

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    from bevbert_jax import synthetic
    from bevbert_jax.maps import build, dataset, plot

    base = tmp_path
    cfg = config_lib.load_config(
        "synthetic",
        [
            *TINY,
            "maps.map_scale=3",
            "world.train_houses=1",
            "world.val_seen_houses=0",
            "world.val_unseen_houses=0",
        ],
    )
    synthetic.make_world(cfg, base / "w", progress=False, log=None)
    cfg = config_lib.load_config("synthetic", [*TINY, "maps.map_scale=3", f"data.root={base}/w"])
    build.build_maps(cfg, base / "m", split="train", progress=False)
    ds = dataset.open_maps(base / "m")
    S, cell = int(ds.sizes["S"]), float(ds.manifest["maps"]["cell_size"])
    found = None
    for i in range(len(ds)):
        x, meta = ds[i], ds.meta(i)
        cur = int(np.flatnonzero(x["node_step_ids"] == x["node_step_ids"].max())[0])
        clipped = plot.clipped_candidates(
            x["node_cell"], meta["node_positions"], cur, meta["heading"], S, cell
        )
        for s, (r, q) in clipped.items():  # the model sees it clamped into the edge cell
            er, eq = divmod(int(x["node_cell"][s]), S)
            assert er == int(np.clip(np.floor(r + 0.5), 0, S - 1))
            assert eq == int(np.clip(np.floor(q + 0.5), 0, S - 1))
            assert not (0 <= round(r) < S and 0 <= round(q) < S)
        if clipped and found is None:
            found = (i, clipped)
    assert found is not None, "no sample with a candidate beyond a 3x3 window"
    index, clipped = found
    figs = []
    real_savefig = Figure.savefig
    monkeypatch.setattr(
        Figure, "savefig", lambda self, *a, **k: (figs.append(self), real_savefig(self, *a, **k))
    )
    plot.render(ds, index, tmp_path / "m.png")
    ax0 = figs[0].axes[0]
    assert "beyond the window" in ax0.get_title()
    ((r, q),) = [clipped[s] for s in sorted(clipped)][:1]
    x0, x1 = sorted(ax0.get_xlim())
    y0, y1 = sorted(ax0.get_ylim())
    assert x0 <= q <= x1 and y0 <= r <= y1  # the node is inside the drawn area...
    assert not (-0.5 <= r <= S - 0.5 and -0.5 <= q <= S - 0.5)  # ...and outside the map


# ---- configs ------------------------------------------------------------------------------------
def test_an_unknown_key_suggests_the_nearest_and_does_not_list_all(capsys):
    line = fails(
        capsys,
        ["config", "--config", "tiny", "--config.maps.kapa=3"],
        "'maps.kapa'",
        "did you mean maps.kappa",
        "kappa, map_scale, cell_size, variant",
    )
    assert len(line) < 600 and "world.viewpoint_spacing" not in line
    fails(capsys, ["config", "--config", "tiny", "--config.mapz.kappa=3"], "'mapz'", "maps.kappa")
    fails(
        capsys,
        ["config", "--config", "tiny", "--config.kappa=3"],
        "maps.kappa",
        "only after the config file",
    )
    line = fails(
        capsys, ["config", "--config", "tiny:kapa=3"], "'kapa'", "kappa", "kappa=maps.kappa"
    )
    assert len(line) < 600


def test_override_mistakes_are_one_line(capsys):
    fails(
        capsys,
        ["config", "--config", "tiny", "--config.maps.kappa.x=1"],
        "'maps.kappa' is a value, not a group",
        "--config.maps.kappa=VALUE",
    )
    line = fails(
        capsys,
        ["config", "--config", "tiny", "--config.tasks.ratios=a,b"],
        "--config.tasks.ratios",
        "(or 5,5,1)",
    )
    assert "python" not in line.lower()


def test_a_list_of_names_can_be_given_with_commas():
    c = config_lib.load_config("tiny", ["tasks.names=hsap,mlm", "tasks.ratios=1,1"])
    assert c.tasks.names == ("hsap", "mlm") and c.tasks.ratios == (1, 1)
    c = config_lib.load_config("tiny", ["tasks.names=('hsap', 'mlm')", "tasks.ratios=(1, 1)"])
    assert c.tasks.names == ("hsap", "mlm")


def test_close_keys():
    keys = ["maps.kappa", "maps.map_scale", "optim.lr", "model.hidden_size"]
    assert config_lib.close_keys("maps.kapa", keys)[0] == "maps.kappa"
    assert config_lib.close_keys("lr", keys) == ["optim.lr"]
    assert config_lib.close_keys("hiden_size", keys) == ["model.hidden_size"]
    assert config_lib.close_keys("zzz", keys) == []


def test_a_user_config_without_groups_is_one_line(tmp_path, capsys):
    bare = tmp_path / "bare.py"
    bare.write_text(
        "import ml_collections\n\ndef get_config(arg=None):\n"
        "    c = ml_collections.ConfigDict()\n    c.batch_size = 2\n    return c\n"
    )
    fails(
        capsys, ["config", "--config", str(bare)], "no groups", "'data'", "'model'", "base_config()"
    )
    nodata = tmp_path / "nodata.py"
    nodata.write_text(
        "from bevbert_jax.config import overlays as common\n\ndef get_config(arg=None):\n"
        "    c = common.base_config()\n    del c['data']\n    return c\n"
    )
    for cmd in (["config"], ["model-info", "--no-flops"], ["make-world"]):
        fails(capsys, [*cmd, "--config", str(nodata)], "no 'data' group")


def test_model_vocab_size_zero_is_one_line(capsys):
    fails(
        capsys,
        ["model-info", "--config", "tiny", "--config.model.vocab_size=0", "--no-flops"],
        "model.vocab_size=0 must be >= 1",
    )


def test_kappa_beyond_max_kappa_nodes_is_refused(capsys):
    fails(
        capsys,
        ["config", "--config", "synthetic", "--config.maps.kappa=100"],
        "maps.kappa=100",
        "maps.max_kappa_nodes=6",
        "raise maps.max_kappa_nodes to 8",
        "lower maps.kappa to 5",
    )
    with pytest.raises(ConfigError, match="max_kappa_nodes=3"):
        config_lib.load_config("tiny", ["maps.kappa=3"])  # 4 nodes on a 4-step walk
    assert config_lib.load_config("tiny", ["maps.kappa=2"]).maps.kappa == 2
    # a walk shorter than kappa never reaches more nodes than it has
    assert config_lib.load_config("tiny", ["maps.kappa=9", "maps.max_steps=3"]).maps.kappa == 9


# ---- evaluate -----------------------------------------------------------------------------------
def test_evaluate_says_which_files_the_defaults_picked(world, tmp_path, capsys):
    root, _ = world
    preds = tmp_path / "p.json"
    preds.write_text(json.dumps(expert_predictions(root)))
    assert (
        cli.main(
            [
                "evaluate",
                "--predictions",
                str(preds),
                "--split",
                "val_seen",
                f"--config.data.root={root}",
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    assert f"using references: {root}/R2R/R2R_val_seen.json (--split val_seen" in out
    assert "a synthetic world" in out and "--annotations FILE" in out
    assert f"using connectivity: {root}/connectivity" in out
    assert "SR      100.00 %" in out
    # explicit flags: nothing to announce
    assert (
        cli.main(
            [
                "evaluate",
                "--predictions",
                str(preds),
                "--annotations",
                str(root / "R2R" / "R2R_val_seen.json"),
                "--connectivity",
                str(root / "connectivity"),
                f"--config.data.root={root}",
            ]
        )
        == 0
    )
    assert "using" not in capsys.readouterr().out
    # REVERIE: the BBoxes default is named (before the scoring fails on R2R ids)
    assert (
        cli.main(
            [
                "evaluate",
                "--predictions",
                str(preds),
                "--dataset",
                "reverie",
                "--split",
                "val_seen",
                f"--config.data.root={root}",
            ]
        )
        == 2
    )
    cap = capsys.readouterr()
    assert f"using bboxes: {root}/REVERIE/BBoxes.json" in cap.out
    assert "--lenient" in cap.err and "lenient=True" not in cap.err


def test_evaluate_without_a_data_root_says_how_to_get_one(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    preds = tmp_path / "p.json"
    preds.write_text("[]")
    for argv in (
        ["evaluate", "--predictions", str(preds), "--split", "val_seen"],
        ["build-maps", "--config", "synthetic"],
    ):
        fails(
            capsys,
            argv,
            "data root workdirs/world",
            str(tmp_path),
            "--config.data.root=DIR",
            "make-world",
        )


def test_evaluate_input_files_by_flag(world, tmp_path, capsys):
    root, _ = world
    preds = tmp_path / "p.json"
    preds.write_text("[]")
    r = f"--config.data.root={root}"
    fails(
        capsys,
        ["evaluate", "--predictions", str(tmp_path), "--split", "val_seen", r],
        "--predictions",
        "is a folder",
    )
    fails(
        capsys,
        ["evaluate", "--predictions", str(tmp_path / "no.json"), "--split", "val_seen", r],
        "--predictions",
        "does not exist",
    )
    line = fails(
        capsys,
        ["evaluate", "--predictions", str(preds), "--annotations", str(tmp_path / "no.json"), r],
        "--annotations",
        "does not exist",
    )
    assert "load_annotations" not in line and "split=" not in line
    fails(
        capsys,
        ["evaluate", "--predictions", str(preds), "--annotations", str(root), r],
        "--annotations",
        "is a folder",
    )
    fails(
        capsys,
        [
            "evaluate",
            "--predictions",
            str(preds),
            "--dataset",
            "reverie",
            "--split",
            "val_seen",
            "--bboxes",
            str(tmp_path / "b.json"),
            r,
        ],
        "--bboxes",
        "does not exist",
    )
    fails(
        capsys,
        ["evaluate", "--predictions", str(preds), "--split", "val_seen", r, "--out", str(tmp_path)],
        "--out",
        "is a folder",
        "scores.json",
    )
    fails(
        capsys,
        [
            "evaluate",
            "--predictions",
            str(preds),
            "--split",
            "val_seen",
            r,
            "--out",
            str(UNWRITABLE / "s.json"),
        ],
        "--out",
        "cannot write",
    )


def test_evaluate_long_id_lists_are_cut(world, tmp_path, capsys):
    """A submission of another split: thousands of ids, a message of a few lines."""
    root, _ = world
    preds = tmp_path / "p.json"
    preds.write_text(
        json.dumps(
            [{"instr_id": f"{9000 + k}_0", "trajectory": [["x", 0, 0]]} for k in range(3000)]
        )
    )
    r = f"--config.data.root={root}"
    assert cli.main(["evaluate", "--predictions", str(preds), "--split", "val_seen", r]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err) < 2000, len(err)
    assert "unknown instr_id (not in the references) [3000]" in err
    assert "9009_0; ... and 2990 more" in err and "9010_0" not in err
    assert (
        cli.main(
            [
                "evaluate",
                "--predictions",
                str(preds),
                "--split",
                "val_seen",
                r,
                "--lenient",
                "--out",
                str(tmp_path / "s.json"),
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    assert len(out) < 3000 and f"... and 2990 more (all in {tmp_path / 's.json'})" in out
    scores = json.loads((tmp_path / "s.json").read_text())
    assert len(scores["problems"]["unknown_id"]) == 3000


# ---- the repository -----------------------------------------------------------------------------
def test_files_the_readme_commands_write_are_ignored_by_git():
    if not (REPO / ".git").exists():
        pytest.skip("not a git checkout")
    names = [
        "house.png",
        "map.png",
        "map_40.png",
        "runs/ablations/config.json",
        "workdirs/world/world.json",
        "preds.json.scores.json",
    ]
    out = subprocess.run(
        ["git", "check-ignore", "--no-index", *names], cwd=REPO, capture_output=True, text=True
    )
    assert sorted(out.stdout.split()) == sorted(names), out
