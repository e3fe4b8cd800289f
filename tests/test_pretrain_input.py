"""The pre-training input pipeline (pretrain/input.py) on a hand-made 7-viewpoint world.

Seven instructions on a 7-node graph give 7 full-path samples (MLM) and 23 samples in all
(HSAP, MSI), so batches of 4 straddle epochs within a few steps. With seed 0 and 5:5:1 the
first MSI step is step 15.
"""

import json
import time

import numpy as np
import pytest

from bevbert_jax import batch as batch_lib
from bevbert_jax.config import load as config_lib
from bevbert_jax.pretrain import input as I
from bevbert_jax.pretrain import tasks as T
from bevbert_jax.world import inputs as inputs_lib
from bevbert_jax.world.tokenizers import BertTokenizer

IDS = ["A", "B", "C", "D", "E", "F", "G"]
POS = [[0, 0, 1.5], [0, 2, 1.5], [3, 2, 1.5], [-1, 0, 1.5], [0, 5.5, 1.5], [3, 5, 2.5], [2, 0, 1.5]]
EDGES = [(0, 1), (0, 3), (0, 6), (1, 2), (1, 4), (2, 5), (2, 6), (4, 5)]
PATHS = [
    ["A", "B", "C"],
    ["D", "A", "G", "C"],
    ["A", "B", "E", "F"],
    ["G", "A", "B"],
    ["C", "F"],
    ["E", "B", "A", "D"],
    ["F", "C", "G"],
]
TEXTS = [
    "walk past the sofa and turn left",
    "go straight then stop at the door",
    "exit the bedroom and wait by the stairs",
    "turn around and go up the hall",
    "stop next to the plant",
    "walk down the corridor to the end",
    "go back into the kitchen and wait",
]
D = 16  # the tiny config's view and grid feature size
NAMES, RATIOS = ("mlm", "hsap", "msi"), (5, 5, 1)


def _cfg(**kw):
    return config_lib.load_config(
        "tiny", {"tasks.names": NAMES, "tasks.ratios": RATIOS, "batch_size": 4, **kw}
    )


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    from bevbert_jax.maps import build, dataset
    from bevbert_jax.world import observations, scenes
    from bevbert_jax.world.instructions import InstrItem

    root = tmp_path_factory.mktemp("input")
    (root / "conn").mkdir()
    data = scenes.to_connectivity(IDS, np.array(POS, float), EDGES)
    (root / "conn" / "toy_connectivity.json").write_text(json.dumps(data))
    rng = np.random.default_rng(0)
    shapes = dict(
        view_feats=((36, D), np.float16),
        grid_feats=((12, 14, 14, D), np.float16),
        depth=((12, 14, 14), np.float32),
        semantics=((12, 14, 14), np.uint8),
    )
    with observations.ArrayStoreWriter(root / "obs", shapes, shard_size=4) as w:
        for i, vp in enumerate(IDS):
            w.add(
                "toy",
                vp,
                view_feats=(rng.standard_normal((36, D)) + i).astype(np.float16),
                grid_feats=rng.standard_normal((12, 14, 14, D)).astype(np.float16),
                depth=rng.uniform(0.3, 4.0, (12, 14, 14)).astype(np.float32),
                semantics=rng.integers(0, 42, (12, 14, 14)).astype(np.uint8),
            )
    store = observations.open_store(root / "obs")
    tok = BertTokenizer()
    items = [
        InstrItem(f"{k}_0", str(k), "toy", p, 0.3 * k, t, tok.encode(t, 24))
        for k, (p, t) in enumerate(zip(PATHS, TEXTS))
    ]
    cfg = _cfg()
    inputs = inputs_lib.Inputs(
        items, scenes.Scenes(root / "conn"), store, dict(observations=str(root / "obs"))
    )
    build.build_maps(cfg, root / "maps", inputs=inputs, shard_size=4, progress=False)
    ds = dataset.open_maps(root / "maps", store=store)
    assert len(ds) == sum(map(len, PATHS)) and len(T.eligible_indices(ds, "mlm")) == len(PATHS)
    return cfg, ds, T.ExampleBuilder(cfg, tok)


def _pipe(world, **kw):
    cfg, ds, builder = world
    kw.setdefault("process_index", 0)
    kw.setdefault("process_count", 1)
    kw.setdefault("num_workers", 0)
    return I.TrainPipeline(kw.pop("cfg", cfg), ds, builder=builder, **kw)


def _take(pipe, n):
    with pipe:
        return [next(pipe) for _ in range(n)]


def _same(a: I.Batch, b: I.Batch) -> bool:
    return (
        a.step == b.step
        and a.task == b.task
        and np.array_equal(a.indices, b.indices)
        and np.array_equal(a.epochs, b.epochs)
        and a.arrays.keys() == b.arrays.keys()
        and all(np.array_equal(a.arrays[k], b.arrays[k]) for k in a.arrays)
    )


