"""Every input a config's stages need, looked at: found or missing, what it holds, what makes it.

``bevbert-jax check-data`` prints :func:`survey` as a table; the inputs come from
:mod:`bevbert_jax.world.layout`, so the table and the stages agree on every file name.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from bevbert_jax import batch
from bevbert_jax.errors import DataError
from bevbert_jax.world import instructions, layout, observations, relangles, scenes
from bevbert_jax.world import objects as objects_lib


@dataclasses.dataclass
class Row:
    what: str
    path: str
    status: str  # "found" | "missing" | "optional" | "made" (made by a command when absent)
    holds: str = ""
    note: str = ""

    @property
    def bad(self) -> bool:
        return self.status == "missing" or self.note.startswith("bad:")


class _Ids:
    """A tokenizer stand-in: the survey counts instructions and viewpoints, not tokens."""

    def encode_batch(self, texts, max_len=None):
        return [[] for _ in texts]


def splits_of(cfg) -> list[str]:
    """The splits the config's stages read (training, validation, evaluation)."""
    d = cfg.data
    names = (
        list(d.train_splits) + list(d.val_splits) + list(cfg.eval.splits if "eval" in cfg else ())
    )
    return list(dict.fromkeys(str(s) for s in names))


def _row(inp: layout.Input, required: bool = True) -> Row:
    p = inp.found
    if p is not None:
        return Row(inp.what, str(p), "found")
    return Row(
        inp.what,
        str(inp.candidates[0]),
        "missing" if required else "optional",
        note=f"made by: {inp.makes}",
    )


def survey(cfg, *, with_test: bool = True) -> list[Row]:
    """One row per input; a row's ``note`` starting ``bad:`` is a found file that is unusable."""
    rows: list[Row] = []
    conn = layout.connectivity(cfg)
    r = _row(conn)
    graphs = None
    if conn.found is not None:
        graphs = scenes.Scenes(conn.found)
        r.holds = f"{len(graphs)} scans"
        if not len(graphs):
            r.note = "bad: no {scan}_connectivity.json in it"
    rows.append(r)

    ann_rows, wanted = _annotation_rows(cfg, graphs, with_test)
    rows += ann_rows
    rows += _observation_rows(cfg, wanted)
    if batch.sizes(cfg)["O"]:
        rows.append(objects_row(cfg))
    if layout.dataset_of(cfg) == "reverie":
        rows.append(_row(layout.bboxes(cfg)))
    angles = layout.candidate_angles(cfg)
    if angles.found is not None:
        rows.append(_angles_row(angles, graphs))
    return rows


def _angles_row(inp: layout.Input, graphs) -> Row:
    """The authors' candidate directions against the graphs' (read, not used: they agree)."""
    r = _row(inp, required=False)
    try:
        table = relangles.read(inp.found)
    except DataError as e:
        r.note = f"bad: {e}"
        return r
    if graphs is None:
        r.holds = f"{len(table)} viewpoints (no graphs to compare with)"
        return r
    a = relangles.compare(table, graphs)
    r.holds = a.summary()
    if a.pairs and a.same_view < a.pairs:
        r.note = (
            "the stages use the graphs' directions; the file differs from them where it "
            "says (docs/real-data.md)"
        )
    return r


def _annotation_rows(cfg, graphs, with_test: bool) -> tuple[list[Row], dict[str, set]]:
    """The annotation files' rows, and every viewpoint of each scan they walk (the maps read
    every viewpoint of a walked scan, not only the paths')."""
    rows: list[Row] = []
    wanted: dict[str, set] = {}  # scan -> viewpoints the annotations walk or start at
    tests = ["test"] if with_test else []
    for split in splits_of(cfg) + [t for t in tests if t not in splits_of(cfg)]:
        inp = layout.annotations(cfg, split)
        r = _row(inp, required=split != "test")
        if inp.found is not None:
            _look_at_annotations(r, inp, graphs, wanted)
        rows.append(r)
    aug = layout.augmentation(cfg)
    if aug is not None:
        r = _row(aug)
        if aug.found is not None:
            _look_at_annotations(r, aug, graphs, wanted)
        rows.append(r)
    if graphs is not None:
        wanted = {s: set(graphs[s].ids) for s in wanted if s in graphs}
    return rows, wanted


def walked_viewpoints(cfg) -> dict[str, set]:
    """scan -> every viewpoint of the scans the config's annotations (the test split's too,
    where present) walk: the viewpoints the features must cover."""
    conn = layout.connectivity(cfg)
    graphs = scenes.Scenes(conn.found) if conn.found is not None else None
    return _annotation_rows(cfg, graphs, with_test=True)[1]


