"""The command line: every registered subcommand imports, parses --help, and runs its module."""

import importlib
import subprocess
import sys

import pytest

from bevbert_jax import main as cli


@pytest.mark.parametrize("name", sorted(cli.COMMANDS))
def test_registered_subcommand_has_entry_points(name):
    module = importlib.import_module(cli.COMMANDS[name][0])
    assert callable(module.add_arguments) and callable(module.run)
    parser = cli.build_parser(only=name)
    with pytest.raises(SystemExit) as e:
        parser.parse_args([name, "--help"])
    assert e.value.code == 0


def test_no_command_prints_help_and_fails(capsys):
    assert cli.main([]) == 2
    assert "COMMAND" in capsys.readouterr().out


def test_console_script_runs():
    out = subprocess.run(
        [sys.executable, "-m", "bevbert_jax.main", "config", "--config", "tiny"],
        capture_output=True,
        text=True,
    )
    assert out.returncode == 0, out.stderr
    assert '"map_scale": 7' in out.stdout


# ---- the flag convention (bevbert_jax/cli/common.py, docs/cli.md) ----------------------------
SPELLINGS = [  # (command, the other arguments, the 0.1 spelling now refused, the flag, dest)
    ("make-world", [], ["--out", "W"], ["--world", "W"], "world"),
    ("build-maps", [], ["--out", "M"], ["--maps", "M"], "maps"),
    ("export", ["--workdir", "R"], ["--out", "E"], ["--export", "E"], "export"),
    ("evaluate", ["--split", "val_seen"], ["--checkpoint", "E"], ["--export", "E"], "export"),
    ("show-episode", ["--index", "0"], ["--checkpoint", "E"], ["--export", "E"], "export"),
    ("show-world", ["--scan", "s"], ["W"], ["--world", "W"], "world"),
]


def _parse(command, argv):
    return cli.build_parser(only=command).parse_args([command, *argv])


@pytest.mark.parametrize("command,rest,old,new,dest", SPELLINGS, ids=[r[0] for r in SPELLINGS])
def test_the_flag_works_and_the_old_spelling_is_refused(command, rest, old, new, dest, capsys):
    args = _parse(command, [*rest, *new])
    assert getattr(args, dest) == new[-1]
    assert capsys.readouterr().err == ""
    with pytest.raises(SystemExit) as e:
        _parse(command, [*rest, *old])
    assert e.value.code == 2
    err = capsys.readouterr().err  # argparse's own line: unknown, or the flag is missing
    assert (
        ("unrecognized arguments" in err and old[0] in err)
        or f"required: {new[0]}" in err
        or (f"{new[0]} is required" in err)
    ), err


def test_a_required_flag_is_required(capsys):
    with pytest.raises(SystemExit):
        _parse("export", ["--workdir", "R"])
    assert "--export" in capsys.readouterr().err


LONG = ["make-world", "build-maps", "pretrain", "finetune", "demo", "evaluate", "verify"]
LONG += ["export", "show-episode"]


@pytest.mark.parametrize("command", LONG)
def test_every_long_command_takes_no_progress(command):
    parser = cli.build_parser(only=command)
    sub = parser._subparsers._group_actions[0].choices[command]
    assert "--no-progress" in sub._option_string_actions


def test_no_progress_is_a_config_override_after_the_users_own():
    from bevbert_jax.cli.common import progress_overrides

    args = _parse("pretrain", ["--workdir", "W", "--no-progress"])
    args.config_overrides = ["log.progress=True"]
    assert progress_overrides(args) == ["log.progress=True", "log.progress=False"]
    args = _parse("pretrain", ["--workdir", "W"])
    args.config_overrides = []
    assert progress_overrides(args) == []


def test_config_has_one_default():
    from bevbert_jax.cli.common import DEFAULT_CONFIG

    for command in sorted(cli.COMMANDS):
        parser = cli.build_parser(only=command)
        sub = parser._subparsers._group_actions[0].choices[command]
        action = sub._option_string_actions.get("--config")
        if action is None:
            continue
        # with an --export, the export's own config is the default (None until then)
        want = None if command in ("evaluate", "show-episode") else DEFAULT_CONFIG
        assert action.default == want and not action.required, command


def test_help_imports_no_jax():
    code = (
        "import sys; from bevbert_jax import main; main.build_parser(); "
        "print(sorted(m for m in ('jax', 'flax', 'matplotlib', 'orbax') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"
