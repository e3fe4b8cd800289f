"""The fault suite (issue 40): bad values of every input kind for every command, drawn by
hypothesis, and (slow) kill -9 at random points with the rerun equal to an uninterrupted run.

A bad input ends in one line on stderr, exit status 2, and nothing written; the figures of
what was tried and held are in docs/reliability.md.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest
from conftest import run_cli
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_data_safety import ONE, build_maps_args

from bevbert_jax.config import load as config_lib
from bevbert_jax.main import build_parser, main

FAST = settings(
    max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)


# arguments a command checks before its config (which one of two it needs)
EXTRA = {"show-episode": ["--episodes", "{dir}/e.jsonl"]}


def _commands_with_a_config() -> dict[str, list[str]]:
    """Every command that reads ``--config``, with its other required arguments (``{dir}``
    stands for a fresh folder the command must leave empty)."""
    sub = next(a for a in build_parser()._actions if a.__class__.__name__ == "_SubParsersAction")
    out = {}
    for name, parser in sub.choices.items():
        if not any("--config" in a.option_strings for a in parser._actions):
            continue
        args = []
        for a in parser._actions:
            if a.required and a.option_strings:
                args += [a.option_strings[0], "{dir}/" + a.dest]
        for g in parser._mutually_exclusive_groups:
            if g.required:  # one of them (evaluate: --predictions or --export)
                a = g._group_actions[0]
                args += [a.option_strings[0], "{dir}/" + a.dest]
        out[name] = args + EXTRA.get(name, [])
    return out


def _leaves(cfg, prefix: str = "") -> dict:
    out = {}
    for k, v in cfg.items():
        if hasattr(v, "items"):
            out[prefix + k] = None  # a group
            out.update(_leaves(v, f"{prefix}{k}."))
        else:
            out[prefix + k] = v
    return out


COMMANDS = _commands_with_a_config()
CFG = config_lib.load_config("synthetic", [])
KEYS = _leaves(CFG)
LEAVES = {k: v for k, v in KEYS.items() if isinstance(v, (bool, int, float))}
# text no int, float or bool field takes (hypothesis adds its own below)
NOT_A_NUMBER = ["abc", "1.5.2", "", "[", "{'a': 1}", "inf", "nan", "1e999", "0x", "--", "None!"]


def _one_line(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert "Traceback" not in err
    return err


def test_every_command_with_a_config_is_covered():
    assert {"pretrain", "finetune", "build-maps", "make-world", "demo", "evaluate"} <= set(COMMANDS)
    assert len(LEAVES) > 60  # the numeric and boolean fields the drawing below picks from


@FAST
@given(
    command=st.sampled_from(sorted(COMMANDS)),
    key=st.sampled_from(sorted(LEAVES)),
    value=st.one_of(
        st.sampled_from(NOT_A_NUMBER),
        st.text(alphabet="abcxyz([{,'\" ", min_size=1, max_size=8),
    ),
)
def test_an_ill_typed_override_is_one_line_and_writes_nothing(command, key, value, capsys):
    if isinstance(LEAVES[key], bool) and value.strip().lower() in ("true", "false", "yes", "no"):
        return  # a boolean's words are good values
    with tempfile.TemporaryDirectory() as d, contextlib.chdir(d):
        args = [a.format(dir=d) for a in COMMANDS[command]]
        code = main([command, "--config", "synthetic", *args, f"--config.{key}={value}"])
        assert code == 2
        err = _one_line(capsys)
        assert f"--config.{key}" in err
        assert os.listdir(d) == []


@FAST
@given(
    command=st.sampled_from(sorted(COMMANDS)),
    key=st.from_regex(r"[a-z]{3,9}(\.[a-z_]{3,9})?", fullmatch=True),
)
def test_an_unknown_key_is_one_line_and_writes_nothing(command, key, capsys):
    if key in KEYS or key.split(".")[0] in KEYS:
        return  # a real key, or a key in a real group (its own message, tested elsewhere)
    with tempfile.TemporaryDirectory() as d, contextlib.chdir(d):
        args = [a.format(dir=d) for a in COMMANDS[command]]
        assert main([command, "--config", "synthetic", *args, f"--config.{key}=1"]) == 2
        err = _one_line(capsys)
        assert "unknown config key" in err
        assert os.listdir(d) == []


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("faults") / "world"
    assert main(["make-world", "--world", str(root), "--no-progress", *_flags(ONE)]) == 0
    return root


@contextlib.contextmanager
def _cut(path: Path, fraction: float):
    """``path`` cut to ``fraction`` of its bytes inside the block, whole again after it."""
    whole = path.read_bytes()
    try:
        path.write_bytes(whole[: int(len(whole) * fraction)])
        yield
    finally:
        path.write_bytes(whole)


@FAST
@given(cut=st.floats(min_value=0.0, max_value=0.98))
def test_a_cut_annotation_file_is_one_line_naming_it(world, cut, capsys):
    with _cut(world / "R2R" / "R2R_train.json", cut), tempfile.TemporaryDirectory() as d:
        assert main(build_maps_args(world, Path(d) / "maps")) == 2
        err = _one_line(capsys)
        assert "R2R_train.json" in err
        assert not (Path(d) / "maps" / "train" / "manifest.json").exists()


@pytest.fixture(scope="module")
def maps(world):
    out = world.parent / "maps"
    assert main(build_maps_args(world, out)) == 0
    return out


@FAST
@given(cut=st.floats(min_value=0.0, max_value=0.98))
def test_a_cut_maps_manifest_is_refused_by_every_reader(maps, cut, capsys):
    with _cut(maps / "train" / "manifest.json", cut), tempfile.TemporaryDirectory() as d:
        png = Path(d) / "m.png"
        show = ["show-map", "--maps", str(maps), "--split", "train", "--out", str(png)]
        capsys.readouterr()
        assert main(show) == 2
        err = _one_line(capsys)
        assert "manifest.json" in err and not png.exists()
        assert main(["verify", str(maps)]) != 0
        assert "Traceback" not in capsys.readouterr().err


# ---- kill -9 at a random point: the rerun equals an uninterrupted run -----------------------
def _files(folder: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(folder)): p.read_bytes()
        for p in sorted(folder.rglob("*"))
        if p.is_file() and p.name != "manifest.json"
    }


@pytest.mark.slow
@pytest.mark.parametrize("after", [-1, 0, 3, 9])
def test_build_maps_killed_mid_build_resumes_to_the_same_shards(world, tmp_path, after):
    """Killed while shard ``after`` is being written (its ``.tmp`` there, ``after`` shards
    finished; -1: while the side files are), the rerun finishes the build with every file
    equal to an uninterrupted one's."""
    whole, killed = tmp_path / "whole", tmp_path / "killed"
    run_cli([*build_maps_args(world, whole), "--shard-size", "1"])
    train = killed / "train"

    def mid_write() -> bool:
        if after < 0:
            return any(train.glob("*.npy.tmp"))
        done = len(list(train.glob("records-*.array_record")))
        return done >= after and any(train.glob("records-*.tmp"))

    # the side files take milliseconds: a loaded box may finish them before the kill lands
    for _ in range(5):
        shutil.rmtree(killed, ignore_errors=True)
        if run_cli([*build_maps_args(world, killed), "--shard-size", "1"], kill_when=mid_write):
            break
    else:
        raise AssertionError("build-maps finished before it could be killed, 5 times")
    manifest = train / "manifest.json"
    assert not manifest.exists() or not json.loads(manifest.read_text())["complete"]
    assert main(["verify", str(killed)]) != 0  # nothing half-written passes for complete
    run_cli([*build_maps_args(world, killed), "--shard-size", "1"])
    assert _files(train) == _files(whole / "train")
    assert json.loads(manifest.read_text())["complete"]


