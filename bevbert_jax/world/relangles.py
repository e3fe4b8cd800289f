"""The authors' candidate directions (``scanvp_candview_relangles.json``), read and checked
against the ones the project derives from the navigation graphs.

The file (``datasets/R2R/annotations/`` of the authors' download, made with the simulator) maps
``"{scan}_{vp}"`` to ``{candidate vp: [view, d, heading offset, elevation offset]}``: the
panorama view (0..35) in which the candidate is nearest the centre, and the candidate's heading
and elevation from that view's centre in radians. The authors' ``pretrain_src/data/dataset.py``
reads entries 0, 2 and 3 (``d`` is not read; it is kept unread here too).

The project's candidates come from the graphs' camera positions
(:meth:`bevbert_jax.world.scenes.NavGraph.candidates`); :func:`compare` says how far apart the
two are, and ``bevbert-jax check-data`` prints it where the file is present.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from pathlib import Path

import numpy as np

from bevbert_jax import geometry
from bevbert_jax.errors import DataError

# (scan, vp) -> {candidate vp: (view, heading offset, elevation offset)}
Table = dict[tuple[str, str], dict[str, tuple[int, float, float]]]


def read(path: str | os.PathLike) -> Table:
    """The file's entries; DataError naming the file and the first bad entry."""
    p = Path(path)
    try:
        data = json.loads(p.read_text())
    except FileNotFoundError:
        raise DataError(f"{p} does not exist") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise DataError(f"{p} is not readable JSON ({e}); download it again") from None
    if not isinstance(data, dict):
        raise DataError(f"{p}: expected a JSON object of '{{scan}}_{{vp}}' keys")
    out: Table = {}
    for key, cands in data.items():
        scan, _, vp = str(key).partition("_")
        if not vp or not isinstance(cands, dict):
            raise DataError(
                f"{p}: entry {key!r} is not '{{scan}}_{{vp}}' -> {{candidate: [view, d, "
                "heading, elevation]}}"
            )
        row = {}
        for cand, v in cands.items():
            ok = isinstance(v, list) and len(v) >= 4
            ok = ok and all(isinstance(x, (int, float)) and math.isfinite(x) for x in v[:4])
            if not ok or not 0 <= v[0] < geometry.NUM_VIEWS or v[0] != int(v[0]):
                raise DataError(
                    f"{p}: {key} -> {cand}: expected [view 0..35, d, heading, elevation] "
                    f"numbers, got {v!r}"
                )
            row[str(cand)] = (int(v[0]), float(v[2]), float(v[3]))
        out[(scan, vp)] = row
    return out


@dataclasses.dataclass
class Agreement:
    """How the file's candidates compare with the graphs' (angles in degrees)."""

    viewpoints: int = 0  # the file's viewpoints in scans the graphs hold
    pairs: int = 0  # (viewpoint, candidate) pairs in both
    only_file: int = 0  # pairs the graphs do not have as edges
    only_graph: int = 0  # the graphs' edges from the file's viewpoints that it lacks
    other_scans: int = 0  # the file's viewpoints in scans without a graph
    same_view: int = 0
    heading_err: list[float] = dataclasses.field(default_factory=list)
    elevation_err: list[float] = dataclasses.field(default_factory=list)
    example: str = ""  # the pair with the largest direction difference

    def summary(self) -> str:
        if not self.pairs:
            return f"{self.viewpoints} viewpoints, no candidate in common with the graphs"
        h, e = np.asarray(self.heading_err), np.asarray(self.elevation_err)
        s = (
            f"{self.viewpoints} viewpoints, {self.pairs} candidates: the view agrees with the "
            f"graphs' on {100.0 * self.same_view / self.pairs:.2f} %, heading differs by "
            f"{np.median(h):.2g} deg in the median (max {h.max():.2g}), elevation "
            f"{np.median(e):.2g} (max {e.max():.2g})"
        )
        extra = [
            f"{n} {what}"
            for n, what in (
                (self.only_file, "not edges of the graphs"),
                (self.only_graph, "edges missing from the file"),
                (self.other_scans, "viewpoints in scans without a graph"),
            )
            if n
        ]
        if extra:
            s += "; " + ", ".join(extra)
        if self.example:
            s += f"; largest: {self.example}"
        return s


def compare(table: Table, scenes) -> Agreement:
    """Each file candidate's absolute direction (its view's centre plus the offsets) against the
    graph-derived one (:class:`bevbert_jax.world.scenes.Scenes`)."""
    a = Agreement()
    worst = -1.0
    for (scan, vp), cands in table.items():
        if scan not in scenes or vp not in scenes[scan].index:
            a.other_scans += 1
            continue
        a.viewpoints += 1
        ours = {c.viewpoint: c for c in scenes[scan].candidates(vp)}
        a.only_graph += len(set(ours) - set(cands))
        for cand, (view, dh, de) in cands.items():
            c = ours.get(cand)
            if c is None:
                a.only_file += 1
                continue
            a.pairs += 1
            a.same_view += int(view == c.view_index)
            head = float(geometry.view_heading(view)) + dh
            elev = float(geometry.view_elevation(view)) + de
            eh = abs(math.degrees(float(geometry.wrap_angle(head - c.abs_heading))))
            ee = abs(math.degrees(elev - c.rel_elevation))
            a.heading_err.append(eh)
            a.elevation_err.append(ee)
            if max(eh, ee) > worst and (eh > 0.1 or ee > 0.1 or view != c.view_index):
                worst = max(eh, ee)
                a.example = (
                    f"{scan}_{vp} -> {cand}: view {view} against {c.view_index}, heading "
                    f"{eh:.2g} deg, elevation {ee:.2g}"
                )
    return a