def _stream(batches, task):
    """(indices, epochs) of one task's rows in step order."""
    bs = [b for b in batches if b.task == task]
    return np.concatenate([b.indices for b in bs]), np.concatenate([b.epochs for b in bs])


# ---- layout and order -------------------------------------------------------------------------


def test_batches_have_the_layout_of_the_batch_spec_and_the_drawn_task(world):
    cfg, ds, _ = world
    full = set(T.eligible_indices(ds, "mlm").tolist())
    batches = _take(_pipe(world), 16)
    assert {b.task for b in batches} == set(NAMES)
    for s, b in enumerate(batches):
        assert b.step == s and b.task == T.task_for_step(0, s, NAMES, RATIOS)
        spec = batch_lib.batch_spec(cfg, tasks=(b.task,))
        assert list(b.arrays) == list(spec)
        for k, v in spec.items():
            assert b.arrays[k].shape == (4, *v.shape) and b.arrays[k].dtype == v.dtype, k
        assert b.indices.dtype == np.int64 and b.valid.all()
        if b.task == "mlm":
            assert set(b.indices.tolist()) <= full  # MLM reads only full-path samples


def test_same_seed_same_batches_and_another_seed_another_order(world):
    a = _take(_pipe(world), 8)
    b = _take(_pipe(world), 8)
    assert all(_same(x, y) for x, y in zip(a, b))
    c = _take(_pipe(world, seed=1), 8)
    assert [x.task for x in a] != [x.task for x in c] or not all(
        np.array_equal(x.indices, y.indices) for x, y in zip(a, c)
    )


def test_each_epoch_reads_every_eligible_sample_once_then_reshuffles(world):
    cfg, ds, builder = world
    batches = _take(_pipe(world, tasks=("mlm",), ratios=(1,)), 6)  # 24 rows of 7 samples
    idx, ep = _stream(batches, "mlm")
    eligible = T.eligible_indices(ds, "mlm")
    assert np.array_equal(ep, np.repeat([0, 1, 2, 3], 7)[:24])  # epochs follow without a gap
    orders = [idx[ep == e] for e in range(3)]
    for o in orders:
        assert sorted(o.tolist()) == eligible.tolist()
    assert not np.array_equal(orders[0], orders[1]) and not np.array_equal(orders[1], orders[2])
    assert batches[1].epochs.tolist() == [0, 0, 0, 1]  # row 7 opens epoch 1
    # each row is built with its own epoch's masks (MLM masks differ between epochs)
    differs = 0
    for b in batches:
        for r, (i, e) in enumerate(zip(b.indices, b.epochs)):
            want = builder.example(ds, int(i), "mlm", 0, int(e))
            assert all(np.array_equal(b.arrays[k][r], v) for k, v in want.items()), (i, e)
            other = builder.example(ds, int(i), "mlm", 0, int(e) + 1)
            differs += not np.array_equal(other["txt_ids"], want["txt_ids"])
    assert differs >= 12


# ---- state --------------------------------------------------------------------------------------