PRETRAIN = [
    "maps.max_kappa_nodes=8",
    "batch_size=8",
    "schedule.warmup_steps=1",
    "schedule.total_steps=8",
    "log.every=1",
    "log.progress=False",
    "ckpt.every=2",
    "eval.every=100",
    "tasks.names=('hsap', 'msi')",
    "tasks.ratios=(1, 1)",
    "eval.splits=('val_unseen',)",
]


@pytest.mark.slow
@pytest.mark.parametrize("during", ["checkpoint", "steps"])
def test_pretrain_killed_anywhere_resumes_to_the_same_parameters(tmp_path, during):
    """kill -9 while a checkpoint is being written (its orbax tmp folder there), or between
    checkpoints: the rerun resumes from the last finished one and ends with the parameters of
    a run never interrupted."""
    import numpy as np

    from bevbert_jax import testing
    from bevbert_jax.export import load_export

    world = tmp_path / "world"
    over = [*testing.TINY_WORLD, *PRETRAIN, f"data.root={world}"]

    def args(w):
        return ["pretrain", "--config", "tiny", "--workdir", str(w), *_flags(over)]

    run_cli(args(tmp_path / "whole"))  # makes the world and its maps too
    ck = tmp_path / "killed" / "checkpoints"

    def finished() -> list[int]:
        return [int(p.name) for p in ck.glob("*") if p.name.isdigit()] if ck.is_dir() else []

    def now() -> bool:
        if during == "checkpoint":
            return any(ck.glob("*orbax-checkpoint-tmp*")) and 2 in finished()
        return 4 in finished() and not any(ck.glob("*orbax-checkpoint-tmp*"))

    assert run_cli(args(tmp_path / "killed"), kill_when=now)
    assert 8 not in finished()
    run_cli(args(tmp_path / "killed"))
    got, _, m1 = load_export(tmp_path / "killed" / "best")
    want, _, m2 = load_export(tmp_path / "whole" / "best")
    assert m1["step"] == m2["step"] == 8
    flat_got, flat_want = _flat(got), _flat(want)
    assert flat_got.keys() == flat_want.keys()
    for k in flat_want:
        np.testing.assert_allclose(flat_got[k], flat_want[k], rtol=1e-5, atol=1e-7, err_msg=k)


