"""The ``bevbert-jax`` command line: one subcommand per stage.

Every subcommand lives in its own module ``bevbert_jax/cli/<name>.py`` exposing
``add_arguments(parser)`` and ``run(args) -> int``; this file only maps names to modules, so
importing it is cheap and a subcommand's heavy imports (jax, flax) happen only when it runs.
``--config.a.b=value`` overrides are collected here and handed to the subcommand as
``args.config_overrides``.
"""

from __future__ import annotations

import argparse
import errno
import importlib
import logging
import os
import sys
from collections.abc import Sequence

from bevbert_jax import hugepages
from bevbert_jax.config import load as config_lib
from bevbert_jax.errors import (
    NO_SPACE_ERRNOS,
    NO_SPACE_TEXTS,
    ConfigError,
    DataError,
    LaunchError,
    Preempted,
)

# name -> (module, one-line help). A subcommand is listed here once it works end to end.
COMMANDS: dict[str, tuple[str, str]] = {
    "config": ("bevbert_jax.cli.config", "print the resolved config"),
    "make-world": ("bevbert_jax.cli.make_world", "generate the synthetic world"),
    "show-world": ("bevbert_jax.cli.show_world", "draw a synthetic house (PNG)"),
    "check-data": (
        "bevbert_jax.cli.check_data",
        "every input a config's stages need: found or missing, counts, shapes, what makes it",
    ),
    "import-features": (
        "bevbert_jax.cli.import_features",
        "convert the authors' feature files (HDF5) into our observation store",
    ),
    "make-skyboxes": (
        "bevbert_jax.cli.make_skyboxes",
        "write a synthetic world's skyboxes in Matterport's layout",
    ),
    "extract-features": (
        "bevbert_jax.cli.extract_features",
        "Matterport skyboxes -> views, grid and depth features in our store (no simulator)",
    ),
    "build-maps": ("bevbert_jax.cli.build_maps", "precompute topo + metric maps into shards"),
    "show-map": ("bevbert_jax.cli.show_map", "render a built sample's metric and topo map (PNG)"),
    "pretrain": ("bevbert_jax.cli.pretrain", "pre-train (MLM, HSAP, MSI [, MRC, OG]) in a workdir"),
    "finetune": (
        "bevbert_jax.cli.finetune",
        "fine-tune the agent online (teacher + student forcing) in a workdir",
    ),
    "demo": (
        "bevbert_jax.cli.demo",
        "world, maps, pre-training, fine-tuning and evaluation on the synthetic world, one table",
    ),
    "import-checkpoint": (
        "bevbert_jax.cli.import_checkpoint",
        "a PyTorch checkpoint (the authors', LXMERT, XLM-R) -> an export folder",
    ),
    "export-checkpoint": (
        "bevbert_jax.cli.export_checkpoint",
        "an export folder -> a state dict with the authors' names (.npz, .pt)",
    ),
    "model-info": ("bevbert_jax.cli.model_info", "parameter count and FLOPs of a config's model"),
    "evaluate": ("bevbert_jax.cli.evaluate", "score a predictions file (SR, SPL, nDTW, RGS...)"),
    "show-episode": (
        "bevbert_jax.cli.show_episode",
        "draw one episode: the agent's path and map, the expert path, the instruction (PNG)",
    ),
    "verify": (
        "bevbert_jax.cli.verify",
        "check every shard of maps folders, observation stores and worlds",
    ),
    "export": (
        "bevbert_jax.cli.export",
        "write a workdir's latest checkpoint as params + config + manifest",
    ),
}

PREEMPTED_EXIT = 75  # EX_TEMPFAIL (sysexits.h): stopped early and saved; run it again

# OSErrors that are the user's input or machine (a path that cannot be written, a full disk),
# printed as one line; any other OSError is a bug and keeps its traceback. BEVBERT_JAX_TRACEBACK=1
# shows the traceback of these too.
USER_ERRNOS = frozenset(
    getattr(errno, n)
    for n in (
        "EACCES",
        "EPERM",
        "EROFS",
        "ENOSPC",
        "EDQUOT",
        "ENOENT",
        "ENOTDIR",
        "EISDIR",
        "EEXIST",
        "ENAMETOOLONG",
        "EFBIG",
        "ELOOP",
        "EXDEV",
    )
    if hasattr(errno, n)
)


