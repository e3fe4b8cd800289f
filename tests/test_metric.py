"""Metric map (maps/metric.py): hand-computed cases, a brute-force loop, golden maps of an
independent loop (tests/data/make_metric_golden.py)."""

from __future__ import annotations

import math
from pathlib import Path

import jax
import numpy as np
import pytest

from bevbert_jax import geometry as g
from bevbert_jax.errors import DataError
from bevbert_jax.maps import metric

G = 14
V = 12
RAY = 0.5 / 7  # camera-frame x (and y) of grid cell 7: (7 + 0.5 - 7) / 7


def map_jax(feats, depth, hd, pos, agent, heading, node_mask=None, semantics=None):
    """One sample through the library's batched, jitted builder (a batch of one)."""
    if node_mask is None:
        node_mask = np.ones(len(feats), bool)
    one = lambda x: None if x is None else np.asarray(x)[None]
    out = metric.build_metric_maps(
        one(feats),
        one(depth),
        one(hd),
        one(pos),
        one(agent),
        one(heading),
        one(node_mask),
        semantics=one(semantics),
    )
    return tuple(np.asarray(o[0]) for o in out)


def one_node(agent_pos, view_heading, pixels, d=3, feat_fn=None):
    """K=1 inputs whose only non-zero depths are ``pixels``: {(view, row, col): depth}."""
    feats = np.zeros((1, V, G, G, d), np.float32)
    depth = np.zeros((1, V, G, G))
    for n, ((view, r, c), z) in enumerate(pixels.items()):
        depth[0, view, r, c] = z
        feats[0, view, r, c] = feat_fn(n) if feat_fn else n + 1.0
    headings = np.full((1, V), float(view_heading))
    return feats, depth, headings, np.asarray(agent_pos, float)[None]


# ---- hand-computed splats -----------------------------------------------------------------


@pytest.mark.parametrize(
    "scale,cell,expect", [(21, 0.5, (8, 10)), (7, 1.0, (2, 3)), (11, 0.25, (1, 5))]
)
def test_point_one_metre_ahead(scale, cell, expect):
    # Camera looking along the agent's heading; pixel (7, 7) at planar depth 1 m lands 1 m ahead
    # and 1/14 m right, 1/14 m down: two cells up at 0.5 m cells, one at 1 m, four at 0.25 m.
    agent, h = [2.0, -3.0, 1.5], 0.7
    feats, depth, hd, pos = one_node(agent, h, {(4, 7, 7): 1.0})
    f, c = metric.build_metric_map(feats, depth, hd, pos, agent, h, map_scale=scale, cell_size=cell)
    assert f.shape == (scale, scale, 3) and f.dtype == np.float32 and c.dtype == np.int32
    assert c.sum() == 1 and c[expect] == 1
    np.testing.assert_array_equal(f[expect], [1.0, 1.0, 1.0])
    assert np.count_nonzero(f) == 3  # empty cells stay zero


def test_point_to_the_right_and_from_another_node():
    agent, h = np.array([0.0, 0.0, 1.2]), 0.0
    # A view looking right (heading +90 deg): 2 m right, the camera's +x (1/7 m) is backwards.
    feats, depth, hd, pos = one_node(agent, math.pi / 2, {(0, 7, 7): 2.0})
    _, c = metric.build_metric_map(feats, depth, hd, pos, agent, h)
    assert c[10, 14] == 1
    # A node 1.5 m behind the agent looking forward, depth 2.5: the point is 1 m ahead.
    feats, depth, hd, pos = one_node(agent + [0.0, -1.5, 0.0], 0.0, {(0, 7, 7): 2.5})
    _, c = metric.build_metric_map(feats, depth, hd, pos, agent, h)
    assert c[8, 10] == 1


def test_height_threshold_is_relative_to_the_agent_camera():
    agent, h = [0.0, 0.0, 1.5], 0.0
    up = 6.5 / 7  # top pixel row looks up by y = -6.5 / 7 per metre of depth
    pix = {(0, 0, 7): 0.6 / up, (3, 0, 7): 0.4 / up}  # 0.6 m and 0.4 m above the camera
    feats, depth, hd, pos = one_node(agent, 0.0, pix)
    hd[0] = np.arange(V) * g.HEADING_STEP
    _, c = metric.build_metric_map(feats, depth, hd, pos, agent, h)
    assert c.sum() == 1  # the 0.6 m point is dropped, the 0.4 m one kept
    # view 3 looks along +x (east = right of an agent facing north), ~0.43 m away: cell (10, 11)
    assert c[10, 11] == 1
    _, c = metric.build_metric_map(feats, depth, hd, pos, agent, h, height_threshold=0.7)
    assert c.sum() == 2
    # From a node 0.3 m below the agent the 0.6 m point is only 0.3 m above the agent: kept.
    low = np.array([[0.0, 0.0, 1.2]])
    _, c = metric.build_metric_map(feats, depth, hd, low, agent, h)
    assert c.sum() == 2


