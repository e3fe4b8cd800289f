"""``bevbert-jax make-skyboxes``: a synthetic world's skyboxes in Matterport's layout.

::

    bevbert-jax make-skyboxes --world W [--scans DIR] [--scan ID ...] [--size 256] [--no-progress]

Writes ``DIR/{scan}/matterport_skybox_images/{vp}_skybox_small.jpg`` and
``{vp}_skybox_depth_small.png`` (default ``DIR`` = ``W/scans``), the files
``extract-features`` reads; viewpoints whose two files exist are kept.
"""

from __future__ import annotations

from pathlib import Path

from bevbert_jax.cli.common import add_no_progress, positive_int, writable_dir
from bevbert_jax.errors import DataError


def add_arguments(p) -> None:
    p.add_argument("--world", required=True, help="a synthetic world folder (make-world)")
    p.add_argument("--scans", default=None, help="scans folder to write (default: WORLD/scans)")
    p.add_argument("--scan", action="append", default=None, help="only this scan (repeatable)")
    p.add_argument("--size", type=positive_int, default=256, help="face side in pixels (256)")
    add_no_progress(p)


def run(args) -> int:
    from bevbert_jax.synthetic import skyboxes  # lazy: start-up

    world = Path(args.world)
    if not (world / "world.json").is_file():
        raise DataError(
            f"--world {world} is not a synthetic world (no world.json); make-world first"
        )
    out = writable_dir("--scans", Path(args.scans) if args.scans else world / "scans")
    counts = skyboxes.write_skyboxes(
        world, out, scans=args.scan, size=args.size, progress=not args.no_progress
    )
    print(f"{out}: {counts['written']} skyboxes written, {counts['kept']} already there")
    return 0
