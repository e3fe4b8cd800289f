"""``bevbert-jax verify``: check every shard and file of maps folders, array stores and worlds.

::

    bevbert-jax verify PATH [PATH ...] [--quick] [--no-progress]

``PATH`` is a split's maps folder, a folder of them (``build-maps --maps``), an observation
array store, or a synthetic world (its observation store and any ``maps/`` inside it): the
paths stay positional, as they may be any of these. Every
file is compared with the size and SHA-256 its manifest recorded when it was written
(``--quick``: sizes only), and maps are checked against the observation store they were built
from. Prints one line per damaged file and how to repair it; exits 1 if anything is damaged,
0 if all is intact.
"""

from __future__ import annotations

import json
from pathlib import Path

from bevbert_jax.cli.common import add_no_progress
from bevbert_jax.errors import DataError


def add_arguments(p) -> None:
    p.add_argument(
        "paths",
        nargs="+",
        metavar="PATH",
        help="maps folder (a split's, or build-maps --maps), array store or world",
    )
    p.add_argument(
        "--quick",
        action="store_true",
        help="check sizes only, not checksums (fast on large stores)",
    )
    add_no_progress(p)  # accepted as every long command does; verify draws no bar


def _kind(d: Path) -> str | None:
    from bevbert_jax.maps.records import FORMAT as MAPS_FORMAT  # lazy: start-up
    from bevbert_jax.world.observations.base import FORMAT as STORE_FORMAT  # lazy: start-up

    if (d / "world.json").is_file():
        return "world"
    m = d / "manifest.json"
    if m.is_file():
        try:
            fmt = json.loads(m.read_text()).get("format")
        except (ValueError, AttributeError):
            return (
                "maps"
                if (d / "samples.npy").exists() or any(d.glob("records-*"))
                else "store"
                if any(d.glob("shard-*.npy"))
                else "maps"
            )
        return {MAPS_FORMAT: "maps", STORE_FORMAT: "store"}.get(fmt)
    if d.is_dir() and any(_split_folder(s) for s in d.iterdir()):
        return "maps-parent"
    return None


def _split_folder(d: Path) -> bool:
    """Whether ``d`` holds a split's maps, whole or not (a manifest or any file build-maps
    writes): a split that lost its manifest is checked, not passed over."""
    from bevbert_jax.maps import check  # lazy: start-up

    return d.is_dir() and any(p.is_file() and check.is_owned(p.name) for p in d.iterdir())


def _world_splits(world: Path) -> list[str]:
    """The splits with houses that a world's world.json names (their maps are expected under
    maps/)."""
    try:
        splits = json.loads((world / "world.json").read_text()).get("splits", {})
    except (OSError, ValueError, AttributeError):
        return []
    return sorted(k for k, v in splits.items() if v) if isinstance(splits, dict) else []


def _targets(path: Path) -> list[tuple[str, Path]]:
    """(kind, folder) of everything to check under ``path``."""
    kind = _kind(path) if path.is_dir() else None
    if kind is None:
        raise DataError(
            f"{path} is not a maps folder, an array store or a world (no "
            "manifest.json or world.json); pass a folder build-maps or make-world "
            "wrote"
        )
    if kind == "world":
        out = [("store", path / "observations")]
        maps = path / "maps"
        if maps.is_dir() and _kind(maps) == "maps-parent":
            found = _targets(maps)
            have = {d.name for _, d in found}
            # a split the world has whose maps folder is gone is reported, not skipped
            out += found + [("maps", maps / s) for s in _world_splits(path) if s not in have]
        return out
    if kind == "maps-parent":
        return [("maps", s) for s in sorted(path.iterdir()) if _split_folder(s)]
    return [(kind, path)]


def _check(kind: str, d: Path, full: bool) -> tuple[list[tuple[str, str]], str, int]:
    """(problems, fix, number of files checked)."""
    from bevbert_jax.maps import check  # lazy: start-up
    from bevbert_jax.world.observations import array_store  # lazy: start-up

    if kind == "maps":
        problems = check.verify_maps(d, full=full)
        try:
            m = check.read_manifest(d)
            n = len(m.get("shards", [])) + len(check.side_files(m))
        except (DataError, FileNotFoundError):
            n = 0
        fix = check.rebuild_hint(d)
        if any(name == "manifest.json" for name, _ in problems):
            fix = (
                f"run bevbert-jax build-maps --config CONFIG --maps {d.parent} --split "
                f"{d.name} --overwrite to rebuild the folder"
            )
        elif any(name == "observations" for name, _ in problems):
            fix = (
                f"run bevbert-jax build-maps --config CONFIG --maps {d.parent} --split "
                f"{d.name} --overwrite to rebuild the maps from the current store"
            )
        return problems, fix, n
    problems = array_store.verify_store(d, full=full)
    try:
        m = array_store._read_manifest(d)
        n = len(m.get("shards", [])) * len(m.get("fields", {}))
    except DataError:
        n = 0
    return problems, array_store.fix_hint(d), n


def run(args) -> int:
    bad = 0
    for raw in args.paths:
        for kind, d in _targets(Path(raw)):
            problems, fix, n = _check(kind, d, full=not args.quick)
            label = "maps" if kind == "maps" else "array store"
            if not problems:
                how = "sizes" if args.quick else "sizes and checksums"
                print(f"ok   {label} {d}: {n} files, {how} match the manifest")
                continue
            bad += len(problems)
            for name, problem in problems:
                where = d if name == "observations" else d / name  # the store check
                print(f"BAD  {label} {where}: {problem}")
            print(f"     fix: {fix}")
    if bad:
        print(f"{bad} damaged or missing file(s)")
        return 1
    return 0
