"""``bevbert-jax show-map``: a built sample's metric map beside its topo map, as an image.

::

    bevbert-jax show-map --maps DIR [--split train] [--index 0] [--out map.png]

``--maps`` is a split's folder (``workdirs/maps/train``) or the folder ``build-maps --maps`` made
(``workdirs/maps``) with ``--split``. The image's format is the one ``--out``'s suffix names
(.png, .pdf, .svg, or .jpg with Pillow). The drawing is :func:`bevbert_jax.maps.plot.render`.
"""

from __future__ import annotations

from pathlib import Path

from bevbert_jax.cli.common import image_out
from bevbert_jax.errors import DataError

MANIFEST = "manifest.json"  # bevbert_jax.maps.records.MANIFEST, without importing numpy


def add_arguments(p) -> None:
    p.add_argument(
        "--maps",
        required=True,
        help="maps folder written by build-maps (the split's folder, or its parent with --split)",
    )
    p.add_argument("--split", default=None, help="split subfolder of --maps, e.g. train")
    p.add_argument("--index", type=int, default=0, help="sample index")
    p.add_argument(
        "--out",
        default=None,
        help="image path, .png/.pdf/.svg/.jpg by its suffix (default: map_{index}.png)",
    )
    p.add_argument(
        "--observations",
        default=None,
        help="observation store (default: the one the maps were built from)",
    )


def splits_in(folder: Path) -> list[str]:
    """The split subfolders (with a manifest) of a folder ``build-maps --maps`` made."""
    if not folder.is_dir():
        return []
    return sorted(d.name for d in folder.iterdir() if (d / MANIFEST).is_file())


def maps_folder(maps: str, split: str | None) -> Path:
    """The split folder that ``--maps`` / ``--split`` name, or a DataError saying which exist."""
    d = Path(maps)
    if not d.exists():
        raise DataError(
            f"--maps {d} does not exist; build maps with bevbert-jax build-maps "
            f"--config CONFIG --maps {d}"
        )
    if (d / MANIFEST).is_file():
        if split is not None and split != d.name:
            held = splits_in(d.parent)
            if split in held:
                return d.parent / split
            raise DataError(
                f"--maps {d} is a split's folder and --split {split} names another; "
                f"leave --split out or give the folder that holds {split!r}"
            )
        return d
    held = splits_in(d)
    if split is not None:
        if split in held:
            return d / split
        if held:
            raise DataError(
                f"--maps {d} holds no split {split!r}; it holds "
                f"{', '.join(held)} (--split {held[0]})"
            )
    elif held:
        raise DataError(
            f"--maps {d} holds the splits {', '.join(held)}; pick one with "
            f"--split {held[0]} (or --maps {d / held[0]})"
        )
    raise DataError(
        f"--maps {d} is not a maps folder (no {MANIFEST}, and no split folders "
        "with one); run bevbert-jax build-maps --maps DIR first"
    )


def run(args) -> int:
    from bevbert_jax.maps import dataset  # lazy: start-up
    from bevbert_jax.maps.plot import render  # lazy: start-up

    out, fmt = image_out("--out", args.out or f"map_{args.index}.png")
    folder = maps_folder(args.maps, args.split)
    store = None
    if args.observations:
        from bevbert_jax.world import observations  # lazy: start-up

        store = observations.open_store(args.observations)
    ds = dataset.open_maps(folder, store)
    if not 0 <= args.index < len(ds):
        raise DataError(
            f"--index {args.index} is outside the {len(ds)} samples of {ds.directory}"
            f" (0..{len(ds) - 1})"
        )
    out = render(ds, args.index, out, fmt=fmt)
    print(f"wrote {out}")
    return 0