class Parser(argparse.ArgumentParser):
    """argparse with one-line errors: ``bevbert-jax CMD: error: ...`` and where to get help."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def describe_os_error(e: OSError) -> str:
    """One line naming the path(s) and the errno text of an OSError."""
    what = e.strerror or str(e)
    if e.filename2 is not None:
        return f"cannot move {e.filename} to {e.filename2}: {what}"
    return f"{e.filename}: {what}"


def _quiet_broken_pipe() -> int:
    """stdout's reader went away (``bevbert-jax config ... | head``): stop quietly.

    The standard recipe (Python docs, "Note on SIGPIPE"): point stdout at devnull so that the
    interpreter's final flush does not raise again.
    """
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):  # stdout without a file descriptor (captured in tests)
        pass
    return 1


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The argument parser; with ``only``, imports just that subcommand's module (fast start)."""
    parser = Parser(
        prog="bevbert-jax",
        description="BEVBert in JAX: hybrid topo-metric maps for vision-and-language navigation.",
        epilog="Config fields are overridden with --config.GROUP.KEY=VALUE after the subcommand.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.set_defaults(_module=module)
        if only is None or name == only:
            importlib.import_module(module).add_arguments(p)
    return parser


class _NoSpaceNoise(logging.Filter):
    """Drops the records of a full disk that orbax and asyncio log from every writer thread
    (hundreds of lines): the command's own error says it in one line."""

    def filter(self, record: logging.LogRecord) -> bool:
        text = record.getMessage()
        if record.exc_info and record.exc_info[1] is not None:
            text += str(record.exc_info[1])
        return not any(t in text for t in NO_SPACE_TEXTS)


def _quiet_no_space_logs() -> None:
    for name in ("absl", "asyncio"):
        log = logging.getLogger(name)
        if not any(isinstance(f, _NoSpaceNoise) for f in log.filters):
            log.addFilter(_NoSpaceNoise())


def main(argv: Sequence[str] | None = None) -> int:
    if argv is None:  # the command itself (not a call from Python)
        hugepages.restart_with_hugepages()
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        rest, overrides = config_lib.split_config_args(argv)
    except ConfigError as e:
        print(f"bevbert-jax: error: {e}", file=sys.stderr)
        return 2
    first = next((a for a in rest if not a.startswith("-")), None)
    parser = build_parser(first if first in COMMANDS else None)
    try:
        args = parser.parse_args(rest)
    except SystemExit as e:  # --help (0) or a bad argument (2, already printed)
        return e.code if isinstance(e.code, int) else 2
    if args.command is None:
        parser.print_help()
        return 2
    args.config_overrides = overrides
    module = importlib.import_module(args._module)
    _quiet_no_space_logs()
    name = f"bevbert-jax {args.command}"
    try:
        code = int(module.run(args) or 0)
        sys.stdout.flush()  # a closed pipe shows here, not at interpreter exit
        return code
    except BrokenPipeError:
        return _quiet_broken_pipe()
    except ConfigError as e:
        print(f"bevbert-jax {args.command}: error: {e}", file=sys.stderr)
        return 2
    except (DataError, LaunchError) as e:
        print(f"bevbert-jax {args.command}: error: {e}", file=sys.stderr)
        return 2
    except Preempted as e:
        print(f"bevbert-jax {args.command}: {e}", file=sys.stderr)
        return PREEMPTED_EXIT
    except OSError as e:
        if os.environ.get("BEVBERT_JAX_TRACEBACK"):
            raise
        if e.errno in NO_SPACE_ERRNOS:  # a full disk or ulimit -f, with or without a file name
            what = describe_os_error(e) if e.filename else os.strerror(e.errno)
            print(
                f"{name}: error: {what}; free some space or write elsewhere (--out), then run "
                "the command again",
                file=sys.stderr,
            )
            return 2
        if e.errno not in USER_ERRNOS or e.filename is None:
            raise
        print(f"{name}: error: {describe_os_error(e)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"bevbert-jax {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
