"""What the subcommands share: the flag convention, argparse types for numbers, and checks of
output paths.

The convention (also in docs/cli.md), the same in every command:

- an input is named after what it is: ``--world`` a synthetic world folder, ``--maps`` a maps
  folder, ``--export`` an export folder (params + config + manifest);
- a folder a command writes is named the same way (``make-world --world``, ``build-maps
  --maps``, ``export --export``); ``--workdir`` is only the run a command writes or continues;
  ``--out`` is only a file a command writes (scores, an image);
- ``--config`` defaults to ``synthetic`` (the built-in synthetic world) wherever a command
  loads one; where an ``--export`` is given, the export's own config is the default;
- every long command takes ``--no-progress`` (:func:`add_no_progress`);

Every path check raises :class:`bevbert_jax.errors.DataError` (or ``argparse.ArgumentTypeError``)
with a message that names the flag and the path, so :mod:`bevbert_jax.main` prints it as one line.
"""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

from bevbert_jax.errors import DataError

# image formats matplotlib writes without extra packages; JPEG needs Pillow (checked lazily).
IMAGE_FORMATS = ("png", "pdf", "svg")
JPEG_SUFFIXES = ("jpg", "jpeg")
DEFAULT_CONFIG = "synthetic"  # the one default of --config (see the module docstring)


# ---- the flag convention ----------------------------------------------------------------------


def add_no_progress(p) -> None:
    """``--no-progress``, which every long command takes (:func:`progress_overrides`)."""
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")


def progress_overrides(args) -> list[str]:
    """The config overrides ``--no-progress`` stands for (``log.progress=False``), after the
    user's own so that the flag wins."""
    return [*args.config_overrides, *(["log.progress=False"] if args.no_progress else [])]


def add_config(p, what: str = "config file[:variant]") -> None:
    """``--config`` with its one default, :data:`DEFAULT_CONFIG`."""
    p.add_argument(
        "--config",
        default=DEFAULT_CONFIG,
        help=f"{what}, e.g. configs/tiny.py (default: {DEFAULT_CONFIG})",
    )


# ---- numbers ----------------------------------------------------------------------------------


def _number(kind, low, strict: bool, what: str):
    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if (value <= low) if strict else (value < low):
            raise argparse.ArgumentTypeError(f"expected {what}, got {text}")
        return value

    parse.__name__ = what.replace(" ", "_")  # argparse names the type in some messages
    return parse


positive_int = _number(int, 0, True, "a positive integer")
nonnegative_int = _number(int, 0, False, "an integer >= 0")
positive_float = _number(float, 0.0, True, "a positive number")


def _nearest_existing(path: Path) -> Path:
    p = path.absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def _probe(folder: Path) -> str | None:
    """None if a file can be created in ``folder``, else the reason (errno text)."""
    try:
        fd, name = tempfile.mkstemp(prefix=".bevbert-write-test-", dir=folder)
    except OSError as e:
        return e.strerror or str(e)
    os.close(fd)
    os.unlink(name)
    return None


def _check_parents(flag: str, path: Path, target: Path) -> None:
    """``target`` (``path`` or its parent) must be a folder that exists or can be made."""
    base = _nearest_existing(target)
    if not base.is_dir():
        raise DataError(f"{flag} {path}: {base} is a file, not a folder; choose another {flag}")
    why = _probe(base)
    if why is not None:
        raise DataError(f"{flag} {path}: cannot write in {base} ({why}); choose another {flag}")


def writable_dir(flag: str, path: str | os.PathLike) -> Path:
    """An output folder: a folder (existing or not) under a writable existing folder."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise DataError(f"{flag} {p} is a file, not a folder; choose another {flag}")
    _check_parents(flag, p, p)
    return p


def writable_file(flag: str, path: str | os.PathLike, example: str = "out.png") -> Path:
    """An output file: not a folder, its parent a folder that exists or can be made."""
    p = Path(path)
    if p.is_dir():
        raise DataError(f"{flag} {p} is a folder; give a file name, e.g. {p / example}")
    if p.exists() and not p.is_file():  # a device or a pipe: renaming over it would replace it
        raise DataError(f"{flag} {p} is not a regular file (a device or pipe); give a file name")
    _check_parents(flag, p, p.parent)
    return p


def image_format(flag: str, path: str | os.PathLike) -> str:
    """The image format that ``path``'s suffix names (png, pdf, svg; jpg/jpeg with Pillow)."""
    suffix = Path(path).suffix.lower().lstrip(".")
    if suffix in IMAGE_FORMATS:
        return suffix
    if suffix in JPEG_SUFFIXES:
        try:
            import PIL  # noqa: F401  # optional: Pillow (matplotlib writes JPEG through it)
        except ImportError:
            raise DataError(
                f"{flag} {path}: writing JPEG needs Pillow (pip install pillow); "
                f"or use .{', .'.join(IMAGE_FORMATS)}"
            ) from None
        return "jpg"
    shown = f"the suffix '.{suffix}'" if suffix else "no suffix"
    raise DataError(
        f"{flag} {path} has {shown}; name the image .{', .'.join(IMAGE_FORMATS)} "
        "or .jpg (the suffix picks the format)"
    )


def image_out(flag: str, path: str | os.PathLike) -> tuple[Path, str]:
    """An output image path, checked for its format and writability: ``(path, format)``."""
    if Path(path).is_dir():
        writable_file(flag, path)  # the "is a folder" message
    fmt = image_format(flag, path)
    return writable_file(flag, path), fmt
