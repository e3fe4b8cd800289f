"""The scripts no test runs (benchmarks/, launch/) name only what bevbert_jax has.

Two benchmarks once called a function that had moved to another module, and nothing noticed
until someone ran them. This reads each script's syntax tree, imports every bevbert_jax module
it imports, and checks every name it takes from one: ``from bevbert_jax.m import name`` and
``alias.name`` where ``alias`` is a bevbert_jax module.
"""

from __future__ import annotations

import ast
import importlib
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
SCRIPTS = sorted((ROOT / "benchmarks").glob("*.py")) + sorted((ROOT / "launch").glob("*.py"))


def _is_module(name: str) -> bool:
    try:
        importlib.import_module(name)
    except ModuleNotFoundError:
        return False
    return True


def unresolved(source: str) -> list[str]:
    """Names that a script's source takes from bevbert_jax and that do not exist."""
    tree = ast.parse(source)
    aliases: dict[str, str] = {}  # local name -> bevbert_jax module it is bound to
    missing = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name.split(".")[0] != "bevbert_jax":
                    continue
                if not _is_module(a.name):
                    missing.append(f"line {node.lineno}: no module {a.name}")
                elif a.asname:
                    aliases[a.asname] = a.name
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            if node.module.split(".")[0] != "bevbert_jax":
                continue
            if not _is_module(node.module):
                missing.append(f"line {node.lineno}: no module {node.module}")
                continue
            mod = importlib.import_module(node.module)
            for a in node.names:
                sub = f"{node.module}.{a.name}"
                if hasattr(mod, a.name) or _is_module(sub):
                    if _is_module(sub):
                        aliases[a.asname or a.name] = sub
                else:
                    missing.append(f"line {node.lineno}: {node.module} has no {a.name}")
    for node in ast.walk(tree):
        if (
            isinstance(node, ast.Attribute)
            and isinstance(node.value, ast.Name)
            and node.value.id in aliases
        ):
            mod = importlib.import_module(aliases[node.value.id])
            if not hasattr(mod, node.attr):
                missing.append(f"line {node.lineno}: {aliases[node.value.id]} has no {node.attr}")
    return sorted(missing, key=lambda m: int(m.split(":")[0].split()[1]))


def test_the_check_finds_a_moved_function():
    src = (
        "from bevbert_jax.navigate import finetune\n"
        "from bevbert_jax.pretrain import train\n"
        "from bevbert_jax.models import no_such_module\n"
        "def main():\n"
        "    import bevbert_jax.pretrain.train as T\n"
        "    finetune.no_such_function()\n"
        "    train.train\n"
        "    T.no_such_name\n"
    )
    assert unresolved(src) == [
        "line 3: bevbert_jax.models has no no_such_module",
        "line 6: bevbert_jax.navigate.finetune has no no_such_function",
        "line 8: bevbert_jax.pretrain.train has no no_such_name",
    ]


@pytest.mark.parametrize("path", SCRIPTS, ids=lambda p: f"{p.parent.name}/{p.name}")
def test_script_names_only_what_bevbert_jax_has(path):
    assert unresolved(path.read_text()) == [], path