def _flags(over: list[str]) -> list[str]:
    return [f"--config.{o}" for o in over]


def _flat(tree) -> dict:
    from flax import traverse_util

    return traverse_util.flatten_dict(tree, sep="/")


@pytest.mark.slow
def test_two_pretrain_runs_on_one_workdir_one_is_refused_the_other_unharmed(tmp_path):
    from bevbert_jax import testing

    over = [*testing.TINY_WORLD, *PRETRAIN, f"data.root={tmp_path / 'world'}"]
    w = tmp_path / "run"
    argv = [sys.executable, "-m", "bevbert_jax.main", "pretrain", "--config", "tiny"]
    argv += ["--workdir", str(w), *_flags(over)]
    ps = [subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)]
    ps.append(subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
    outs = [p.communicate(timeout=900) for p in ps]
    codes = sorted(p.returncode for p in ps)
    assert codes == [0, 2], outs
    err = next(e for p, (_, e) in zip(ps, outs) if p.returncode == 2).strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err and str(w) in err
    steps = sorted(int(p.name) for p in (w / "checkpoints").iterdir() if p.name.isdigit())
    assert steps[-1] == 8 and not list((w / "checkpoints").glob("*tmp*"))


@pytest.mark.slow
def test_finetune_killed_after_a_checkpoint_resumes_to_the_same_parameters(tmp_path):
    """kill -9 of a fine-tuning run between its checkpoints: the rerun resumes from the last
    finished one and ends with the parameters of a run never interrupted."""
    import numpy as np

    from bevbert_jax import testing
    from bevbert_jax.checkpoint import Checkpoints, checkpoint_dir

    over = [
        *testing.TINY_WORLD,
        f"data.root={tmp_path / 'world'}",
        "log.progress=False",
        "batch_size=8",
        "eval.splits=('val_unseen',)",
        "agent.eval_episodes=4",
        "ckpt.init=",
        "schedule.total_steps=4",
        "ckpt.every=1",
        "eval.every=100",
    ]

    def args(w):
        return ["finetune", "--config", "configs/tiny.py", "--workdir", str(w), *_flags(over)]

    run_cli(args(tmp_path / "whole"))
    ck = checkpoint_dir(tmp_path / "killed")

    def after_two() -> bool:
        return (ck / "2").is_dir() and not any(ck.glob("*orbax-checkpoint-tmp*"))

    assert run_cli(args(tmp_path / "killed"), kill_when=after_two)
    run_cli(args(tmp_path / "killed"))
    with Checkpoints(ck) as a, Checkpoints(checkpoint_dir(tmp_path / "whole")) as b:
        (got, s1), (want, s2) = a.restore_params(), b.restore_params()
    assert s1 == s2 == 4
    flat_got, flat_want = _flat(got), _flat(want)
    assert flat_got.keys() == flat_want.keys()
    for k in flat_want:
        np.testing.assert_allclose(flat_got[k], flat_want[k], rtol=1e-5, atol=1e-7, err_msg=k)
