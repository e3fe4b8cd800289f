"""Rendering a synthetic house: ray-cast depth and semantics, and a fixed "visual encoder".

Every panorama view (36 per viewpoint, :mod:`bevbert_jax.geometry` conventions) is a 14 x 14
grid; one ray per cell through the cell centre, ``x * right + y * down + forward`` in the world
with ``(x, y, 1)`` from :func:`geometry.grid_rays`, so the ray parameter at a hit *is* the
planar depth. Rays meet axis-aligned boxes (walls, lintels, furniture), vertical cylinders
(plants, lamps, stools), the floor (z = 0) and the ceiling; the nearest hit gives depth, mpcat40
class, object id and the room it lies in. All rays of a viewpoint are cast at once with numpy.

The visual encoder turns what a cell sees into a feature: fixed random embeddings of its class,
furniture kind, object instance and room type, a texture that depends on the world position of
the hit (quantised to 0.5 m, so a spot seen from two viewpoints has the same texture), a code
of its depth and a little noise. Grid features are the 12 horizon views' cells; pano (view)
features project each view's mean cell feature to ``view_dim``. The tables depend only on the
world seed, so a class looks the same in every house, seen and unseen.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from bevbert_jax import geometry
from bevbert_jax.synthetic.house import KIND_NAMES, ROOM_TYPE_NAMES, STRUCTURE, House
from bevbert_jax.world import classes

FLOOR_CLS = classes.class_index("floor")
CEILING_CLS = classes.class_index("ceiling")
WALL_CLS = classes.class_index("wall")
FAR = 1e6
KIND_INDEX = {k: i for i, k in enumerate((*STRUCTURE, *KIND_NAMES))}
ROOM_INDEX = {k: i for i, k in enumerate(ROOM_TYPE_NAMES)}
IMAGE_SIZE = 224  # bbox2d pixel units: a 224 x 224 image, 16 pixels per grid cell


@functools.lru_cache(maxsize=1)
def view_rays() -> np.ndarray:
    """World-frame ray of every cell of every view [36, 14, 14, 3] (planar-depth scale)."""
    return geometry.view_rays(geometry.GRID, geometry.GRID, geometry.HFOV)


class Primitives:
    """A house flattened into arrays for ray casting.

    Attributes:
      boxes: [P, 6] x0 y0 z0 x1 y1 z1; cyls: [Q, 5] cx cy r z0 z1; per primitive ``cls``
      (mpcat40 index), ``kind`` (:data:`KIND_INDEX`) and ``inst`` (object id, -1 for walls).
    """

    def __init__(self, house: House):
        boxes = [house.walls]
        b_cls = [np.full(len(house.walls), WALL_CLS)]
        b_kind = [np.full(len(house.walls), KIND_INDEX["wall"])]
        b_inst = [np.full(len(house.walls), -1)]
        cyls, c_cls, c_kind, c_inst = [], [], [], []
        for o in house.objects:
            if o.cyl is not None:
                cyls.append(o.cyl)
                c_cls.append(o.cls)
                c_kind.append(KIND_INDEX[o.kind])
                c_inst.append(o.index)
            if o.boxes:
                boxes.append(np.array(o.boxes, np.float64))
                n = len(o.boxes)
                b_cls.append(np.full(n, o.cls))
                b_kind.append(np.full(n, KIND_INDEX[o.kind]))
                b_inst.append(np.full(n, o.index))
        self.boxes = np.concatenate(boxes, 0).reshape(-1, 6)
        self.box_cls = np.concatenate(b_cls).astype(np.int64)
        self.box_kind = np.concatenate(b_kind).astype(np.int64)
        self.box_inst = np.concatenate(b_inst).astype(np.int64)
        self.cyls = np.array(cyls, np.float64).reshape(-1, 5)
        self.cyl_cls = np.array(c_cls, np.int64)
        self.cyl_kind = np.array(c_kind, np.int64)
        self.cyl_inst = np.array(c_inst, np.int64)
        self.ceiling = float(house.ceiling)
        self.room_rects = np.array([r.rect for r in house.rooms], np.float64).reshape(-1, 4)
        self.room_type = np.array([ROOM_INDEX[r.type] for r in house.rooms], np.int64)


def _box_hits(boxes: np.ndarray, o: np.ndarray, r: np.ndarray, chunk: int = 512):
    """Nearest axis-aligned box hit per ray: (t [R], box index [R]); t = FAR on a miss.

    Slab test; rays are grouped by octant so that each axis's entry and exit planes are fixed
    within a group (no per-pair min/max), and processed in cache-sized chunks.
    """
    n = len(r)
    best = np.full(n, FAR, np.float32)
    idx = np.zeros(n, np.int64)
    if len(boxes) == 0:
        return best.astype(np.float64), idx
    inv = (1.0 / r).astype(np.float32)  # [R, 3]
    lo = (boxes[:, :3] - o).astype(np.float32)  # [P, 3]
    hi = (boxes[:, 3:] - o).astype(np.float32)
    octant = (inv[:, 0] > 0) * 1 + (inv[:, 1] > 0) * 2 + (inv[:, 2] > 0) * 4
    order = np.argsort(octant, kind="stable")
    bounds = np.searchsorted(octant[order], np.arange(9))
    for q in range(8):
        rows = order[bounds[q] : bounds[q + 1]]
        pos = [(q >> a) & 1 for a in range(3)]
        near = [lo[:, a] if pos[a] else hi[:, a] for a in range(3)]  # entry planes [P]
        far = [hi[:, a] if pos[a] else lo[:, a] for a in range(3)]
        for s in range(0, len(rows), chunk):
            sel = rows[s : s + chunk]
            iv = inv[sel]
            tn = iv[:, 0:1] * near[0]  # [C, P]
            np.maximum(tn, iv[:, 1:2] * near[1], out=tn)
            np.maximum(tn, iv[:, 2:3] * near[2], out=tn)
            tf = iv[:, 0:1] * far[0]
            np.minimum(tf, iv[:, 1:2] * far[1], out=tf)
            np.minimum(tf, iv[:, 2:3] * far[2], out=tf)
            tn[(tn > tf) | (tn <= 1e-4)] = FAR
            k = tn.argmin(1)
            idx[sel] = k
            best[sel] = tn[np.arange(len(sel)), k]
    return best.astype(np.float64), idx


def cast(prims: Primitives, origin, rays: np.ndarray):
    """Nearest hit of each ray from ``origin``.

    Args:
      prims: the scene.
      origin: camera position [3].
      rays: ray directions [R, 3] (any length; the returned t is in units of the ray).

    Returns:
      (t [R], cls [R], kind [R], inst [R]): ray parameter of the hit, mpcat40 class, kind index
      and object id (-1 for walls, floor and ceiling).
    """
    o = np.asarray(origin, np.float64)
    r = np.asarray(rays, np.float64)
    r = np.where(np.abs(r) < 1e-9, np.where(r < 0, -1e-9, 1e-9), r)
    best, ib = _box_hits(prims.boxes, o, r)
    cls = prims.box_cls[ib]
    kind = prims.box_kind[ib]
    inst = prims.box_inst[ib]
    if len(prims.cyls):
        c = prims.cyls
        dx, dy = o[0] - c[:, 0], o[1] - c[:, 1]  # [Q]
        a = r[:, 0:1] ** 2 + r[:, 1:2] ** 2  # [R, 1]
        bq = 2 * (r[:, 0:1] * dx + r[:, 1:2] * dy)  # [R, Q]
        cq = dx**2 + dy**2 - c[:, 2] ** 2  # [Q]
        disc = bq**2 - 4 * a * cq
        sq = np.sqrt(np.maximum(disc, 0.0))
        t_in = (-bq - sq) / (2 * a)
        t_out = (-bq + sq) / (2 * a)
        rz = r[:, 2:3]
        z0 = (c[:, 3] - o[2]) / rz
        z1 = (c[:, 4] - o[2]) / rz
        zn, zf = np.minimum(z0, z1), np.maximum(z0, z1)
        enter = np.maximum(t_in, zn)
        leave = np.minimum(t_out, zf)
        tc = np.where((disc > 0) & (enter <= leave) & (enter > 1e-4), enter, FAR)
        ic = tc.argmin(-1)
        bc = np.take_along_axis(tc, ic[:, None], 1)[:, 0]
        use = bc < best
        best = np.where(use, bc, best)
        cls = np.where(use, prims.cyl_cls[ic], cls)
        kind = np.where(use, prims.cyl_kind[ic], kind)
        inst = np.where(use, prims.cyl_inst[ic], inst)
    tz = np.where(
        r[:, 2] < 0, -o[2] / r[:, 2], np.where(r[:, 2] > 0, (prims.ceiling - o[2]) / r[:, 2], FAR)
    )
    use = tz < best
    best = np.where(use, tz, best)
    cls = np.where(use, np.where(r[:, 2] < 0, FLOOR_CLS, CEILING_CLS), cls)
    kind = np.where(use, np.where(r[:, 2] < 0, KIND_INDEX["floor"], KIND_INDEX["ceiling"]), kind)
    inst = np.where(use, -1, inst)
    return best, cls, kind, inst


def rooms_of(prims: Primitives, pts: np.ndarray) -> np.ndarray:
    """Room index of each point [..., 2 or 3] (-1 outside)."""
    p = np.asarray(pts)
    r = prims.room_rects
    inside = (
        (p[..., None, 0] >= r[:, 0])
        & (p[..., None, 0] <= r[:, 2])
        & (p[..., None, 1] >= r[:, 1])
        & (p[..., None, 1] <= r[:, 3])
    )
    return np.where(inside.any(-1), inside.argmax(-1), -1)


def render_viewpoint(prims: Primitives, position) -> dict[str, np.ndarray]:
    """Renders the 36 views of one viewpoint.

    Returns:
      dict with ``depth`` [36, 14, 14] float32 planar metres, ``semantics`` [36, 14, 14] uint8
      mpcat40 index, ``kind`` and ``inst`` [36, 14, 14] int64, ``room`` [36, 14, 14] (room index
      of the hit, -1 outside) and ``points`` [36, 14, 14, 3] world hit points.
    """
    rays = view_rays()  # [36, 14, 14, 3]
    flat = rays.reshape(-1, 3)
    t, cls, kind, inst = cast(prims, position, flat)
    pts = np.asarray(position, np.float64) + t[:, None] * flat
    unit = flat / np.linalg.norm(flat, axis=-1, keepdims=True)
    room = rooms_of(prims, pts - 0.05 * unit)  # step back onto the visible side of a wall
    shape = rays.shape[:3]
    return dict(
        depth=t.reshape(shape).astype(np.float32),
        semantics=cls.reshape(shape).astype(np.uint8),
        kind=kind.reshape(shape),
        inst=inst.reshape(shape),
        room=room.reshape(shape),
        points=pts.reshape(*shape, 3),
    )


class VisualEncoder:
    """A fixed, seeded stand-in for the image encoder (see the module docstring).

    Args:
      seed: world seed (the tables depend on it only).
      grid_dim: grid feature size D.
      view_dim: pano feature size F.
      noise: standard deviation of the per-dimension noise (the signal has about unit
        variance per dimension).
    """

    WEIGHTS = dict(cls=1.0, kind=0.6, inst=0.35, room=0.35, texture=0.3, depth=0.2)
    INST_ROWS, TEX_ROWS = 4096, 8192

    def __init__(self, seed: int, grid_dim: int, view_dim: int, noise: float):
        rng = np.random.default_rng([int(seed), 0x5EED, 7])
        d = grid_dim
        self.grid_dim, self.view_dim, self.noise = grid_dim, view_dim, float(noise)
        w = self.WEIGHTS
        self.cls = (w["cls"] * rng.standard_normal((classes.UNLABELED + 1, d))).astype(np.float32)
        self.kind = (w["kind"] * rng.standard_normal((len(KIND_INDEX), d))).astype(np.float32)
        self.inst = (w["inst"] * rng.standard_normal((self.INST_ROWS, d))).astype(np.float32)
        self.room = (w["room"] * rng.standard_normal((len(ROOM_INDEX) + 1, d))).astype(np.float32)
        self.tex = (w["texture"] * rng.standard_normal((self.TEX_ROWS, d))).astype(np.float32)
        self.freq = rng.uniform(0.3, 3.0, d).astype(np.float32)
        self.phase = rng.uniform(0, 2 * math.pi, d).astype(np.float32)
        self.proj = (rng.standard_normal((d, view_dim)) / math.sqrt(d)).astype(np.float32)

    def cell_features(
        self,
        obs: dict[str, np.ndarray],
        house_index: int,
        room_types: np.ndarray,
        rng: np.random.Generator,
    ) -> np.ndarray:
        """Features [..., D] of rendered cells (``obs`` from :func:`render_viewpoint`)."""
        inst = obs["inst"]
        h = np.uint64(house_index)
        inst_row = np.where(
            inst >= 0,
            (inst.astype(np.uint64) * np.uint64(2654435761) + h * np.uint64(40503))
            % np.uint64(self.INST_ROWS),
            0,
        )
        q = np.floor(obs["points"] / 0.5).astype(np.int64).astype(np.uint64)
        tex_row = (
            (q[..., 0] * np.uint64(73856093))
            ^ (q[..., 1] * np.uint64(19349663))
            ^ (q[..., 2] * np.uint64(83492791))
            ^ (h * np.uint64(2246822519))
            ^ (obs["kind"].astype(np.uint64) * np.uint64(3266489917))
        ) % np.uint64(self.TEX_ROWS)
        room = obs["room"]
        rtype = np.where(room >= 0, room_types[np.maximum(room, 0)], len(ROOM_INDEX))
        f = self.cls[obs["semantics"].astype(np.int64)] + self.kind[obs["kind"]]
        f += np.where((inst >= 0)[..., None], self.inst[inst_row.astype(np.int64)], 0.0)
        f += self.room[rtype] + self.tex[tex_row.astype(np.int64)]
        dep = obs["depth"][..., None].astype(np.float32)
        f += self.WEIGHTS["depth"] * math.sqrt(2.0) * np.cos(dep * self.freq + self.phase)
        if self.noise > 0:
            f += self.noise * rng.standard_normal(f.shape, dtype=np.float32)
        return f.astype(np.float32)

    def encode(
        self,
        obs: dict[str, np.ndarray],
        house_index: int,
        room_types: np.ndarray,
        rng: np.random.Generator,
    ) -> tuple[np.ndarray, np.ndarray]:
        """(grid_feats [12, 14, 14, D], view_feats [36, F]) of one rendered viewpoint.

        A view feature projects the mean feature of the view's 7 x 7 sub-grid of cells (every
        second row and column), so the 24 views off the horizon are encoded at a quarter of
        the cells.
        """
        horizon = geometry.HORIZON_VIEWS
        grid = self.cell_features(
            {k: v[horizon] for k, v in obs.items()}, house_index, room_types, rng
        )  # [12, 14, 14, D]
        off = np.setdiff1d(np.arange(geometry.NUM_VIEWS), horizon)
        sub = self.cell_features(
            {k: v[off][:, 1::2, 1::2] for k, v in obs.items()}, house_index, room_types, rng
        )  # [24, 7, 7, D]
        means = np.zeros((geometry.NUM_VIEWS, self.grid_dim), np.float32)
        means[horizon] = grid[:, 1::2, 1::2].mean(axis=(1, 2))
        means[off] = sub.mean(axis=(1, 2))
        view = means @ self.proj  # [36, F]
        if self.noise > 0:
            view += self.noise * rng.standard_normal(view.shape, dtype=np.float32)
        return grid, view.astype(np.float32)


def visible_objects(obs: dict[str, np.ndarray], house: House) -> dict[str, dict]:
    """REVERIE BBoxes entry of one viewpoint: ``{obj_id: {name, visible_pos, bbox2d}}``.

    ``bbox2d`` is ``[x, y, w, h]`` per visible view in pixels of a 224 x 224 image (16 pixels
    per grid cell) spanning the cells that see the object.
    """
    inst = obs["inst"]  # [36, 14, 14]
    v, r, c = np.nonzero(inst >= 0)
    if len(v) == 0:
        return {}
    ids = inst[v, r, c]
    m = int(ids.max()) + 1
    key = v * m + ids
    uniq, inv = np.unique(key, return_inverse=True)
    rmin = np.full(len(uniq), 99)
    rmax = np.full(len(uniq), -1)
    cmin = np.full(len(uniq), 99)
    cmax = np.full(len(uniq), -1)
    np.minimum.at(rmin, inv, r)
    np.maximum.at(rmax, inv, r)
    np.minimum.at(cmin, inv, c)
    np.maximum.at(cmax, inv, c)
    cell = IMAGE_SIZE // geometry.GRID
    out: dict[str, dict] = {}
    for k, u in enumerate(uniq):
        view, oid = int(u // m), int(u % m)
        e = out.setdefault(
            str(oid),
            dict(name=house.objects[oid].kind.replace(" ", "#"), visible_pos=[], bbox2d=[]),
        )
        e["visible_pos"].append(view)
        e["bbox2d"].append(
            [
                int(cmin[k]) * cell,
                int(rmin[k]) * cell,
                int(cmax[k] - cmin[k] + 1) * cell,
                int(rmax[k] - rmin[k] + 1) * cell,
            ]
        )
    return out


# ---- REVERIE object observations --------------------------------------------------------------
OBJECT_CLASSES = KIND_NAMES  # the synthetic MRC classes: furniture kinds (model.obj_prob_size)
OBJECT_TOP_VIEWS = 3  # an object's feature and direction average its 3 best views' cells
OBJECT_LOGIT_PEAK = 5.0  # logit of the true kind (about 0.75 of the mass with 51 classes)
OBJECT_LOGIT_NOISE = 0.5  # std of the seeded noise on every class logit


def object_observations(
    obs: dict[str, np.ndarray],
    house: House,
    enc: VisualEncoder,
    house_index: int,
    room_types: np.ndarray,
    rng: np.random.Generator,
) -> dict[str, np.ndarray]:
    """The objects one rendered viewpoint sees, in the authors' object-feature terms.

    Per object with at least one cell in any of the 36 views: its ``OBJECT_TOP_VIEWS`` views
    with the most cells (ties: lower view index) give the feature (the mean of those cells'
    encoder features, projected like a view feature, plus noise: the authors' 'avg.top3' ViT
    feature) and the direction (heading and elevation of the mean unit ray of those cells); the
    view with the most cells gives the box ``(w, h)`` in pixels of a 224 x 224 image (16 per
    cell, as :func:`visible_objects`). The class logits peak at the object's kind
    (:data:`OBJECT_CLASSES`) with seeded noise. Objects are ordered largest box (``w * h``)
    first, equal areas by object id (the order :func:`bevbert_jax.world.objects.select` keeps).

    Returns:
      ``ids`` int64 [n], ``feats`` float32 [n, view_dim], ``logits`` float32 [n, 51],
      ``headings``, ``elevations`` float32 [n] (absolute radians), ``sizes`` float32 [n, 2]
      (w, h) and ``bboxes`` float32 [n, 4] (x, y, w, h in the best view).
    """
    inst = obs["inst"]
    v, r, c = np.nonzero(inst >= 0)
    n_cls = len(OBJECT_CLASSES)
    if len(v) == 0:
        z = np.zeros(0, np.float32)
        return dict(
            ids=np.zeros(0, np.int64),
            feats=np.zeros((0, enc.view_dim), np.float32),
            logits=np.zeros((0, n_cls), np.float32),
            headings=z,
            elevations=z,
            sizes=np.zeros((0, 2), np.float32),
            bboxes=np.zeros((0, 4), np.float32),
        )
    uniq, slot = np.unique(inst[v, r, c], return_inverse=True)  # object of each seen cell
    n = len(uniq)
    counts = np.zeros((n, geometry.NUM_VIEWS), np.int64)
    np.add.at(counts, (slot, v), 1)
    ranked = np.argsort(-counts, axis=1, kind="stable")  # views by cells, ties lower index
    top = np.zeros_like(counts, bool)
    top[np.arange(n)[:, None], ranked[:, :OBJECT_TOP_VIEWS]] = True
    use = top[slot, v] & (counts[slot, v] > 0)
    sub = {
        k: obs[k][v[use], r[use], c[use]]
        for k in ("semantics", "kind", "inst", "room", "depth", "points")
    }
    f = enc.cell_features(sub, house_index, room_types, rng)  # [M, D]
    k_use = slot[use]
    sums = np.zeros((n, enc.grid_dim), np.float64)
    np.add.at(sums, k_use, f)
    cnt = np.bincount(k_use, minlength=n).astype(np.float64)[:, None]
    feats = ((sums / cnt).astype(np.float32) @ enc.proj).astype(np.float32)
    if enc.noise > 0:
        feats += enc.noise * rng.standard_normal(feats.shape, dtype=np.float32)
    rays = view_rays()[v[use], r[use], c[use]]
    rays = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
    mean_ray = np.zeros((n, 3), np.float64)
    np.add.at(mean_ray, k_use, rays)
    headings = geometry.heading_of(mean_ray).astype(np.float32)
    elevations = geometry.elevation_of(mean_ray).astype(np.float32)
    best = ranked[:, 0]
    inb = v == best[slot]
    rmin = np.full(n, 99)
    rmax = np.full(n, -1)
    cmin = np.full(n, 99)
    cmax = np.full(n, -1)
    np.minimum.at(rmin, slot[inb], r[inb])
    np.maximum.at(rmax, slot[inb], r[inb])
    np.minimum.at(cmin, slot[inb], c[inb])
    np.maximum.at(cmax, slot[inb], c[inb])
    px = IMAGE_SIZE // geometry.GRID
    sizes = np.stack([(cmax - cmin + 1) * px, (rmax - rmin + 1) * px], 1).astype(np.float32)
    bboxes = np.concatenate([np.stack([cmin * px, rmin * px], 1), sizes], 1).astype(np.float32)
    kinds = np.array([OBJECT_CLASSES.index(house.objects[int(o)].kind) for o in uniq])
    logits = OBJECT_LOGIT_NOISE * rng.standard_normal((n, n_cls)).astype(np.float32)
    logits[np.arange(n), kinds] += OBJECT_LOGIT_PEAK
    order = np.lexsort((uniq, -(sizes[:, 0] * sizes[:, 1])))  # largest first, then id
    return dict(
        ids=uniq[order].astype(np.int64),
        feats=feats[order],
        logits=logits[order],
        headings=headings[order],
        elevations=elevations[order],
        sizes=sizes[order],
        bboxes=bboxes[order],
    )
