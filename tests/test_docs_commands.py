"""Every ``bevbert-jax`` command the README and docs/ show exists, with the flags it shows.

Each ``bevbert-jax SUBCOMMAND ...`` command line in README.md and docs/*.md (fenced and
indented code blocks, inline code) is checked against the real argparse parsers that
``bevbert_jax.main`` builds: the subcommand exists, every ``--flag`` is one its parser accepts
under its current name (an old spelling kept for a release does not count), and every
``--config.a.b=v`` override names a key of the config the command loads (its ``--config``, else
``synthetic``; ``pretrain.`` / ``finetune.`` prefixes stripped as the demo does). Values are
not checked, and neither are required flags: a doc may show part of a command. Also: README.md
stays under 200 lines and links every docs/*.md page exactly once.
"""

from __future__ import annotations

import functools
import re
import shlex
from pathlib import Path

import pytest

from bevbert_jax import main as cli
from bevbert_jax.cli import common
from bevbert_jax.config import load as config_lib
from bevbert_jax.errors import ConfigError

REPO = Path(__file__).resolve().parents[1]
DOCS = sorted((REPO / "docs").glob("*.md"))
PAGES = [REPO / "README.md", *DOCS]
FENCE = re.compile(r"^```[^\n]*\n(.*?)^```", re.S | re.M)
INLINE = re.compile(r"`([^`\n]*(?:\n[^`\n]+)?)`")
COMMAND = re.compile(r"(?:^|[\s=(])bevbert-jax\s+([a-z][a-z-]*)(?=\s|$)")
SEPARATORS = ("&&", "||", "|", ";")
STAGE_PREFIXES = ("pretrain.", "finetune.")


def command_lines(text: str) -> list[str]:
    """The ``bevbert-jax SUB ...`` command lines in markdown ``text``, from ``bevbert-jax`` on."""
    chunks = [b.replace("\\\n", " ") for b in FENCE.findall(text)]
    chunks = [line for b in chunks for line in b.splitlines()]
    rest = FENCE.sub("", text)
    chunks += [line for line in rest.splitlines() if line.startswith("    ")]  # indented code
    rest = "\n".join(line for line in rest.splitlines() if not line.startswith("    "))
    chunks += [m.replace("\n", " ") for m in INLINE.findall(rest)]
    out = []
    for chunk in chunks:
        for m in COMMAND.finditer(chunk):
            out.append(chunk[m.start(1) - len("bevbert-jax ") :].strip())
    return out


def _tokens(line: str) -> list[str]:
    """The command's words up to a shell separator or a comment; placeholders dropped."""
    try:
        words = shlex.split(line, comments=True)
    except ValueError:  # an unbalanced quote further along the line
        words = line.split()
    out = []
    for w in words[1:]:  # after "bevbert-jax"
        if w in SEPARATORS:
            break
        w = w.strip("[]")
        if w and w != "..." and not w.endswith("..."):
            out.append(w)
    return out


@functools.cache
def _subparser(command: str):
    parser = cli.build_parser(only=command)
    return parser._subparsers._group_actions[0].choices[command]


@functools.cache
def _config(spec: str):
    return config_lib.load_config(spec, validate_config=False)


def _has_key(cfg, dotted: str) -> bool:
    node = cfg
    for part in dotted.split("."):
        if not hasattr(node, "keys") or part not in node.keys():
            return False
        node = node[part]
    return True


def check_line(line: str) -> list[str]:
    """The problems of one command line (empty: it is fine)."""
    words = _tokens(line)
    if not words:
        return [f"{line!r}: no subcommand"]
    command, rest = words[0], words[1:]
    if command not in cli.COMMANDS:
        return [f"{line!r}: no subcommand {command!r}"]
    try:
        rest, overrides = config_lib.split_config_args(rest)
    except ConfigError as e:
        return [f"{line!r}: {e}"]
    sub = _subparser(command)
    problems = []
    for w in rest:
        if not w.startswith("--"):
            continue
        flag = w.split("=", 1)[0]
        action = sub._option_string_actions.get(flag)
        if action is None:
            problems.append(f"{line!r}: {command} has no flag {flag}")
    spec = rest[rest.index("--config") + 1] if "--config" in rest[:-1] else common.DEFAULT_CONFIG
    if overrides:
        cfg = _config(spec)
        for o in overrides:
            key = o.partition("=")[0].removeprefix("config.")
            if command == "demo":
                key = next((key[len(p) :] for p in STAGE_PREFIXES if key.startswith(p)), key)
            if not _has_key(cfg, key):
                problems.append(f"{line!r}: --config.{key} is not a key of {spec}")
    return problems


def _all_lines():
    return [(p.relative_to(REPO), line) for p in PAGES for line in command_lines(p.read_text())]


def test_the_docs_show_commands():
    pages = {str(p) for p, _ in _all_lines()}
    assert "README.md" in pages and len(_all_lines()) > 20


@pytest.mark.parametrize("page", [p.relative_to(REPO) for p in PAGES], ids=str)
def test_every_command_and_flag_shown_exists(page):
    problems = [q for line in command_lines((REPO / page).read_text()) for q in check_line(line)]
    assert not problems, "\n".join(problems)


def test_the_check_fails_on_what_does_not_exist():
    text = (
        "Run `bevbert-jax pretrain --workdir W --made-up-flag 3`, or\n\n"
        "```bash\nbevbert-jax make-up --config tiny\n"
        "bevbert-jax demo --config.finetune.optim.no_such_key=1  # a comment --ignored\n"
        "bevbert-jax evaluate --checkpoint E --split val_unseen\n"
        "bevbert-jax build-maps --maps M --split train && echo --not-ours\n```\n"
    )
    lines = command_lines(text)
    assert len(lines) == 5
    got = [check_line(line) for line in lines[-1:] + lines[:-1]]  # the inline one comes last
    assert "no flag --made-up-flag" in got[0][0] and len(got[0]) == 1
    assert "no subcommand 'make-up'" in got[1][0]
    assert "--config.optim.no_such_key is not a key" in got[2][0] and len(got[2]) == 1
    assert "evaluate has no flag --checkpoint" in got[3][0]
    assert got[4] == []


def test_the_readme_is_short_and_links_every_page_once():
    text = (REPO / "README.md").read_text()
    assert len(text.splitlines()) <= 200
    links = re.findall(r"\]\((docs/[^)#\s]+)", text)
    for page in DOCS:
        assert links.count(f"docs/{page.name}") == 1, page.name
    for link in links:
        assert (REPO / link).is_file(), link
