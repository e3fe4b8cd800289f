"""``bevbert-jax extract-features``: Matterport skyboxes -> our observation store, no simulator.

::

    bevbert-jax extract-features --weights ViT-B-16.pt [--encoder clip-vit-b16]
        [--grid-weights FILE --grid-encoder NAME] [--scans DIR] [--connectivity DIR]
        [--observations DIR] [--semantics FILE_OR_STORE] [--scan ID ...] [--batch 2]
        [--view-size 480x640] [--view-vfov 60] [--skybox auto|small|full] [--dtype auto]
        [--shard-size 1024] [--hdf5 DIR] [--no-progress] [--config CONFIG]

``--scans`` is the folder of Matterport's scans (``{scan}/matterport_skybox_images/``; default
``{data.root}/scans``), ``--connectivity`` the graphs (default: the config's), ``--observations``
the store to write (default: where the config's stages read it). The grid encoder defaults to
the view encoder. ``--hdf5 DIR`` also writes the store in the authors' HDF5 layout, under
their file names. See docs/features.md.
"""

from __future__ import annotations

from pathlib import Path

from bevbert_jax.cli.common import add_config, add_no_progress, positive_int, writable_dir
from bevbert_jax.config import load as config_lib
from bevbert_jax.errors import DataError

ENCODER_NAMES = ("clip-vit-b16", "open-clip-vit-b16", "imagenet-vit-b16")  # models.vit.ENCODERS


def add_arguments(p) -> None:
    add_config(p, "config file[:variant] naming the data (connectivity, store folder)")
    p.add_argument("--weights", required=True, help="view encoder weights (.pt, .pth, .bin, .npz)")
    p.add_argument("--encoder", default="clip-vit-b16", choices=ENCODER_NAMES)
    p.add_argument("--grid-weights", default=None, help="grid encoder weights (default: --weights)")
    p.add_argument("--grid-encoder", default=None, choices=ENCODER_NAMES)
    p.add_argument("--scans", default=None, help="Matterport scans folder (default: {root}/scans)")
    p.add_argument("--connectivity", default=None, help="connectivity folder (default: config's)")
    p.add_argument("--observations", default=None, help="store folder to write")
    p.add_argument(
        "--semantics", default=None, help="semantics to copy: the authors' HDF5 or a store"
    )
    p.add_argument("--scan", action="append", default=None, help="only this scan (repeatable)")
    p.add_argument("--batch", type=positive_int, default=2, help="viewpoints per device per step")
    p.add_argument("--view-size", default="480x640", help="HxW of the 36 views (480x640)")
    p.add_argument("--view-vfov", type=float, default=60.0, help="vertical FOV of the 36 views")
    p.add_argument(
        "--skybox",
        default="auto",
        choices=("auto", "small", "full"),
        help="the simulator's _skybox_small.jpg strips (small), Matterport's six _sami.jpg "
        "faces (full), or the strip where there is one (auto)",
    )
    p.add_argument("--dtype", default="auto", choices=("auto", "float32", "bfloat16"))
    p.add_argument("--shard-size", type=positive_int, default=1024, help="viewpoints per shard")
    p.add_argument(
        "--hdf5", default=None, help="also write the authors' HDF5 files into this folder"
    )
    add_no_progress(p)


def _size(text: str) -> tuple[int, int]:
    try:
        h, w = (int(x) for x in text.lower().split("x"))
        if h > 0 and w > 0:
            return h, w
    except ValueError:
        pass
    raise DataError(f"--view-size {text!r}: give HEIGHTxWIDTH, e.g. 480x640")


