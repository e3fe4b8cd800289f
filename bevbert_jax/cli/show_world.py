"""``bevbert-jax show-world --world DIR --scan S --out house.png``: draw one house of a synthetic
world.

The picture shows the floor plan (rooms, walls, doors, furniture coloured by mpcat40 class), the
navigation graph and one expert path with its instruction (the first R2R path of the scan in
the first split that has one, or ``--path-id``).
"""

from __future__ import annotations

import json
from pathlib import Path

from bevbert_jax import fileio
from bevbert_jax.cli.common import (
    image_out,
    nonnegative_int,
    positive_int,
)
from bevbert_jax.errors import DataError

SPLITS = ("train", "val_seen", "val_unseen")


def add_arguments(p) -> None:
    p.add_argument("--world", default=None, help="a world folder, written by make-world")
    p.add_argument("--scan", required=True, help="scan id, e.g. syn0000")
    p.add_argument(
        "--out",
        default="house.png",
        help="image to write, .png/.pdf/.svg/.jpg by its suffix (default house.png)",
    )
    p.add_argument("--path-id", type=nonnegative_int, default=None, help="R2R path_id to draw")
    p.add_argument("--dpi", type=positive_int, default=110, help="dots per inch (default 110)")


def find_path(world: Path, scan: str, path_id: int | None = None) -> dict | None:
    """The R2R record to draw: ``path_id`` if given, else the scan's first path."""
    for split in SPLITS:
        f = world / "R2R" / f"R2R_{split}.json"
        if not f.is_file():
            continue
        for rec in json.loads(f.read_text()):
            if rec["scan"] == scan and (path_id is None or rec["path_id"] == path_id):
                return {**rec, "split": split}
    if path_id is not None:
        raise DataError(
            f"no R2R path {path_id} of scan {scan} under {world}/R2R; pick a "
            "path_id of that scan or leave --path-id out"
        )
    return None


def run(args) -> int:
    import matplotlib  # lazy: start-up

    matplotlib.use("Agg")
    from bevbert_jax import synthetic  # lazy: start-up
    from bevbert_jax.synthetic import plot as synthetic_plot  # lazy: start-up

    if args.world is None:
        raise DataError("say which world to draw: --world DIR (a folder make-world wrote)")
    out, fmt = image_out("--out", args.out)
    world = Path(args.world)
    if not world.is_dir():
        raise DataError(
            f"world folder {world} does not exist; make one with bevbert-jax "
            f"make-world --world {world}"
        )
    house = synthetic.load_floorplan(world, args.scan)
    rec = find_path(world, args.scan, args.path_id)
    title = (
        f"{args.scan}: {len(house.rooms)} rooms, {len(house.vp_ids)} viewpoints, "
        f"{len(house.edges)} edges"
    )
    if rec:
        title += (
            f" | {rec['split']} path {rec['path_id']} ({len(rec['path']) - 1} edges, "
            f"{rec['distance']:.1f} m)"
        )
    fig = synthetic_plot.draw_house(
        house,
        path=rec["path"] if rec else None,
        title=title,
        instruction=rec["instructions"][0] if rec else "",
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = fileio.tmp_path(out)
    fig.savefig(tmp, dpi=args.dpi, bbox_inches="tight", format=fmt)
    fileio.commit(tmp, out)
    print(f"wrote {out}")
    return 0