def test_resume_from_a_saved_state_continues_exactly(world):
    whole = _take(_pipe(world), 18)
    first = _pipe(world)
    with first:
        for _ in range(13):
            next(first)
        state = json.loads(json.dumps(first.get_state()))  # JSON-able
    assert state["step"] == 13 and state["version"] == I.STATE_VERSION
    # the cursors count each task's rows so far (4 per step of that task)
    for t in NAMES:
        n = len(first.eligible[t])
        rows = 4 * sum(b.task == t for b in whole[:13])
        assert state["cursors"][t] == [rows // n, rows % n], t
    again = _pipe(world)
    again.set_state(state)
    rest = _take(again, 5)  # steps 13..17, MSI's first at 15
    assert len(rest) == 5 and all(_same(x, y) for x, y in zip(rest, whole[13:]))
    also = _take(_pipe(world, state=state), 1)  # the constructor's state= does the same
    assert _same(also[0], whole[13])


def test_a_state_of_another_order_is_refused(world):
    state = _pipe(world).get_state()
    with pytest.raises(ValueError, match="batch_size: saved 4, now 8"):
        _pipe(world, batch_size=8).set_state(state)
    with pytest.raises(ValueError, match="seed"):
        _pipe(world, seed=3).set_state(state)
    with pytest.raises(ValueError, match="outside"):
        _pipe(world).set_state({**state, "cursors": {**state["cursors"], "mlm": [0, 7]}})


# ---- hosts and devices --------------------------------------------------------------------------


def test_two_processes_rows_concatenate_to_the_single_process_batch(world):
    one = _take(_pipe(world), 16)
    halves = [_take(_pipe(world, process_index=p, process_count=2), 16) for p in (0, 1)]
    for s, g in enumerate(one):
        a, b = halves[0][s], halves[1][s]
        assert a.task == b.task == g.task and len(a.indices) == 2
        assert np.array_equal(np.concatenate([a.indices, b.indices]), g.indices)
        for k in g.arrays:
            assert np.array_equal(np.concatenate([a.arrays[k], b.arrays[k]]), g.arrays[k]), k
    with pytest.raises(ValueError, match="not divisible"):
        _pipe(world, process_index=0, process_count=3)


def test_to_global_shards_the_batch_over_the_data_axis(world):
    jax = pytest.importorskip("jax")
    from jax.sharding import Mesh
    from jax.sharding import PartitionSpec as P

    if len(jax.devices()) < 8:
        pytest.skip("needs the 8 fake CPU devices of conftest.py")
    mesh = Mesh(np.array(jax.devices()[:8]).reshape(4, 2), ("data", "model"))
    cfg, ds, builder = world
    default = I.TrainPipeline(cfg, ds, builder=builder, num_workers=0)  # jax's process 0 of 1
    assert default.rows.tolist() == [0, 1, 2, 3]
    b = _take(_pipe(world, batch_size=8), 1)[0]  # one process holds all 8 rows
    g = I.to_global(b, mesh)
    assert g.keys() == b.arrays.keys()
    for k, v in g.items():
        assert v.shape == b.arrays[k].shape and v.dtype == b.arrays[k].dtype, k
        assert np.array_equal(np.asarray(v), b.arrays[k]), k
        assert v.sharding.spec == P("data")
        for shard in v.addressable_shards:  # 2 rows per data slice, repeated over 'model'
            rows = shard.index[0]
            assert shard.data.shape[0] == 2
            assert np.array_equal(np.asarray(shard.data), b.arrays[k][rows]), k


@pytest.mark.slow  # 26 s on 2 cores: out of the default suite for CI's 10 minutes
def test_workers_give_the_batches_of_the_in_process_pipeline(world):
    ref = _take(_pipe(world), 7)
    got = _take(_pipe(world, num_workers=2), 4)
    assert all(_same(x, y) for x, y in zip(got, ref[:4]))
    state = _pipe(world)
    with state:
        for _ in range(4):
            next(state)
        st = state.get_state()
    more = _take(_pipe(world, num_workers=1, state=st), 3)  # restart in a worker
    assert all(_same(x, y) for x, y in zip(more, ref[4:]))
    cfg, ds, builder = world
    ev = [
        list(
            I.EvalPipeline(
                cfg,
                ds,
                builder=builder,
                tasks=("mlm",),
                num_workers=w,
                process_index=0,
                process_count=1,
            )
        )
        for w in (0, 1)
    ]
    assert len(ev[0]) == 2 and all(
        _same(x, y) and np.array_equal(x.valid, y.valid) for x, y in zip(*ev)
    )


class _SlowBuilder:
    """An ExampleBuilder taking 0.1 s per example: 0.4 s per batch of 4."""

    def __init__(self, inner):
        self.inner = inner

    def example(self, *a, **kw):
        time.sleep(0.1)
        return self.inner.example(*a, **kw)


def test_prefetch_hides_the_data_time_and_the_wait_is_measured(world):
    cfg, ds, builder = world
    p = I.TrainPipeline(
        cfg,
        ds,
        builder=_SlowBuilder(builder),
        num_workers=0,
        prefetch=2,
        process_index=0,
        process_count=1,
    )
    with p:
        next(p)
        first = p.wait_seconds
        assert first >= 0.35  # nothing was ready: the consumer waited for a whole batch
        time.sleep(1.5)  # the consumer "trains"; the thread fills its 2 slots meanwhile
        next(p), next(p)
        assert p.wait_seconds - first < 0.2  # without a background thread: >= 0.8 s
        next(p), next(p)  # the queue is empty again: the wait grows
        assert p.wait_seconds - first >= 0.3
        assert p.stats()["batches"] == 5 and p.stats()["examples"] == 20


# ---- evaluation ---------------------------------------------------------------------------------


def test_eval_covers_each_sample_once_with_the_padding_masked(world):
    cfg, ds, builder = world
    ev = I.EvalPipeline(
        cfg, ds, builder=builder, batch_size=4, num_workers=0, process_index=0, process_count=1
    )
    batches = list(ev)
    for t in NAMES:
        e = T.eligible_indices(ds, t)
        bs = [b for b in batches if b.task == t]
        assert len(bs) == -(-len(e) // 4) == ev.num_batches()[t]
        idx = np.concatenate([b.indices for b in bs])
        valid = np.concatenate([b.valid for b in bs])
        assert idx[valid].tolist() == e.tolist()  # each once, in order, no shuffle
        assert (~valid).sum() == 4 * len(bs) - len(e) > 0  # 7 and 21 are not multiples of 4
        spec = batch_lib.batch_spec(cfg, tasks=(t,))
        for b in bs:
            extra = (
                {I.OTHER_TEXT[0]: spec["txt_ids"], I.OTHER_TEXT[1]: spec["txt_mask"]}
                if t == "hsap"
                else {}
            )
            assert {k: (v.shape[1:], v.dtype) for k, v in b.arrays.items()} == {
                k: (s.shape, s.dtype) for k, s in {**spec, **extra}.items()
            }
    # a valid-weighted metric over the padded batches = the metric over the split's samples
    hs = [b for b in batches if b.task == "hsap"]
    got = sum(float((b.arrays["hsap_target"] * b.valid).sum()) for b in hs) / sum(
        int(b.valid.sum()) for b in hs
    )
    want = np.mean([int(ds[i]["hsap_target"]) for i in T.eligible_indices(ds, "hsap")])
    assert got == pytest.approx(want)
    # the pass is fixed: again, and split over two processes, the same rows and masks
    again = list(ev)
    halves = [
        list(
            I.EvalPipeline(
                cfg,
                ds,
                builder=builder,
                batch_size=4,
                num_workers=0,
                process_index=p,
                process_count=2,
            )
        )
        for p in (0, 1)
    ]
    for b, c, h0, h1 in zip(batches, again, *halves):
        assert _same(b, c) and np.array_equal(b.valid, c.valid)
        assert np.array_equal(np.concatenate([h0.valid, h1.valid]), b.valid)
        for k in b.arrays:
            assert np.array_equal(np.concatenate([h0.arrays[k], h1.arrays[k]]), b.arrays[k])


def test_eval_hsap_rows_carry_the_instruction_of_the_sample_half_the_split_away(world):
    """The grounding check's other instruction: the k-th eligible HSAP sample is paired with
    the (k + n // 2) % n-th, read back from the dataset here."""
    cfg, ds, builder = world
    ev = I.EvalPipeline(
        cfg, ds, builder=builder, batch_size=4, num_workers=0, process_index=0, process_count=1
    )
    e = T.eligible_indices(ds, "hsap").tolist()
    n = len(e)
    seen = 0
    for b in ev:
        if b.task != "hsap":
            assert not set(I.OTHER_TEXT) & set(b.arrays)
            continue
        for r, (i, ok) in enumerate(zip(b.indices, b.valid)):
            if not ok:
                continue
            partner = ds[e[(e.index(int(i)) + n // 2) % n]]
            assert np.array_equal(b.arrays["other_txt_ids"][r], partner["txt_ids"])
            assert np.array_equal(b.arrays["other_txt_mask"][r], partner["txt_mask"])
            seen += 1
    assert seen == n
    assert I.text_partners(np.array([3, 5, 9, 11, 20])) == {3: 9, 5: 11, 9: 20, 11: 3, 20: 5}


def test_repeats_make_a_sample_stand_that_many_times_in_each_epoch(world):
    cfg, ds, builder = world
    n = len(ds)
    rep = np.ones(n, np.int64)
    rep[[2, 5]] = 3  # samples 2 and 5 three times, the rest once
    batches = _take(_pipe(world, tasks=("hsap",), ratios=(1,), repeats={"hsap": rep}), 7)
    idx, ep = _stream(batches, "hsap")  # 28 rows: the first epoch has 23 + 4 = 27
    first = idx[ep == 0]
    assert len(first) == n + 4
    counts = np.bincount(first, minlength=n)
    assert counts[2] == counts[5] == 3 and (np.delete(counts, [2, 5]) == 1).all()
    # a state written with repeats is refused by a pipeline without them (another order)
    p = _pipe(world, tasks=("hsap",), ratios=(1,), repeats={"hsap": rep})
    with pytest.raises(ValueError):
        _pipe(world, tasks=("hsap",), ratios=(1,)).set_state(p.get_state())


def test_eval_max_samples_scores_an_evenly_spaced_fixed_subset(world):
    cfg, ds, builder = world
    small = config_lib.from_json_dict(config_lib.to_json_dict(cfg))
    config_lib.apply_override(small, "eval.max_samples", "5")
    ev = I.EvalPipeline(
        small, ds, builder=builder, batch_size=4, num_workers=0, process_index=0, process_count=1
    )
    hsap = T.eligible_indices(ds, "hsap")  # 23 samples: 0, 4, 9, 13, 18 (k * 23 // 5)
    assert ev.eligible["hsap"].tolist() == hsap[[0, 4, 9, 13, 18]].tolist()
    assert ev.eligible["mlm"].tolist() == T.eligible_indices(ds, "mlm")[[0, 1, 2, 4, 5]].tolist()
    assert I.evenly_spaced(np.arange(3), 5).tolist() == [0, 1, 2]