def run(args) -> int:
    import jax  # lazy: start-up
    import jax.numpy as jnp

    from bevbert_jax import parallel
    from bevbert_jax.features import encode, extract, render
    from bevbert_jax.world import observations
    from bevbert_jax.world.layout import data_paths

    parallel.initialize_distributed()  # several hosts: before anything touches a device
    cfg = config_lib.load_config(args.config, args.config_overrides)
    root = Path(cfg.data.root)
    scans_dir = Path(args.scans) if args.scans else root / "scans"
    if not scans_dir.is_dir():
        raise DataError(
            f"--scans {scans_dir} does not exist; pass the folder holding "
            "{scan}/matterport_skybox_images/ (docs/features.md)"
        )
    conn = Path(args.connectivity) if args.connectivity else data_paths(cfg)["connectivity"]
    out = Path(args.observations) if args.observations else data_paths(cfg)["observations"]
    writable_dir("--observations", out)
    h, w = _size(args.view_size)
    pano = render.ViewSpec(h, w, float(args.view_vfov), render.PANO_VIEWS.views)
    dtype = args.dtype
    if dtype == "auto":
        dtype = "float32" if jax.default_backend() == "cpu" else "bfloat16"
    dt = jnp.bfloat16 if dtype == "bfloat16" else jnp.float32
    grid_w = args.grid_weights or args.weights
    grid_name = args.grid_encoder or args.encoder
    view_enc = encode.Encoder(args.encoder, args.weights, dt)
    same = (grid_name, Path(grid_w).resolve()) == (args.encoder, Path(args.weights).resolve())
    grid_enc = view_enc if same else encode.Encoder(grid_name, grid_w, dt)
    sem = observations.open_store(args.semantics) if args.semantics else None
    if sem is not None and "semantics" not in sem.fields:
        raise DataError(f"--semantics {args.semantics} holds no semantics field")
    attrs = extract.store_attrs(
        view_enc, grid_enc, args.weights, grid_w, pano, args.skybox,
        Path(args.semantics).name if args.semantics else None,
    )  # fmt: skip
    attrs["dtype"] = dtype
    names = _authors_names(view_enc, grid_enc, sem is not None)
    hdf5 = writable_dir("--hdf5", args.hdf5) if args.hdf5 else None
    taken = [n for n in names.values() if hdf5 is not None and (hdf5 / n).exists()]
    if taken:  # before hours of extraction, not after
        raise DataError(f"--hdf5 {hdf5}: {taken[0]} exists; remove it or give another folder")
    counts = extract.extract_features(
        scans_dir,
        conn,
        out,
        view_enc,
        grid_enc,
        attrs,
        scans=args.scan,
        semantics=sem,
        batch_per_device=args.batch,
        pano=pano,
        source=args.skybox,
        shard_size=args.shard_size,
        progress=not args.no_progress,
    )
    if hdf5 is not None and jax.process_index() == 0:  # the merged store is whole on process 0
        files = observations.write_authors_files(
            observations.open_store(out), hdf5, names, progress=not args.no_progress
        )
        print(f"{hdf5}: {', '.join(p.name for p in files)}")
    print(
        f"{out}: {counts['written']} viewpoints extracted, {counts['kept']} already there "
        f"(views {view_enc.name} {view_enc.view_dim}-d, grid {grid_enc.name} "
        f"{grid_enc.cfg.width}-d, {dtype}, {len(jax.local_devices())} device(s)); train on it "
        f"with --config.data.observations={out} --config.model.view_feat_dim="
        f"{view_enc.view_dim} --config.model.grid_feat_dim={grid_enc.cfg.width}"
    )
    return 0


def _authors_names(view_enc, grid_enc, semantics: bool) -> dict[str, str]:
    """The authors' file names of each field (layout.feature_files reads them back)."""
    family = {"clip": "clip", "timm": "imagenet"}
    names = {
        "view_feats": f"pth_vit_base_patch16_224_{family[view_enc.cfg.family]}.hdf5",
        "grid_feats": f"vit_b16_224_{family[grid_enc.cfg.family]}_patch.hdf5",
        "depth": "depth_14x14.hdf5",
    }
    if semantics:
        names["semantics"] = "semantic_14x14.hdf5"
    return names