def test_two_points_in_one_cell_are_averaged():
    # Pixels (7, 7) and (7, 8) at 1 m: 1/14 m and 3/14 m right, both in cell (8, 10).
    agent, h = [1.0, 1.0, 1.0], 2.0
    feats, depth, hd, pos = one_node(
        agent,
        h,
        {(0, 7, 7): 1.0, (0, 7, 8): 1.0},
        feat_fn=lambda n: [1.0, -2.0, 4.0] if n == 0 else [3.0, 0.0, 5.0],
    )
    f, c = metric.build_metric_map(feats, depth, hd, pos, agent, h)
    assert c[8, 10] == 2 and c.sum() == 2
    np.testing.assert_allclose(f[8, 10], [2.0, -1.0, 4.5])
    fj, cj = map_jax(feats, depth, hd, pos, agent, h)
    np.testing.assert_allclose(np.asarray(fj)[8, 10], [2.0, -1.0, 4.5])
    assert int(cj[8, 10]) == 2


def test_zero_depth_and_points_outside_the_map_are_dropped():
    agent = [0.0, 0.0, 1.0]
    # 5 m ahead (and 5/14 m right) fits a 21 x 0.5 m map (edge at 5.25 m); 5.5 m does not.
    feats, depth, hd, pos = one_node(agent, 0.0, {(0, 7, 7): 5.0, (0, 7, 6): 5.5})
    _, c = metric.build_metric_map(feats, depth, hd, pos, agent, 0.0)
    assert c.sum() == 1 and c[0, 11] == 1


def test_lift_hand_values():
    depth = np.zeros((1, V, G, G))
    depth[0, 0, 7, 7] = 2.0
    depth[0, 3, 0, 0] = 1.0
    hd = (np.arange(V) * g.HEADING_STEP)[None]
    pts = np.asarray(metric.lift(depth, hd, [[1.0, 2.0, 3.0]]))
    np.testing.assert_allclose(pts[0, 0, 7, 7], [1 + 2 * RAY, 2 + 2.0, 3 - 2 * RAY], rtol=1e-6)
    # view 3 looks east: camera right is south (-y), up is +z; cell (0, 0) is top-left
    np.testing.assert_allclose(pts[0, 3, 0, 0], [1 + 1.0, 2 + 6.5 / 7, 3 + 6.5 / 7], rtol=1e-6)


def test_rotating_the_agent_rotates_the_map():
    rng = np.random.default_rng(3)
    k, d = 2, 5
    feats = rng.standard_normal((k, V, G, G, d)).astype(np.float32)
    depth = rng.uniform(0.2, 4.0, (k, V, G, G))
    hd = rng.uniform(0, 2 * np.pi, (k, 1)) + np.arange(V) * g.HEADING_STEP
    pos = np.array([[0.3, -0.2, 1.5], [1.4, 0.9, 1.6]])
    h = 0.4
    f0, c0 = metric.build_metric_map(feats, depth, hd, pos, pos[0], h, map_scale=11)
    f1, c1 = metric.build_metric_map(feats, depth, hd, pos, pos[0], h + math.pi / 2, map_scale=11)
    assert c0.sum() > 100
    # Turning right by 90 degrees: what was ahead is now on the left (counter-clockwise rot90).
    np.testing.assert_array_equal(c1, np.rot90(c0, 1))
    np.testing.assert_allclose(f1, np.rot90(f0, 1, axes=(0, 1)), atol=1e-6)


