"""Data preparation: the inputs every stage needs, made where absent, in one place.

The stages (pre-training, fine-tuning, the demo) and the benchmarks call these before their
first step: :func:`ensure_world` makes the built-in synthetic world when the config asks for it
(``data.make_world``) and, in the authors' layout, converts their feature files once into our
observation store (:func:`import_features`, also ``bevbert-jax import-features``);
:func:`prepare_maps` builds (or resumes, or repairs) the maps of every train and validation
split. Real datasets are not made here: a missing one is an error that names it.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import jax
from jax.experimental import multihost_utils

from bevbert_jax import fileio, locks
from bevbert_jax.config import load as config_lib
from bevbert_jax.errors import DataError
from bevbert_jax.maps import build, dataset
from bevbert_jax.synthetic import generate
from bevbert_jax.world import layout, observations, tokenizers


def prepare_maps(cfg, *, progress: bool = True, say: Callable[[str], None] = print) -> dict:
    """The maps datasets of every train and validation split, made first where absent.

    Returns:
      ``{split: MapsDataset}`` for ``data.train_splits + eval.splits``.
    """
    paths = layout.data_paths(cfg)
    ensure_world(cfg, progress=progress, say=say)
    out = {}
    splits = list(dict.fromkeys(list(cfg.data.train_splits) + list(cfg.eval.splits)))
    for split in splits:
        folder = paths["maps"] / split
        done = _complete(folder)
        if not done:
            say(f"building the {split} maps in {folder}")
        build.build_maps(  # waits for another run building them, then has nothing to do
            cfg,
            folder,
            split=split,
            progress=progress and not done,
            log=say if not done else None,
            wait=True,
        )
        out[split] = dataset.open_maps(folder)
    return out


def _make_world(cfg, root: Path, progress: bool, say: Callable[[str], None]) -> None:
    if root.exists() and any(root.iterdir()):
        raise DataError(
            f"data.root={str(root)!r} exists but holds no synthetic world "
            "(no world.json); point --config.data.root at a world, or at a new "
            "folder where the world is made"
        )
    say(f"making the synthetic world in {root} (absent)")
    houses = len(generate.house_tasks(cfg.world))
    generate.make_world(
        cfg, root, workers=generate.default_workers(houses), progress=progress, log=say
    )


def ensure_world(cfg, *, progress: bool = True, say: Callable[[str], None] = print) -> None:
    """Makes the synthetic world at ``data.root`` when the config asks for it (``data.make_world``)
    and it is absent; refuses a missing data root, or a folder there that holds something else.
    Pre-training and fine-tuning share it."""
    root = layout.data_paths(cfg)["root"]
    if bool(cfg.data.make_world) and not (root / "world.json").is_file():
        # another run making this world is waited for; then there is nothing to make
        with locks.hold(root, "make-world", say=say, wait=True):
            if not (root / "world.json").is_file():
                _make_world(cfg, root, progress, say)
    elif not root.exists():
        raise DataError(
            f"data.root={str(root)!r} does not exist; point --config.data.root at "
            "the dataset's folder (see README: where real data goes)"
        )
    elif bool(cfg.data.make_world):
        for line in world_differences(cfg, root):
            say(line)
        if (
            str(cfg.data.vocab) == tokenizers.CORPUS
            and not (root / tokenizers.CORPUS_VOCAB).exists()
        ):
            say(
                f"writing the world's word pieces to {root / tokenizers.CORPUS_VOCAB} (a world "
                "made before make-world wrote them)"
            )
            generate.write_vocab(root)
    ensure_observations(cfg, progress=progress, say=say)


def world_differences(cfg, root: Path) -> list[str]:
    """One note for a synthetic world at ``root`` made with other ``world`` settings than the
    config's (an older default, e.g. fewer validation paths): the world is used as it was
    made, and the note says how to make it anew. Nothing where it matches or is unreadable."""
    try:
        made = json.loads((root / "world.json").read_text()).get("config", {})
    except (OSError, ValueError, AttributeError):
        return []
    want = config_lib.to_json_dict(cfg.world)
    diff = [
        f"world.{k}={made[k]!r} (the config: {v!r})"
        for k, v in want.items()
        if k in made and made[k] != v
    ]
    if not diff:
        return []
    return [
        f"note: the world at {root} was made with {', '.join(diff)}; it is used as made. "
        f"To use the config's settings, make it again (bevbert-jax make-world --world {root} "
        "--overwrite) or run in a new folder"
    ]


def ensure_observations(cfg, *, progress: bool = True, say: Callable[[str], None] = print) -> None:
    """In the authors' layout, converts their feature files into the observation store the
    first time a stage needs it (their gzip HDF5 is slow to read on every step)."""
    if cfg.data.observations or not layout.is_authors(cfg.data.root):
        return
    if layout.observations(cfg).found is None:
        out = layout.observations(cfg).candidates[0]
        if jax.process_count() > 1:  # processes converting into one folder at once would clash
            raise DataError(
                f"{out} is absent: convert the authors' feature files once before a "
                "multi-process run: bevbert-jax import-features --config CONFIG "
                f"--config.data.root={cfg.data.root}"
            )
        say(
            f"converting the authors' feature files into {out} "
            "(once; bevbert-jax import-features does it alone)"
        )
        import_features(cfg, progress=progress, say=say, wait=True)


def import_features(
    cfg,
    out: str | Path | None = None,
    *,
    shard_size: int = 1024,
    progress: bool = True,
    say: Callable[[str], None] = print,
    wait: bool = False,
) -> Path:
    """Converts the authors' feature files (:func:`bevbert_jax.world.layout.feature_files`)
    into an array store at ``out`` (default: the config's observations folder); an interrupted
    conversion resumes; with ``wait``, another process converting into ``out`` is waited for
    instead of refused. Returns the store's folder."""
    sources = layout.feature_files(cfg)
    if not sources:
        raise DataError(
            f"data.root={cfg.data.root!r} is not the authors' layout (no datasets/ or "
            "img_features/ in it): import-features reads their feature files from there"
        )
    need = layout.required_fields(cfg)
    for f, inp in sources.items():
        if f in need and inp.found is None:
            raise DataError(inp.missing())
    found = {f: inp.found for f, inp in sources.items() if inp.found is not None}
    out = Path(out) if out else layout.observations(cfg).candidates[0]
    with locks.hold(out, "import-features", say=say, wait=wait):
        if out.exists() and not (out / "manifest.json").is_file() and any(out.iterdir()):
            raise DataError(
                f"{out} exists and is not an observation store; pass another folder "
                "(import-features --observations DIR, then --config.data.observations=DIR)"
            )
        store = observations.open_store(found, feat_dim=int(cfg.model.view_feat_dim))
        _check_feature_files(cfg, found)
        if (out / "manifest.json").is_file():
            have = observations.open_store(out, allow_incomplete=True)
            if set(found) <= set(have.fields) and set(store.keys()) <= set(have.keys()):
                say(
                    f"{out}: already holds every viewpoint of {', '.join(found)}; "
                    "nothing to convert"
                )
                return out
        need = observations.viewpoint_bytes(store.fields) * len(store.keys())
        try:
            with fileio.no_space_is_one_line(out, "the observation store", need):
                done = observations.copy_store(store, out, shard_size=shard_size, progress=progress)
        except PermissionError as e:
            raise DataError(
                f"cannot write the observation store {out} ({e.strerror}); convert "
                "elsewhere: bevbert-jax import-features --observations DIR, then "
                "--config.data.observations=DIR"
            ) from None
        say(
            f"{out}: {len(done)} viewpoints of {', '.join(found)} "
            f"from {', '.join(p.name for p in found.values())}"
        )
        return out


def _check_feature_files(cfg, found: dict) -> None:
    """Refuses feature files that check-data calls unusable (a width other than the model's,
    viewpoints the annotations walk absent), naming the file, before anything is written."""
    from bevbert_jax.world import survey  # lazy: reads every annotation file

    wanted = survey.walked_viewpoints(cfg)
    for f, path in found.items():
        with observations.open_store(path, field=f, feat_dim=int(cfg.model.view_feat_dim)) as one:
            problem = survey.store_problem(one, (f,), wanted, cfg)
        if problem:
            raise DataError(
                f"{path}: {problem}; import-features converts nothing from it (check-data "
                "lists every input the config needs)"
            )


def prepare_maps_once(cfg, lead: bool, say: Callable[[str], None]) -> dict:
    """:func:`prepare_maps` by process 0 first, the others after it (a barrier), so that
    processes sharing a filesystem do not write the same world and maps at once; on a host
    without process 0's files the others then make their own (the same, deterministic)."""
    if jax.process_count() == 1:
        return prepare_maps(cfg, progress=bool(cfg.log.progress), say=say)

    if lead:
        datasets = prepare_maps(cfg, progress=bool(cfg.log.progress), say=say)
    multihost_utils.sync_global_devices("bevbert_jax.prepare_maps")
    if not lead:
        datasets = prepare_maps(cfg, progress=False, say=say)
    return datasets


def _complete(folder: Path) -> bool:
    try:
        return bool(json.loads((folder / "manifest.json").read_text()).get("complete"))
    except (OSError, ValueError):
        return False
