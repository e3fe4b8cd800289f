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
RENAMED = [  # (command, the other arguments, old spelling, new spelling, dest)
    ("make-world", [], ["--out", "W"], ["--world", "W"], "world"),
    ("build-maps", [], ["--out", "M"], ["--maps", "M"], "maps"),
    ("export", ["--workdir", "R"], ["--out", "E"], ["--export", "E"], "export"),
    ("evaluate", ["--split", "val_seen"], ["--checkpoint", "E"], ["--export", "E"], "export"),
    ("show-episode", ["--index", "0"], ["--checkpoint", "E"], ["--export", "E"], "export"),
    ("show-world", ["--scan", "s"], ["W"], ["--world", "W"], "world"),
]


def _parse(command, argv):
    return cli.build_parser(only=command).parse_args([command, *argv])


@pytest.mark.parametrize("command,rest,old,new,dest", RENAMED, ids=[r[0] for r in RENAMED])
def test_a_renamed_flag_works_under_both_names_and_the_old_one_says_so(
    command, rest, old, new, dest, capsys
):
    args = _parse(command, [*rest, *new])
    assert getattr(args, dest) == new[-1]
    assert capsys.readouterr().err == ""
    args = _parse(command, [*rest, *old])
    assert getattr(args, dest) == old[-1]
    err = capsys.readouterr().err
    shown = old[0] if old[0].startswith("--") else "the positional WORLD"
    assert err == (
        f"bevbert-jax {command}: {shown} is now {new[0]}"
        f"{' WORLD' if shown.startswith('the') else ''}; the old name goes in the next release\n"
    )


def test_old_names_are_hidden_from_help(capsys):
    for command, _, old, new, _ in RENAMED:
        with pytest.raises(SystemExit):
            _parse(command, ["--help"])
        out = capsys.readouterr().out
        shown = [line.split()[0] for line in out.splitlines() if line.strip().startswith("-")]
        assert old[0] not in shown and "[WORLD]" not in out, (command, out)
        assert new[0] in out


def test_a_required_renamed_flag_is_required_under_either_name(capsys):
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


def test_an_old_spelling_runs_the_command_after_its_notice(tmp_path, capsys):
    afile = tmp_path / "afile"
    afile.write_text("not a folder")
    assert cli.main(["make-world", "--out", str(afile)]) == 2
    notice, error = capsys.readouterr().err.splitlines()
    assert notice == (
        "bevbert-jax make-world: --out is now --world; the old name goes in the next release"
    )
    assert error.startswith("bevbert-jax make-world: error: --world ") and "not a folder" in error