def brute_force_map(feats, depth, hd, pos, agent, h, s=21, cell=0.5, threshold=0.5):
    """Independent per-point loop (geometry.direction, cell by floor) -> (mean feats, counts)."""
    k, d = feats.shape[0], feats.shape[-1]
    sums = np.zeros((s, s, d))
    cnt = np.zeros((s, s), int)
    for n in range(k):
        for v in range(V):
            fwd_dir = g.direction(hd[n, v])
            right_dir = g.direction(hd[n, v] + math.pi / 2)
            for r in range(G):
                for c in range(G):
                    z = depth[n, v, r, c]
                    if z == 0:
                        continue
                    x, y = (c + 0.5 - 7) / 7 * z, (r + 0.5 - 7) / 7 * z
                    p = pos[n] + z * fwd_dir + x * right_dir - [0, 0, y]
                    rel = p - agent
                    if rel[2] > threshold:
                        continue
                    ahead = rel @ g.direction(h)
                    right = rel @ g.direction(h + math.pi / 2)
                    row = s // 2 - int(math.floor(ahead / cell + 0.5))
                    col = s // 2 + int(math.floor(right / cell + 0.5))
                    if 0 <= row < s and 0 <= col < s:
                        sums[row, col] += feats[n, v, r, c]
                        cnt[row, col] += 1
    return sums / np.maximum(cnt, 1)[..., None], cnt


def test_matches_a_brute_force_loop():
    """The independent per-point loop against the vectorised map."""
    rng = np.random.default_rng(7)
    k, d, s, cell = 2, 4, 11, 0.5
    feats = rng.standard_normal((k, V, G, G, d)).astype(np.float32)
    depth = rng.uniform(0.0, 3.5, (k, V, G, G))
    depth[rng.random(depth.shape) < 0.1] = 0.0
    hd = rng.uniform(0, 2 * np.pi, (k, V))
    pos = np.array([[0.0, 0.0, 1.5], [0.8, -0.6, 1.3]])
    agent, h = pos[0], 1.1
    want_f, want_c = brute_force_map(feats, depth, hd, pos, agent, h, s, cell)
    f, c = metric.build_metric_map(feats, depth, hd, pos, agent, h, map_scale=s, cell_size=cell)
    np.testing.assert_array_equal(c, want_c)
    np.testing.assert_allclose(f, want_f, atol=1e-5)


# ---- semantics -----------------------------------------------------------------------------


def test_semantic_labels_multi_hot():
    agent = [0.0, 0.0, 1.0]
    pix = {(0, 7, 7): 1.0, (0, 7, 8): 1.0, (0, 8, 7): 1.0, (0, 8, 8): 1.0, (0, 7, 6): 1.0}
    feats, depth, hd, pos = one_node(agent, 0.0, pix)
    sem = np.zeros((1, V, G, G), np.int64)
    sem[0, 0, 7, 7], sem[0, 0, 7, 8], sem[0, 0, 8, 7], sem[0, 0, 8, 8] = 5, 40, 0, 41
    sem[0, 0, 7, 6] = 5  # x = -1/14 m: the same cell, a repeated class
    sem[0, 1, 3, 3] = 7  # zero depth: no label
    f, c, lab = metric.build_metric_map(feats, depth, hd, pos, agent, 0.0, semantics=sem)
    assert lab.shape == (21, 21, 40) and lab.dtype == bool
    assert c[8, 10] == 5
    assert np.flatnonzero(lab[8, 10]).tolist() == [4, 39]  # classes 5 and 40; void/unlabeled none
    assert lab.sum() == 2
    *_, labj = map_jax(feats, depth, hd, pos, agent, 0.0, semantics=sem)
    np.testing.assert_array_equal(np.asarray(labj), lab)


# ---- golden maps ---------------------------------------------------------------------------

GOLDEN = Path(__file__).parent / "data" / "metric_golden.npz"


@pytest.fixture(scope="module")
def golden():
    z = dict(np.load(GOLDEN))
    z["labels"] = np.unpackbits(z["labels"], axis=-1)[..., :40].astype(bool)
    z["kw"] = dict(
        map_scale=int(z["map_scale"]),
        cell_size=float(z["cell_size"]),
        height_threshold=float(z["height_threshold"]),
    )
    return z


def _golden_maps(z, dtype=np.float32, fn=None):
    fn = fn or metric.build_metric_maps
    return jax.device_get(
        fn(
            z["feats"].astype(dtype),
            z["depth"],
            z["view_headings"],
            z["positions"],
            z["positions"][:, 0],
            z["agent_heading"],
            z["node_mask"],
            semantics=z["semantics"],
            **z["kw"],
        )
    )


@pytest.mark.parametrize("dtype", [np.float32, np.float16])
def test_batched_maps_equal_the_golden_loop(golden, dtype):
    # the online path: float32 points, a masked node holding NaN depth, float16 features
    f, c, lab = _golden_maps(golden, dtype)
    assert c.sum() > 2000 and lab.any()
    np.testing.assert_array_equal(c, golden["counts"])
    np.testing.assert_array_equal(lab, golden["labels"])
    np.testing.assert_allclose(f, golden["means"], atol=1e-6)


