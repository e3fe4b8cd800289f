"""Where each input of a config lives: the one owner of the data files' names.

Two layouts are read under ``data.root``, told apart by what the root holds:

- **ours** (what ``make-world`` writes; real data placed by the datasets' file names):
  ``ROOT/R2R/R2R_{split}.json``, ``ROOT/connectivity/``, ``ROOT/observations/`` (an array
  store), ``ROOT/REVERIE/BBoxes.json``, ``ROOT/RxR/rxr_{split}_guide.jsonl.gz``;
- **the authors'** (the folder holding ``datasets/`` and ``img_features/`` after the BEVBert
  README's download steps, with the names of their ``configs/*_pretrain.json`` and
  ``map_nav_src/*/parser.py``): annotations under ``datasets/{R2R,REVERIE,RxR}/annotations``
  (pre-training reads ``pretrain_map/`` or ``pretrain/`` JSON lines, fine-tuning and evaluation the
  ``_enc.json`` files, either falls back to the public ``R2R_{split}.json``), connectivity under
  ``datasets/R2R/connectivity``, and four feature files (views, grid patches, depth, semantics)
  that ``bevbert-jax import-features`` converts once into ``ROOT/observations``.

A config key that names a file (``data.annotations``, ``data.connectivity_dir``,
``data.observations``, ``data.objects``, ``data.augmentation``) wins over both. Every stage and
``bevbert-jax check-data`` ask here, so a missing input reads the same everywhere.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

from bevbert_jax.errors import DataError

AUTHORS_MARKERS = ("datasets", "img_features")
AUTHORS_README = "the BEVBert README's download steps (github.com/MarSaKi/VLN-BEVBert)"
CHECK = "bevbert-jax check-data --config CONFIG lists every input"
XLMR_VOCAB = "bert_config/xlm-roberta-base/sentencepiece.bpe.model"  # in the authors' repository
OBJECTS_FILE = "REVERIE/features/obj.avg.top3.min80_vit_base_patch16_224_imagenet.hdf5"
SYNTHETIC_OBJECTS = "REVERIE/objects.hdf5"  # what make-world writes


@dataclasses.dataclass(frozen=True)
class Input:
    """One input: where it may be (first existing wins), the key naming it, what makes it."""

    what: str
    candidates: tuple[Path, ...]
    key: str
    makes: str
    folder: bool = False
    readers: tuple[str, ...] = ()  # annotations: the reader of each candidate

    @property
    def found(self) -> Path | None:
        for p in self.candidates:
            if p.is_dir() if self.folder else p.is_file():
                return p
        return None

    @property
    def reader(self) -> str:
        p = self.found
        return self.readers[self.candidates.index(p)] if p is not None and self.readers else ""

    def missing(self) -> str:
        """The one-line message of a missing input."""
        tried = ", ".join(str(p) for p in self.candidates)
        return f"{self.what}: not found (tried {tried}; {self.key}); {self.makes}. {CHECK}"

    def get(self) -> Path:
        """The path found, or DataError saying what is missing and what makes it."""
        p = self.found
        if p is None:
            raise DataError(self.missing())
        return p


def is_authors(root: str | Path) -> bool:
    """Whether ``root`` is laid out as the authors' downloads (``datasets/`` or
    ``img_features/`` in it)."""
    return any((Path(root) / m).is_dir() for m in AUTHORS_MARKERS)


def dataset_of(cfg) -> str:
    """The dataset whose file names a config reads (the synthetic world's are R2R's)."""
    return "r2r" if str(cfg.data.dataset) == "synthetic" else str(cfg.data.dataset)


def _stage(cfg) -> str:
    return str(cfg.get("stage", "pretrain"))


def reader_for(path: str | Path, dataset: str) -> str:
    """The instruction reader of a file the config names (R2R's come in three forms)."""
    name = Path(path).name
    if dataset == "reverie" and name.endswith((".jsonl", ".jsonl.gz")):
        return "reverie_jsonl"
    if dataset != "r2r":
        return dataset
    if name.endswith((".jsonl", ".jsonl.gz")):
        return "pretrain_jsonl"
    return "r2r_enc" if "_enc" in name else "r2r"


# ---- annotations --------------------------------------------------------------------------------
OUR_ANNOTATIONS: dict[str, tuple[str, ...]] = {  # by reader, first found wins
    "r2r": ("R2R/R2R_{split}.json", "R2R/annotations/R2R_{split}.json"),
    "r2r_enc": ("R2R/R2R_{split}_enc.json", "R2R/annotations/R2R_{split}_enc.json"),
    "prevalent": (
        "R2R/prevalent_aug_{split}_enc.json",
        "R2R/annotations/prevalent_aug_{split}_enc.json",
    ),
    "pretrain_jsonl": (
        "R2R/R2R_{split}_enc.jsonl",
        "R2R/annotations/pretrain_map/R2R_{split}_enc.jsonl",
        "R2R/annotations/pretrain/R2R_{split}_enc.jsonl",
    ),
    "rxr": (
        "RxR/rxr_{split}_guide.jsonl.gz",
        "RxR/rxr_{split}_guide.jsonl",
        "RxR/rxr_{split}_guide_enc_xlmr.jsonl",
        "RxR/annotations/rxr_{split}_guide_enc_xlmr.jsonl",
    ),
    "reverie": (
        "REVERIE/REVERIE_{split}.json",
        "REVERIE/REVERIE_{split}_enc.json",
        "REVERIE/annotations/REVERIE_{split}_enc.json",
    ),
}
_AUTHORS = {  # (pattern, reader) by dataset and stage, first found wins
    ("r2r", "pretrain"): (
        ("datasets/R2R/annotations/pretrain_map/R2R_{split}_enc.jsonl", "pretrain_jsonl"),
        ("datasets/R2R/annotations/R2R_{split}_enc.json", "r2r_enc"),
        ("datasets/R2R/annotations/R2R_{split}.json", "r2r"),
    ),
    ("r2r", "finetune"): (
        ("datasets/R2R/annotations/R2R_{split}_enc.json", "r2r_enc"),
        ("datasets/R2R/annotations/R2R_{split}.json", "r2r"),
    ),
    ("reverie", "pretrain"): (
        ("datasets/REVERIE/annotations/pretrain/REVERIE_{split}_enc.jsonl", "reverie_jsonl"),
        ("datasets/REVERIE/annotations/REVERIE_{split}_enc.json", "reverie"),
        ("datasets/REVERIE/annotations/REVERIE_{split}.json", "reverie"),
    ),
    ("reverie", "finetune"): (
        ("datasets/REVERIE/annotations/REVERIE_{split}_enc.json", "reverie"),
        ("datasets/REVERIE/annotations/REVERIE_{split}.json", "reverie"),
    ),
    ("rxr", "pretrain"): (
        ("datasets/RxR/annotations/pretrain/rxr_{split}_guide_enc_xlmr.jsonl", "rxr"),
        ("datasets/RxR/annotations/rxr_{split}_guide_enc_xlmr.jsonl", "rxr"),
        ("datasets/RxR/annotations/rxr_{split}_guide.jsonl.gz", "rxr"),
    ),
    ("rxr", "finetune"): (
        ("datasets/RxR/annotations/rxr_{split}_guide_enc_xlmr.jsonl", "rxr"),
        ("datasets/RxR/annotations/rxr_{split}_guide.jsonl.gz", "rxr"),
    ),
}
_AUGMENTATION = {  # data.augmentation=prevalent in the authors' layout
    ("r2r", "pretrain"): "datasets/R2R/annotations/pretrain_map/R2R_prevalent_aug_train_enc.jsonl",
    ("r2r", "finetune"): "datasets/R2R/annotations/prevalent_aug_train_enc.json",
}


def annotations(cfg, split: str, stage: str | None = None, dataset: str | None = None) -> Input:
    """The annotation file of ``split`` (the test split's too) for ``stage`` (default: the
    config's; scoring asks for ``finetune``'s, the files the benchmarks' ids come from) and
    ``dataset`` (default: the config's; ``evaluate --dataset`` names another)."""
    d, dataset = cfg.data, dataset or dataset_of(cfg)
    what = f"{split} annotations"
    if d.annotations:
        p = Path(str(d.annotations).format(split=split))
        return Input(
            what,
            (p,),
            "data.annotations",
            "fix --config.data.annotations",
            readers=(reader_for(p, dataset),),
        )
    root = Path(d.root)
    if is_authors(root):
        rows = _AUTHORS[(dataset, stage or _stage(cfg))]
        makes = f"the authors' annotations: {AUTHORS_README}"
    else:
        rows = tuple((pat, dataset) for pat in OUR_ANNOTATIONS[dataset])
        makes = (
            "bevbert-jax make-world --world ROOT (the synthetic world)"
            if str(d.dataset) == "synthetic"
            else f"put the {dataset.upper()} release there (docs/real-data.md)"
        )
    paths = tuple(root / pat.format(split=split) for pat, _ in rows)
    return Input(what, paths, "data.root", makes, readers=tuple(r for _, r in rows))


def augmentation(cfg) -> Input | None:
    """The extra training instructions ``data.augmentation`` asks for (a file, or
    ``prevalent``: the authors' Prevalent file in their layout); None when it asks for none."""
    d, dataset = cfg.data, dataset_of(cfg)
    if not d.augmentation:
        return None
    what = "augmentation"
    if str(d.augmentation) != "prevalent":
        p = Path(str(d.augmentation))
        return Input(
            what,
            (p,),
            "data.augmentation",
            "fix --config.data.augmentation",
            readers=(reader_for(p, dataset),),
        )
    pat = _AUGMENTATION.get((dataset, _stage(cfg)))
    if pat is None or not is_authors(d.root):
        raise DataError(
            f"data.augmentation=prevalent names the authors' R2R Prevalent file, which "
            f"{'is R2R only' if pat is None else 'their layout (datasets/) holds'}; give the "
            "file's path instead"
        )
    p = Path(d.root) / pat
    return Input(
        what,
        (p,),
        "data.augmentation",
        f"the authors' Prevalent file: {AUTHORS_README}",
        readers=(reader_for(p, dataset),),
    )


def bboxes(cfg) -> Input:
    """REVERIE's ``BBoxes.json[.gz]`` (the viewpoints that see each object)."""
    root = Path(cfg.data.root)
    names = ("BBoxes.json.gz", "BBoxes.json")
    if is_authors(root):
        paths = tuple(root / "datasets/REVERIE/annotations" / n for n in names)
        makes = f"the authors' REVERIE annotations: {AUTHORS_README}"
    else:
        paths = tuple(root / "REVERIE" / n for n in names)
        makes = "REVERIE's release (docs/real-data.md)"
    return Input("REVERIE object boxes", paths, "data.root", makes)


def vocabulary(cfg) -> Input | None:
    """RxR's XLM-R sentencepiece model when ``data.vocab`` names none (the authors keep it in
    their repository, which holds ``datasets/`` and ``img_features/``); None for the datasets
    whose default is the packaged BERT-uncased vocabulary."""
    if dataset_of(cfg) != "rxr":
        return None
    root = Path(cfg.data.root)
    return Input(
        "RxR vocabulary (XLM-R's sentencepiece model)",
        (root / XLMR_VOCAB, root / "RxR" / Path(XLMR_VOCAB).name),
        "data.vocab",
        "RxR's encodings are XLM-R ids: set --config.data.vocab to XLM-R base's "
        f"sentencepiece.bpe.model (the authors' repository has it as {XLMR_VOCAB})",
    )


def candidate_angles(cfg) -> Input:
    """The authors' ``scanvp_candview_relangles.json`` (optional: the candidates' directions
    come from the graphs; check-data compares the two, :mod:`bevbert_jax.world.relangles`)."""
    root = Path(cfg.data.root)
    name = "scanvp_candview_relangles.json"
    paths = (
        (root / "datasets/R2R/annotations" / name,)
        if is_authors(root)
        else (root / "R2R" / name, root / "R2R/annotations" / name)
    )
    return Input(
        "candidate directions", paths, "data.root", f"optional, the authors': {AUTHORS_README}"
    )


# ---- graphs, observations, objects ------------------------------------------------------------
def connectivity(cfg) -> Input:
    """The folder of ``{scan}_connectivity.json`` navigation graphs."""
    d = cfg.data
    if d.connectivity_dir:
        return Input(
            "connectivity",
            (Path(d.connectivity_dir),),
            "data.connectivity_dir",
            "fix --config.data.connectivity_dir",
            folder=True,
        )
    root = Path(d.root)
    if is_authors(root):
        return Input(
            "connectivity",
            (root / "datasets/R2R/connectivity",),
            "data.root",
            f"the authors' connectivity: {AUTHORS_README}",
            folder=True,
        )
    makes = (
        "bevbert-jax make-world --world ROOT"
        if str(d.dataset) == "synthetic"
        else "Matterport3DSimulator's connectivity/ folder (docs/real-data.md)"
    )
    return Input("connectivity", (root / "connectivity",), "data.root", makes, folder=True)


def observations(cfg) -> Input:
    """The observation store: an array-store folder (or one HDF5 file ``data.observations``
    names)."""
    d = cfg.data
    if d.observations:
        p = Path(d.observations)
        return Input(
            "observations",
            (p,),
            "data.observations",
            "fix --config.data.observations",
            folder=p.suffix not in (".h5", ".hdf5"),
        )
    root = Path(d.root)
    if is_authors(root):
        makes = "bevbert-jax import-features (from the authors' feature files)"
    elif str(d.dataset) == "synthetic":
        makes = "bevbert-jax make-world --world ROOT"
    else:
        makes = "bevbert-jax import-features, or name the store with --config.data.observations"
    return Input("observations", (root / "observations",), "data.root", makes, folder=True)


def feature_files(cfg) -> dict[str, Input]:
    """The authors' four feature files (``{field: Input}``) that import-features converts;
    empty outside their layout."""
    root = Path(cfg.data.root)
    if not is_authors(root):
        return {}
    clip = int(cfg.model.view_feat_dim) == 512
    views = "clip" if clip else "imagenet"
    grids = ("imagenet", "clip") if dataset_of(cfg) == "reverie" else ("clip", "imagenet")
    how = f"the authors' features: {AUTHORS_README}"
    rows = {
        "view_feats": (
            "view features",
            (f"datasets/R2R/features/pth_vit_base_patch16_224_{views}.hdf5",),
        ),
        "grid_feats": (
            "grid features",
            tuple(f"img_features/vit_b16_224_{g}_patch.hdf5" for g in grids),
        ),
        "depth": ("depth", ("img_features/depth_14x14.hdf5",)),
        "semantics": (
            "semantics",
            ("img_features/semantic_14x14.hdf5", "img_features/semantic41_14x14.hdf5"),
        ),
    }
    return {
        f: Input(what, tuple(root / p for p in pats), "data.root", how)
        for f, (what, pats) in rows.items()
    }


def required_fields(cfg) -> tuple[str, ...]:
    """The observation fields the config's stages read: views, grid features and depth, and
    semantics where pre-training has MSI."""
    msi = _stage(cfg) == "pretrain" and "msi" in tuple(cfg.tasks.names)
    return ("view_feats", "grid_feats", "depth") + (("semantics",) if msi else ())


def objects(cfg) -> Input:
    """REVERIE's object features (HDF5)."""
    d = cfg.data
    if d.get("objects"):
        return Input(
            "object features", (Path(d.objects),), "data.objects", "fix --config.data.objects"
        )
    root = Path(d.root)
    if is_authors(root):
        return Input(
            "object features",
            (root / "datasets" / OBJECTS_FILE,),
            "data.root",
            f"the authors' REVERIE object features: {AUTHORS_README}",
        )
    return Input(
        "object features",
        (root / OBJECTS_FILE, root / SYNTHETIC_OBJECTS),
        "data.root",
        "REVERIE's object features (docs/real-data.md)",
    )


# ---- the data root and its folders ----------------------------------------------------------
def data_paths(config) -> dict[str, Path]:
    """The data folders a config points at (``data.*``, else where this module puts them under
    the root)."""
    d = config.data
    root = Path(d.root)
    return dict(
        root=root,
        connectivity=connectivity(config).candidates[0],
        observations=observations(config).candidates[0],
        maps=Path(d.maps_dir) if d.maps_dir else root / default_maps_name(d.dataset),
    )


def default_maps_name(dataset: str) -> str:
    """The maps folder's name under the data root: ``maps`` for R2R-style instructions (the
    synthetic world's default, R2R), ``maps_<dataset>`` for the others, so that one world's
    REVERIE and R2R maps do not collide."""
    return "maps" if str(dataset) in ("synthetic", "r2r") else f"maps_{dataset}"


def data_root_hint(root: str | os.PathLike) -> str:
    """What to do about a data root that does not exist (for error messages)."""
    root = Path(root)
    where = "" if root.is_absolute() else f" (relative to the current folder {Path.cwd()})"
    state = "is a file, not a folder" if root.exists() else "does not exist"
    return (
        f"data root {root}{where} {state}; point at one with "
        "--config.data.root=DIR, or make the synthetic world there with "
        f"bevbert-jax make-world --world {root}"
    )


def check_data_root(root: str | os.PathLike) -> Path:
    """``root`` as a Path if it is a folder; else DataError with :func:`data_root_hint`."""
    root = Path(root)
    if not root.is_dir():
        raise DataError(data_root_hint(root))
    return root