def store_problem(store, need, wanted: dict, cfg) -> str:
    """What makes an opened observation store unusable for ``cfg`` ('' when nothing): a
    required field absent, a feature width other than the model's, viewpoints of ``wanted``
    absent. Raises DataError where the store cannot be read."""
    spec = store.fields
    lacking = [f for f in need if f not in spec]
    if lacking:
        return f"no {', '.join(lacking)}"
    widths = {
        "view_feats": int(cfg.model.view_feat_dim),
        "grid_feats": int(cfg.model.grid_feat_dim),
    }
    for f, want in widths.items():
        if f in spec and (spec[f][0][-1] < want if f == "view_feats" else spec[f][0][-1] != want):
            return f"{f} are {spec[f][0][-1]} wide, model.{f[:4]}_feat_dim is {want}"
    keys = set(store.keys())
    gaps = sorted((s, v) for s, vps in wanted.items() for v in vps if (s, v) not in keys)
    if gaps:
        s, v = gaps[0]
        return f"lacks {len(gaps)} viewpoints of the annotations, e.g. {s}_{v}"
    return ""


def objects_row(cfg) -> Row:
    """The object-feature file's row: viewpoints with objects, and its first dataset read with
    the model's widths (``model.obj_feat_dim`` + ``model.obj_prob_size`` columns)."""
    inp = layout.objects(cfg)
    r = _row(inp)
    if inp.found is None:
        return r
    store = objects_lib.H5ObjectStore(
        inp.found, int(cfg.model.obj_feat_dim), int(cfg.model.obj_prob_size)
    )
    try:
        keys = store.keys()
        r.holds = f"{len(keys)} viewpoints with objects"
        if keys:
            store.get(*keys[0])
    except DataError as e:
        r.note = f"bad: {e}"
    finally:
        store.close()
    return r


def _look_at_annotations(r: Row, inp: layout.Input, graphs, wanted: dict) -> None:
    try:
        items = instructions.load_annotations(
            inp.found, dataset=inp.reader, tokenizer=_Ids(), max_len=None
        )
    except DataError as e:
        r.note = f"bad: {e}"
        return
    scans = {it.scan for it in items}
    r.holds = f"{len(items)} instructions, {len(scans)} scans ({inp.reader})"
    for it in items:
        wanted.setdefault(it.scan, set()).update(it.path)
    if graphs is not None:
        lacking = sorted(s for s in scans if s not in graphs)
        if lacking:
            r.note = f"bad: {len(lacking)} scans without connectivity, e.g. {lacking[0]}"


def _observation_rows(cfg, wanted: dict) -> list[Row]:
    need = layout.required_fields(cfg)
    obs = layout.observations(cfg)
    files = layout.feature_files(cfg)
    rows = []
    if obs.found is not None:
        rows.append(
            _store_row(Row(obs.what, str(obs.found), "found"), obs.found, need, wanted, cfg)
        )
    elif files and all(files[f].found for f in need):
        rows.append(
            Row(obs.what, str(obs.candidates[0]), "made", note=f"made by: {obs.makes}, once")
        )
    else:
        rows.append(_row(obs, required=not files))
    if obs.found is None or files:
        for f, inp in files.items():
            r = _row(inp, required=f in need and obs.found is None)
            if inp.found is not None:
                _store_row(r, inp.found, (f,), wanted, cfg, field=f)
            rows.append(r)
    return rows


def _store_row(r: Row, path: Path, need, wanted: dict, cfg, field: str | None = None) -> Row:
    try:
        store = observations.open_store(path, **({"field": field} if field else {}))
        spec = store.fields
        r.holds = f"{len(store.keys())} viewpoints; " + ", ".join(
            f"{f} {list(s)} {str(d)}" for f, (s, d) in spec.items()
        )
        problem = store_problem(store, need, wanted, cfg)
    except DataError as e:
        problem = str(e)
    if problem:
        r.note = f"bad: {problem}"
    return r


def format_table(rows: list[Row]) -> str:
    """A plain-text table, one line per input (the note on the line below when there is one)."""
    w = max(len(r.what) for r in rows)
    lines = []
    for r in rows:
        lines.append(f"{r.what:<{w}}  {r.status:<8}  {r.path}")
        for extra in (r.holds, r.note):
            if extra:
                lines.append(f"{'':<{w}}  {'':<8}  {extra}")
    return "\n".join(lines)