def test_host_one_map_equals_the_golden_loop(golden):
    z = golden
    for b in range(2):
        f, c, lab = metric.build_metric_map(
            z["feats"][b].astype(np.float32),
            z["depth"][b],
            z["view_headings"][b],
            z["positions"][b],
            z["positions"][b, 0],
            float(z["agent_heading"][b]),
            semantics=z["semantics"][b],
            node_mask=z["node_mask"][b],
            **z["kw"],
        )
        np.testing.assert_array_equal(c, z["counts"][b])
        np.testing.assert_array_equal(lab, z["labels"][b])
        np.testing.assert_allclose(f, z["means"][b], atol=1e-6)


def test_float64_cells_equal_the_golden_loop(golden):
    # the offline builder's call: the splat alone under x64, on float64 inputs
    z = golden
    with jax.enable_x64(True):
        cells = metric.point_cells(
            z["depth"].astype(np.float64),
            z["view_headings"].astype(np.float64),
            z["positions"].astype(np.float64),
            z["positions"][:, 0].astype(np.float64),
            z["agent_heading"].astype(np.float64),
            z["node_mask"],
            **z["kw"],
        )
    assert cells.dtype == np.int32
    np.testing.assert_array_equal(np.asarray(cells), z["cells"])


def test_chunked_cpu_scatter_equals_the_golden_loop(golden, monkeypatch):
    # Small chunks (100 rows, not a divisor of the 3 x 2352 points) exercise the CPU loop and its
    # remainder; the golden maps' small D otherwise fits one chunk.
    monkeypatch.setattr(metric, "_CPU_CHUNK_FLOATS", 600)
    fresh = jax.jit(  # its own cache: traced anew with the small chunks
        metric.build_metric_maps.__wrapped__,
        static_argnames=("map_scale", "cell_size", "height_threshold"),
    )
    f, c, _ = _golden_maps(golden, fn=fresh)
    np.testing.assert_array_equal(c, golden["counts"])
    np.testing.assert_allclose(f, golden["means"], atol=1e-6)


def test_batched_maps_compile_once_per_shape(golden):
    z = golden
    before = metric.build_metric_maps._cache_size()
    for h in (0.1, 2.0):
        metric.build_metric_maps(
            z["feats"].astype(np.float32),
            z["depth"],
            z["view_headings"],
            z["positions"],
            z["positions"][:, 0],
            z["agent_heading"] + h,
            z["node_mask"],
            map_scale=7,
            cell_size=1.0,
        )
    assert metric.build_metric_maps._cache_size() - before == 1


# ---- kappa-order integration ---------------------------------------------------------------


def test_kappa_nodes_and_static_mask():
    hops = np.array([1, 0, 2, np.inf, 1, -1])
    assert metric.kappa_nodes(hops, 0).tolist() == [1]
    assert metric.kappa_nodes(hops, 1).tolist() == [1, 0, 4]
    assert metric.kappa_nodes(hops, 2).tolist() == [1, 0, 4, 2]
    visited = np.array([1, 1, 1, 1, 0, 1], bool)
    assert metric.kappa_nodes(hops, 1, visited=visited).tolist() == [1, 0]
    idx, mask = metric.kappa_node_mask(hops, 1, 5)
    assert idx.tolist() == [1, 0, 4, 1, 1] and mask.tolist() == [True] * 3 + [False] * 2
    idx, mask = metric.kappa_node_mask(hops, 2, 2)  # truncated to the nearest
    assert idx.tolist() == [1, 0] and mask.all()
    with pytest.raises(DataError, match="hop 0"):
        metric.kappa_nodes([1, 2], 1)


