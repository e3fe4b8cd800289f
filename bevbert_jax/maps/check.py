"""Checking a maps folder: which files are ours, which are damaged, and how to repair them.

A maps folder's ``manifest.json`` records every shard and side file with its size and SHA-256
(:mod:`bevbert_jax.checksum`). :func:`verify_maps` checks them all (and that the observation
store the maps were built from is still the same store); :mod:`bevbert_jax.maps.build` uses
:func:`shard_problem` to rebuild exactly the shards that are missing, truncated or corrupt, and
the reader (:mod:`bevbert_jax.maps.dataset`) turns a damaged file into a DataError that names
it and the fix.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

from bevbert_jax import checksum
from bevbert_jax.errors import DataError
from bevbert_jax.maps.records import FORMAT, MANIFEST, VERSION
from bevbert_jax.world import observations

SIDE_FILES = ("samples.npy", "text.npy", "text_len.npy", "instr_ids.json")
OBJ_TARGETS = "obj_targets.npy"  # REVERIE builds only: each instruction's target object id
_OWNED = re.compile(
    r"^(records-\d{5}\.array_record|samples\.npy|text\.npy|text_len\.npy|"
    r"instr_ids\.json|obj_targets\.npy|manifest\.json)(\.tmp)?$"
)


def side_files(manifest: dict[str, Any]) -> tuple[str, ...]:
    """The side files a maps folder must hold: :data:`SIDE_FILES`, plus :data:`OBJ_TARGETS`
    where the manifest records one (builds with objects)."""
    extra = (OBJ_TARGETS,) if OBJ_TARGETS in manifest.get("files", {}) else ()
    return SIDE_FILES + extra


def rebuild_hint(directory: str | Path) -> str:
    """The command that repairs a maps folder (build-maps rebuilds only what is damaged)."""
    d = Path(directory)
    return (
        f"run bevbert-jax build-maps --config CONFIG --maps {d.parent} --split {d.name} "
        "again (with the config it was built with) to rebuild it"
    )


def is_owned(name: str) -> bool:
    """Whether a file name is one build-maps writes into a split folder."""
    return bool(_OWNED.match(name))


def owned_files(directory: Path) -> list[Path]:
    """The files of ``directory`` that build-maps wrote (only these are ever deleted)."""
    return sorted(p for p in directory.iterdir() if p.is_file() and is_owned(p.name))


def read_manifest(directory: str | Path) -> dict[str, Any]:
    """The parsed ``manifest.json`` of a maps folder.

    Raises:
      DataError: it is not valid JSON or not a maps manifest (the message names the fix).
    """
    path = Path(directory) / MANIFEST
    try:
        m = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DataError(
            f"{path} is corrupt (not valid JSON: {e}); run bevbert-jax build-maps "
            f"--config CONFIG --maps {Path(directory).parent} --split "
            f"{Path(directory).name} --overwrite to rebuild the folder"
        ) from None
    if not isinstance(m, dict) or m.get("format") != FORMAT or m.get("version") != VERSION:
        fmt = m.get("format") if isinstance(m, dict) else None
        ver = m.get("version") if isinstance(m, dict) else None
        raise DataError(
            f"{path}: format {fmt} v{ver}, expected {FORMAT} v{VERSION}; "
            "rebuild it with bevbert-jax build-maps --overwrite"
        )
    return m


def shard_problem(directory: Path, shard: dict[str, Any], full: bool = True) -> str | None:
    """What is wrong with one recorded shard (None: it is intact)."""
    return checksum.check_file(
        directory / shard["file"], shard.get("bytes"), shard.get("sha256"), full=full
    )


def verify_maps(
    directory: str | Path, *, full: bool = True, check_store: bool = True
) -> list[tuple[str, str]]:
    """``[(file, problem)]`` for every damaged or missing file of a maps folder.

    Checks the manifest, every finished shard (size and checksum), the side files
    (``samples.npy``, ``text.npy``, ``text_len.npy``, ``instr_ids.json``) and, with
    ``check_store``, that the observation store it was built from still has the fingerprint
    recorded at build time.
    """
    d = Path(directory)
    try:
        m = read_manifest(d)
    except DataError as e:
        return [(MANIFEST, str(e))]
    except FileNotFoundError:
        if not d.is_dir():
            return [(MANIFEST, "missing: this split's maps folder is not there")]
        if any(p.is_file() and is_owned(p.name) for p in d.iterdir()):
            return [(MANIFEST, "missing: the folder holds maps files but no manifest")]
        return [(MANIFEST, "missing: not a maps folder")]
    out = []
    if not m.get("complete"):
        out.append(
            (
                MANIFEST,
                f"the build is not complete ({len(m.get('shards', []))}/"
                f"{m.get('num_shards')} shards)",
            )
        )
    for s in m.get("shards", []):
        problem = shard_problem(d, s, full=full)
        if problem:
            out.append((s["file"], problem))
    recorded = m.get("files", {})
    for name in side_files(m):
        rec = recorded.get(name, {})
        problem = checksum.check_file(d / name, rec.get("bytes"), rec.get("sha256"), full=full)
        if problem:
            out.append((name, problem))
    if check_store and m.get("store_fingerprint"):
        problem = store_problem(m)
        if problem:
            out.append(("observations", problem))
    return out


def store_problem(manifest: dict[str, Any], store=None) -> str | None:
    """Why the maps of ``manifest`` do not belong to ``store`` (default: the store they were
    built from, opened), or None when they do or nothing was recorded."""
    want = manifest.get("store_fingerprint")
    if not want:
        return None
    path = manifest.get("inputs", {}).get("observations")
    if store is None:
        if not path or not Path(path).exists():
            return f"the observation store {path} it was built from is gone"
        try:
            store = observations.open_store(path)
        except DataError as e:
            return str(e)
    have = store.fingerprint()
    if have is not None and have != want:
        return (
            f"built from another observation store than {store.path} (fingerprint {want}, "
            f"the store now has {have}: was the world regenerated?); rebuild the maps with "
            "bevbert-jax build-maps ... --overwrite"
        )
    return None
