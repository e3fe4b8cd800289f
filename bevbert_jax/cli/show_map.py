"""``bevbert-jax show-map``: a built sample's metric map beside its topo map, as a PNG.

::

    bevbert-jax show-map --maps DIR [--split train] [--index 0] [--out map.png]

The drawing is :func:`bevbert_jax.maps.plot.render`.
"""

from __future__ import annotations


def add_arguments(p) -> None:
    p.add_argument("--maps", required=True,
                   help="maps folder written by build-maps (the split's folder, or its parent "
                        "with --split)")
    p.add_argument("--split", default=None, help="split subfolder of --maps, e.g. train")
    p.add_argument("--index", type=int, default=0, help="sample index")
    p.add_argument("--out", default=None, help="PNG path (default: map_{index}.png)")
    p.add_argument("--observations", default=None,
                   help="observation store (default: the one the maps were built from)")


def run(args) -> int:
    from bevbert_jax.errors import DataError
    from bevbert_jax.maps import dataset
    from bevbert_jax.maps.plot import render

    store = None
    if args.observations:
        from bevbert_jax.world import observations

        store = observations.open_store(args.observations)
    ds = dataset.open_maps(args.maps, store, split=args.split)
    if not 0 <= args.index < len(ds):
        raise DataError(f"--index {args.index} is outside the {len(ds)} samples of {ds.directory}")
    out = render(ds, args.index, args.out or f"map_{args.index}.png")
    print(f"wrote {out}")
    return 0