def test_kappa_zero_uses_only_the_current_node():
    rng = np.random.default_rng(2)
    n, d = 4, 3
    feats = rng.standard_normal((n, V, G, G, d)).astype(np.float32)
    depth = rng.uniform(0.3, 3.0, (n, V, G, G))
    hd = np.tile(np.arange(V) * g.HEADING_STEP, (n, 1))
    pos = np.array([[0, 0, 1.5], [1.0, 0, 1.5], [2.0, 0, 1.5], [9.0, 9.0, 1.5]])
    hops = np.array([1, 0, 1, 2])  # node 1 is current
    cur = metric.kappa_nodes(hops, 0)
    assert cur.tolist() == [1]
    f0, c0 = metric.build_metric_map(feats[cur], depth[cur], hd[cur], pos[cur], pos[1], 0.0)
    # reference: the per-point loop over node 1's observations only
    fa, ca = brute_force_map(feats[1:2], depth[1:2], hd[1:2], pos[1:2], pos[1], 0.0)
    np.testing.assert_array_equal(c0, ca)
    np.testing.assert_allclose(f0, fa, atol=1e-5)
    idx, mask = metric.kappa_node_mask(hops, 1, 4)
    f1, c1 = metric.build_metric_map(
        feats[idx], depth[idx], hd[idx], pos[idx], pos[1], 0.0, node_mask=mask
    )
    # kappa = 1 adds nodes 0 and 2 (one hop), not node 3 (two hops): the loop over 0, 1, 2
    fb, cb = brute_force_map(feats[:3], depth[:3], hd[:3], pos[:3], pos[1], 0.0)
    np.testing.assert_array_equal(c1, cb)
    np.testing.assert_allclose(f1, fb, atol=1e-5)
    assert c1.sum() > c0.sum()
    fj, cj = map_jax(feats[idx], depth[idx], hd[idx], pos[idx], pos[1], 0.0, mask)
    np.testing.assert_array_equal(np.asarray(cj), cb)
    np.testing.assert_allclose(np.asarray(fj), fb, atol=1e-5)


# ---- node -> cell, polar, navigability -----------------------------------------------------


def test_node_cells_clamped_and_flat_index():
    agent, h = np.array([5.0, 5.0, 1.5]), math.pi / 2  # facing east (+x)
    cands = np.array(
        [
            [6.0, 5.0, 1.5],  # 1 m ahead -> (8, 10) -> flat 178
            [6.1, 5.0, 1.4],  # 1.1 m ahead: the same cell
            [105.0, 5.0, 1.5],  # 100 m ahead: clamped to row 0
            [2.0, 105.0, 1.5],  # 3 m behind, 100 m left: row 16, col clamped to 0
            [5.0, -95.0, 1.5],  # 100 m right: col 20
        ]
    )
    rows, cols = metric.node_cells(cands, agent, h, map_scale=21, cell_size=0.5)
    assert rows.tolist() == [8, 8, 0, 16, 10] and cols.tolist() == [10, 10, 10, 0, 20]
    flat = metric.node_cell_index(cands, agent, h, map_scale=21, cell_size=0.5)
    assert flat.tolist() == [178, 178, 10, 336, 230]
    assert metric.centre_index(21) == 220 and metric.centre_index(11) == 60


def test_polar_cell_features_hand_values():
    # the authors' form [right / r, forward / r, r / (S / 2)] in cells, zeros at the centre cell
    p = g.polar_cell_features(21).reshape(21, 21, 3)
    assert p.dtype == np.float32
    np.testing.assert_allclose(p[10, 10], [0, 0, 0])
    np.testing.assert_allclose(p[0, 10], [0, 1, 10 / 10.5], atol=1e-6)  # 10 cells straight ahead
    np.testing.assert_allclose(p[10, 20], [1, 0, 10 / 10.5], atol=1e-6)  # 10 cells to the right
    np.testing.assert_allclose(p[20, 10], [0, -1, 10 / 10.5], atol=1e-6)  # behind
    np.testing.assert_allclose(p[10, 0], [-1, 0, 10 / 10.5], atol=1e-6)  # left
    r2 = math.sqrt(0.5)
    np.testing.assert_allclose(p[0, 0], [-r2, r2, 10 * math.sqrt(2) / 10.5], atol=1e-6)
    # cell (9, 12): 1 cell ahead, 2 right: r = sqrt(5)
    np.testing.assert_allclose(
        p[9, 12], [2 / math.sqrt(5), 1 / math.sqrt(5), math.sqrt(5) / 10.5], atol=1e-6
    )
    q = g.polar_cell_features(3).reshape(3, 3, 3)
    np.testing.assert_allclose(
        q[2, 0], [-math.sqrt(0.5), -math.sqrt(0.5), math.sqrt(2) / 1.5], atol=1e-6
    )  # behind-left
    np.testing.assert_allclose(g.polar_cell_features(1), [[0, 0, 0]])


def test_navigability():
    nav = metric.navigability([178, 10, 178, 5], 21, cand_mask=[True, True, True, False])
    assert nav.shape == (21, 21) and nav.dtype == np.float32
    assert set(np.flatnonzero(nav).tolist()) == {178, 10, 220}


# ---- bad input -----------------------------------------------------------------------------


