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