def test_bad_input_raises_data_error_naming_the_field():
    agent = [0.0, 0.0, 1.0]
    feats, depth, hd, pos = one_node(agent, 0.0, {(0, 7, 7): 1.0})
    call = lambda **kw: metric.build_metric_map(
        kw.get("feats", feats),
        kw.get("depth", depth),
        kw.get("hd", hd),
        kw.get("pos", pos),
        kw.get("agent", agent),
        kw.get("h", 0.0),
        where="scanA/vp1",
        semantics=kw.get("sem"),
    )
    bad = depth.copy()
    bad[0, 2, 3, 4] = np.nan
    with pytest.raises(DataError, match=r"scanA/vp1: depth has 1 non-finite.*view 2"):
        call(depth=bad)
    with pytest.raises(DataError, match="depth has 1 negative"):
        call(depth=-np.abs(depth) * (depth > 0))
    with pytest.raises(DataError, match=r"view_headings has shape \(1, 36\)"):
        call(hd=np.zeros((1, 36)))
    with pytest.raises(DataError, match="grid_feats has shape"):
        call(feats=np.zeros((1, 36, G, G, 3), np.float32))
    with pytest.raises(DataError, match="positions has non-finite"):
        call(pos=np.array([[0.0, np.inf, 1.0]]))
    with pytest.raises(DataError, match="agent_position has shape"):
        call(agent=[0.0, 1.0])
    with pytest.raises(DataError, match="agent_heading has non-finite"):
        call(h=float("nan"))
    nan_feats = feats.copy()
    nan_feats[0, 0, 7, 7, 1] = np.nan
    with pytest.raises(DataError, match="grid_feats has non-finite"):
        call(feats=nan_feats)
    with pytest.raises(DataError, match="semantics has 1 values outside"):
        call(sem=np.pad(np.full((1, 1, 1, 1), 42), ((0, 0), (0, V - 1), (0, G - 1), (0, G - 1))))
    with pytest.raises(ValueError, match="odd"):
        metric.build_metric_map(feats, depth, hd, pos, agent, 0.0, map_scale=20)
    with pytest.raises(ValueError, match="cell_size"):
        metric.build_metric_map(feats, depth, hd, pos, agent, 0.0, cell_size=0.0)
    with pytest.raises(DataError, match="scanA/vp1: node positions"):
        metric.node_cells(
            [[np.nan, 0.0, 0.0]], agent, 0.0, map_scale=21, cell_size=0.5, where="scanA/vp1"
        )
    with pytest.raises(DataError, match="node_positions"):
        metric.node_cells([0.0, 0.0], agent, 0.0, map_scale=21, cell_size=0.5)


def test_map_geometry_reads_the_maps_group_and_checks_it():
    from bevbert_jax.config import load as config_lib

    cfg = config_lib.load_config(
        "tiny", ["maps.map_scale=11", "model.map_scale=11", "maps.cell_size=0.25", "maps.kappa=2"]
    )
    geo = metric.MapGeometry.from_config(cfg)
    assert (geo.map_scale, geo.cell_size, geo.kappa) == (11, 0.25, 2)
    assert geo.max_kappa_nodes == int(cfg.maps.max_kappa_nodes)
    assert geo.splat_kwargs() == dict(map_scale=11, cell_size=0.25, height_threshold=0.5)
    with pytest.raises(ValueError, match="odd"):
        metric.MapGeometry(map_scale=20)


@pytest.mark.parametrize("dtype", [np.float16, np.float32, np.float64, "bfloat16"])
def test_all_finite_on_the_exponent_bits(dtype):
    import ml_dtypes

    dt = np.dtype(ml_dtypes.bfloat16) if dtype == "bfloat16" else np.dtype(dtype)
    a = np.linspace(-3, 3, 2 * 12 * 7 * 5).reshape(2, 12, 7, 5).astype(dt)
    assert metric.all_finite(a)
    info = ml_dtypes.finfo(dt)
    for ok in (info.max, -info.max, info.smallest_subnormal, 0.0, -0.0):
        b = a.copy()
        b[1, 3, 2, 4] = ok
        assert metric.all_finite(b), ok
    for bad in (np.nan, np.inf, -np.inf):
        b = a.copy()
        b[1, 3, 2, 4] = bad
        assert not metric.all_finite(b), bad
        assert not metric.all_finite(b[1:, 1::2, 2:])  # a strided view (the fallback) holding it
        assert metric.all_finite(b[:, ::2])  # one without it
