"""Pre-training example builders (pretrain/tasks.py) against hand-computed expectations.

Masking statistics are checked against their closed forms (with the 'at least one' correction)
within 5 standard errors; the layout against ``batch.batch_spec``; the round trip on a hand-made
7-viewpoint world built into maps, through the tiny model and ``task_losses``.
"""

import json
import math
from types import SimpleNamespace

import numpy as np
import pytest

from bevbert_jax import batch as batch_lib
from bevbert_jax import testing
from bevbert_jax.config import load as config_lib
from bevbert_jax.errors import DataError
from bevbert_jax.pretrain import tasks as T
from bevbert_jax.world import inputs as inputs_lib
from bevbert_jax.world.tokenizers import BertTokenizer

CLS, SEP, PAD, MASK = 101, 102, 0, 103
BERT_WORDS = (1996, 29612)  # BERT-uncased: 'the' .. 'necessitated' (vocab.txt layout)


@pytest.fixture(scope="module")
def tok():
    return BertTokenizer()


def _cfg(**kw):
    return config_lib.load_config("tiny", kw)


def _text(n_words, L=24, first=2000):
    """[CLS] w1..wn [SEP] [PAD]...: ids, mask."""
    ids = np.zeros(L, np.int32)
    ids[0], ids[1 : 1 + n_words], ids[1 + n_words] = CLS, first + np.arange(n_words), SEP
    return ids, np.arange(L) < n_words + 2


def _mask(ids, m, rng, prob=0.15, P=24):
    return T.mask_tokens(
        ids,
        m,
        rng,
        prob=prob,
        mask_id=MASK,
        word_range=BERT_WORDS,
        special_ids=(CLS, SEP, PAD),
        max_predictions=P,
    )


# ---- the tokenizer's word range ---------------------------------------------------------------


def test_word_range_of_bert_uncased(tok):
    assert T.word_id_range(tok) == BERT_WORDS
    assert tok.id_to_token(1996) == "the" and tok.id_to_token(29611) == "necessitated"
    assert len(tok.id_to_token(1995)) == 1 and tok.id_to_token(29612) == "##!"


def test_word_range_of_a_small_vocab_and_of_sentencepiece(tmp_path):
    v = tmp_path / "vocab.txt"
    v.write_text(
        "\n".join(
            [
                "[PAD]",
                "[unused0]",
                "[UNK]",
                "[CLS]",
                "[SEP]",
                "[MASK]",
                "a",
                "!",
                "go",
                "left",
                "##s",
                "right",
                "##a",
                "##!",
            ]
        )
        + "\n"
    )
    assert T.word_id_range(BertTokenizer(v)) == (8, 12)
    # XLM-R ids: <s>=0 <pad>=1 </s>=2 <unk>=3, pieces 4..n, <mask> = n + 1 (here n = 10)
    sp = SimpleNamespace(cls_id=0, pad_id=1, sep_id=2, unk_id=3, mask_id=11, vocab_size=12)
    assert T.word_id_range(sp) == (4, 11)
    broken = SimpleNamespace(cls_id=0, pad_id=1, sep_id=2, unk_id=3, mask_id=3, vocab_size=4)
    with pytest.raises(DataError, match="no clean range"):
        T.word_id_range(broken)


# ---- MLM masking ------------------------------------------------------------------------------


@pytest.mark.parametrize("p", [0.15, 0.4])
def test_mlm_masking_rate(p):
    n, draws = 20, 3000
    ids, m = _text(n)
    rng = np.random.default_rng(1)
    counts = np.array([_mask(ids, m, rng, prob=p)[3].sum() for _ in range(draws)])
    # Binomial(n, p) plus one forced token when none was drawn
    mean = n * p + (1 - p) ** n
    se = math.sqrt(n * p * (1 - p) / draws)
    assert abs(counts.mean() - mean) < 5 * se, (counts.mean(), mean)


def test_mlm_rate_comes_from_the_config(tok):
    cfg = _cfg(**{"tasks.mlm_mask_prob": 0.3, "model.max_mlm_predictions": 24})
    b = T.ExampleBuilder(cfg, tok)
    sample = testing.dummy_batch(cfg, 1, 0, tasks=("mlm",))
    sample = {k: v[0] for k, v in sample.items()}
    ids, m = _text(20)
    sample.update(txt_ids=ids, txt_mask=m)
    rng = np.random.default_rng(2)
    counts, n_mask = [], 0
    for _ in range(1500):
        e = b("mlm", sample, rng)
        k = int(e["mlm_weights"].sum())
        pos = e["mlm_positions"][:k]
        counts.append(k)
        n_mask += int(np.sum(e["txt_ids"][pos] == tok.mask_id))
        rest = np.setdiff1d(np.arange(24), pos)
        assert np.array_equal(e["txt_ids"][rest], ids[rest])
    se = math.sqrt(20 * 0.3 * 0.7 / 1500)
    assert abs(np.mean(counts) - 6.0) < 5 * se  # 20 * 0.3 (+ 0.7**20, negligible)
    assert abs(n_mask / np.sum(counts) - 0.8) < 0.02  # the example carries the masked ids


def test_examples_have_the_layout_of_the_batch_spec(tok):
    cfg = _cfg(**OBJ)
    b = T.ExampleBuilder(cfg, tok)
    x = _object_sample(cfg)
    x.update(  # loosely typed stored fields
        {k: x[k].astype(np.float64) for k in ("map_feats", "pano_feats", "msi_labels")},
        txt_ids=x["txt_ids"].astype(np.int64),
        txt_mask=x["txt_mask"].astype(np.int64),
        hsap_target=int(x["hsap_target"]),
        og_target=2,
    )
    for task in ("mlm", "hsap", "msi", "mrc", "og"):
        e = b(task, x, T.example_rng(0, 0, 0, task))
        spec = batch_lib.batch_spec(cfg, tasks=(task,))
        assert list(e) == list(spec), task
        for k, v in spec.items():
            assert e[k].shape == v.shape and e[k].dtype == v.dtype, (task, k)
    with pytest.raises(DataError, match="map_feats has shape"):
        b("msi", {**x, "map_feats": x["map_feats"][:-1]}, np.random.default_rng(0))
    with pytest.raises(DataError, match="'pano_mask'"):
        b("hsap", {k: v for k, v in x.items() if k != "pano_mask"}, None)


def test_mlm_80_10_10():
    ids, m = _text(20)
    rng = np.random.default_rng(3)
    kinds = np.zeros(3)
    for _ in range(3000):
        new, pos, labels, w = _mask(ids, m, rng, prob=0.3)
        k = int(w.sum())
        got, orig = new[pos[:k]], ids[pos[:k]]
        assert np.array_equal(labels[:k], orig)
        is_mask, is_keep = got == MASK, got == orig
        rand = ~is_mask & ~is_keep
        assert np.all((got[rand] >= BERT_WORDS[0]) & (got[rand] < BERT_WORDS[1]))
        kinds += [is_mask.sum(), rand.sum(), is_keep.sum()]
        # tokens not chosen are untouched
        rest = np.setdiff1d(np.arange(24), pos[:k])
        assert np.array_equal(new[rest], ids[rest])
    share = kinds / kinds.sum()
    se = np.sqrt(np.array([0.8 * 0.2, 0.09, 0.09]) / kinds.sum())
    assert np.all(np.abs(share - [0.8, 0.1, 0.1]) < 5 * se), share


def test_at_least_one_token_even_for_one_word():
    ids, m = _text(1)
    rng = np.random.default_rng(4)
    for prob in (1e-9, 0.15):
        for _ in range(50):
            new, pos, labels, w = _mask(ids, m, rng, prob=prob, P=6)
            assert w.tolist() == [1, 0, 0, 0, 0, 0]
            assert pos[0] == 1 and labels[0] == 2000
    # an instruction with no word at all has nothing to predict
    ids, m = _text(0)
    new, pos, labels, w = _mask(ids, m, rng, prob=0.5)
    assert w.sum() == 0 and np.array_equal(new, ids)


def test_padding_cls_and_sep_never_masked():
    ids, m = _text(5)
    ids[10:] = 3000  # junk ids beyond the mask: still padding
    rng = np.random.default_rng(5)
    seen = set()
    for _ in range(300):
        new, pos, labels, w = _mask(ids, m, rng, prob=0.95)
        chosen = pos[w > 0]
        assert set(chosen.tolist()) <= {1, 2, 3, 4, 5}
        seen |= set(chosen.tolist())
        assert new[0] == CLS and new[6] == SEP and np.array_equal(new[7:], ids[7:])
    assert seen == {1, 2, 3, 4, 5}


def test_at_most_p_predictions_a_random_subset_in_order():
    ids, m = _text(20)
    rng = np.random.default_rng(6)
    union = set()
    for _ in range(100):
        new, pos, labels, w = _mask(ids, m, rng, prob=0.999, P=6)
        assert w.tolist() == [1] * 6
        assert np.all(np.diff(pos) > 0)  # ascending, distinct
        assert np.array_equal(labels, ids[pos])
        rest = np.setdiff1d(np.arange(24), pos)
        assert np.array_equal(new[rest], ids[rest])  # beyond P: left as they were
        union |= set(pos.tolist())
    assert len(union) == 20


# ---- determinism and the task sampler ---------------------------------------------------------


def test_example_rng_is_a_function_of_its_key():
    def draw(*key):
        return T.example_rng(*key).random(6)

    ref = draw(0, 0, 0, "mlm")
    assert np.array_equal(ref, draw(0, 0, 0, "mlm"))
    for other in [(1, 0, 0, "mlm"), (0, 1, 0, "mlm"), (0, 0, 1, "mlm"), (0, 0, 0, "hsap")]:
        assert not np.allclose(ref, draw(*other)), other
    assert np.array_equal(draw(3, 1, 7, "masksem"), draw(3, 1, 7, "msi"))  # alias, same task
    with pytest.raises(ValueError):
        T.example_rng(-1, 0, 0, "mlm")
    with pytest.raises(ValueError):
        T.example_rng(0, 0, 0, "nope")


def test_builder_is_deterministic_per_example(tok):
    cfg = _cfg()
    b = T.ExampleBuilder(cfg, tok)
    batch = testing.dummy_batch(cfg, 2, 0, tasks=("mlm", "msi"))
    sample = {k: v[0] for k, v in batch.items()}
    ids, m = _text(20)
    sample.update(txt_ids=ids, txt_mask=m)
    for task, key in (("mlm", "mlm_positions"), ("msi", "msi_cells")):
        a = b(task, sample, T.example_rng(0, 0, 5, task))
        again = b(task, sample, T.example_rng(0, 0, 5, task))
        assert a.keys() == again.keys()
        assert all(np.array_equal(a[k], again[k]) for k in a)
        others = [
            b(task, sample, T.example_rng(s, e, i, task))[key]
            for s, e, i in ((1, 0, 5), (0, 1, 5), (0, 0, 6))
        ]
        assert all(not np.array_equal(a[key], o) for o in others), task


def test_task_sampler_frequencies_and_determinism():
    names, ratios = ("mlm", "hsap", "msi"), (5, 5, 1)
    n = 22000
    draws = [T.task_for_step(0, s, names, ratios) for s in range(n)]
    freq = np.array([draws.count(t) for t in names]) / n
    p = np.array(ratios) / 11
    assert np.all(np.abs(freq - p) < 5 * np.sqrt(p * (1 - p) / n)), freq
    assert draws[:50] == [T.task_for_step(0, s, names, ratios) for s in range(50)]
    assert draws[:50] != [T.task_for_step(1, s, names, ratios) for s in range(50)]
    # consecutive steps are not correlated: P(same task twice in a row) = sum p^2
    same = np.mean([a == b for a, b in zip(draws, draws[1:])])
    assert abs(same - np.sum(p**2)) < 0.02
    reverie = [
        T.task_for_step(3, s, ("mlm", "hsap", "mrc", "og"), (1, 1, 1, 1)) for s in range(4000)
    ]
    assert all(abs(reverie.count(t) / 4000 - 0.25) < 0.035 for t in ("mlm", "hsap", "mrc", "og"))
    zero = {T.task_for_step(0, s, ("mlm", "hsap", "msi"), (1, 0, 1)) for s in range(500)}
    assert zero == {"mlm", "msi"}
    with pytest.raises(ValueError):
        T.task_for_step(0, 0, ("mlm", "hsap"), (1,))


def test_eligible_indices_from_the_samples_table():
    # (instruction, record, t, L): a 3-viewpoint path (t = 0, 1, 2) and a 2-viewpoint one
    table = np.array([[0, 0, 0, 3], [0, 1, 1, 3], [0, 2, 2, 3], [1, 3, 0, 2], [1, 4, 1, 2]])
    ds = SimpleNamespace(samples=table, store=SimpleNamespace(fields={"semantics": None}))
    assert T.eligible_indices(ds, "mlm").tolist() == [2, 4]
    assert T.eligible_indices(ds, "og").tolist() == [2, 4]
    assert T.eligible_indices(ds, "sap").tolist() == [0, 1, 2, 3, 4]
    assert T.eligible_indices(ds, "msi").tolist() == [0, 1, 2, 3, 4]
    ds.store = SimpleNamespace(fields={"grid_feats": None})
    with pytest.raises(DataError, match="semantics"):
        T.eligible_indices(ds, "msi")
    assert T.eligible_indices(ds, "hsap").tolist() == [0, 1, 2, 3, 4]


# ---- MSI, HSAP, MRC, OG on hand-made samples --------------------------------------------------


def _sample(cfg, tasks, seed=0):
    x = testing.dummy_batch(cfg, 1, seed, tasks=tasks)
    return {k: v[0] for k, v in x.items()}


def test_msi_masks_observed_cells_and_zeroes_exactly_their_features(tok):
    cfg = _cfg(**{"tasks.msi_mask_prob": 0.3})
    b = T.ExampleBuilder(cfg, tok)
    s = cfg.maps.map_scale
    x = _sample(cfg, ("msi",))
    obs = np.zeros((s, s), bool)
    obs[1:5, 2:6] = True  # 16 observed cells
    x["map_mask"] = obs
    x["map_feats"] = np.where(
        obs[..., None], 1.0 + np.arange(s * s * 16).reshape(s, s, 16), 0.0
    ).astype(np.float32)
    x.pop("msi_cells")
    before = {k: np.copy(v) for k, v in x.items()}
    rng = np.random.default_rng(7)
    counts = []
    for _ in range(1500):
        e = b("msi", x, rng)
        c = e["msi_cells"]
        assert not np.any(c & ~obs)
        assert np.all(e["map_feats"][c] == 0)
        assert np.array_equal(e["map_feats"][~c], x["map_feats"][~c])
        assert np.array_equal(e["msi_labels"], x["msi_labels"])
        counts.append(c.sum())
    assert all(np.array_equal(before[k], x[k]) for k in x)  # the sample is not modified
    mean = 16 * 0.3 + 0.7**16
    assert abs(np.mean(counts) - mean) < 5 * math.sqrt(16 * 0.21 / 1500)
    x["map_mask"] = np.zeros((s, s), bool)  # nothing observed: nothing to mask
    assert not b("msi", x, rng)["msi_cells"].any()
    x.pop("msi_labels")
    with pytest.raises(DataError, match="msi_labels"):
        b("msi", x, rng)


def test_hsap_passes_the_targets_and_refuses_unchoosable_ones(tok):
    cfg = _cfg()
    b = T.ExampleBuilder(cfg, tok)
    x = _sample(cfg, ("hsap",), seed=3)
    e = b("hsap", x, np.random.default_rng(0))
    assert set(e) == set(batch_lib.batch_spec(cfg, tasks=("hsap",)))
    assert e["hsap_target"] == x["hsap_target"]
    assert e["hsap_local_target"] == x["hsap_local_target"]
    visited = int(np.flatnonzero(x["node_visited"])[0])
    with pytest.raises(DataError, match="hsap_target"):
        b("hsap", {**x, "hsap_target": np.int32(visited)}, None)
    off_local = int(np.flatnonzero(x["node_mask"] & (x["node_cell"] < 0) & ~x["node_visited"])[0])
    with pytest.raises(DataError, match="hsap_local_target"):
        b("hsap", {**x, "hsap_local_target": np.int32(off_local)}, None)
    assert b("hsap", {**x, "hsap_target": np.int32(-1)}, None)["hsap_target"] == -1


OBJ = {"model.obj_feat_dim": 8, "model.obj_prob_size": 5}


def _object_sample(cfg):
    """Current step 2 (node_step_ids max 3) with objects 0 and 2; step 0 has object 1, step 1
    objects 0 and 2 (other steps' objects must keep their features)."""
    x = _sample(cfg, ("hsap", "msi", "mrc", "og"))
    x.pop("msi_cells")
    t, o = cfg.maps.max_steps, cfg.model.max_objects
    x["node_step_ids"] = np.array([0, 1, 2, 3] + [0] * (len(x["node_step_ids"]) - 4), np.int32)
    om = np.zeros((t, o), bool)
    om[2, [0, 2]] = True
    om[0, 1] = True
    om[1, [0, 2]] = True
    x["obj_mask"] = om
    x["obj_feats"] = np.where(om[..., None], 1.0, 0.0).astype(np.float32) * np.arange(1, 9)
    probs = np.zeros((o, 5), np.float32)
    probs[0], probs[2] = [0.5, 0.5, 0, 0, 0], [0, 0, 0, 0, 1]
    x["mrc_probs"], x["og_target"] = probs, np.int32(2)
    x.pop("mrc_mask")
    return x


def test_mrc_masks_current_objects_and_zeroes_their_features(tok):
    cfg = _cfg(**OBJ)
    b = T.ExampleBuilder(cfg, tok)
    x = _object_sample(cfg)
    rng = np.random.default_rng(8)
    masked = np.zeros(3)
    for _ in range(600):
        e = b("mrc", x, rng)
        mm = e["mrc_mask"]
        assert mm.any() and not mm[1]  # object 1 is real only at step 0
        hide = np.zeros_like(x["obj_mask"])
        hide[2] = mm
        assert np.all(e["obj_feats"][hide] == 0)
        assert np.array_equal(e["obj_feats"][~hide], x["obj_feats"][~hide])
        assert np.array_equal(e["mrc_probs"], x["mrc_probs"])
        masked += mm
    # each of the 2 objects: P(chosen) = p + (1 - p)^2 / 2 with the 'at least one' rule
    p = T.MRC_MASK_PROB
    want = p + (1 - p) ** 2 / 2
    assert np.all(np.abs(masked[[0, 2]] / 600 - want) < 5 * math.sqrt(want * (1 - want) / 600))


def test_og_passes_a_current_object_and_refuses_others(tok):
    cfg = _cfg(**OBJ)
    b = T.ExampleBuilder(cfg, tok)
    x = _object_sample(cfg)
    assert b("og", x, None)["og_target"] == 2
    assert b("og", {**x, "og_target": np.int32(-1)}, None)["og_target"] == -1
    with pytest.raises(DataError, match="og_target"):
        b("og", {**x, "og_target": np.int32(1)}, None)  # object 1 is not at the current step
    with pytest.raises(DataError, match="obj_feat_dim"):
        T.ExampleBuilder(_cfg(), tok)("og", x, None)


# ---- the round trip: hand-made world -> maps -> builders -> tiny model -> losses --------------

IDS = ["A", "B", "C", "D", "E", "F", "G"]
POS = [[0, 0, 1.5], [0, 2, 1.5], [3, 2, 1.5], [-1, 0, 1.5], [0, 5.5, 1.5], [3, 5, 2.5], [2, 0, 1.5]]
EDGES = [(0, 1), (0, 3), (0, 6), (1, 2), (1, 4), (2, 5), (2, 6), (4, 5)]
D = 16  # tiny config: view and grid features


def _write_store(path, rng, semantics=True):
    from bevbert_jax.world import observations

    obs = {}
    for i, vp in enumerate(IDS):
        o = dict(
            view_feats=(rng.standard_normal((36, D)) + i).astype(np.float16),
            grid_feats=rng.standard_normal((12, 14, 14, D)).astype(np.float16),
            depth=rng.uniform(0.3, 4.0, (12, 14, 14)).astype(np.float32),
        )
        if semantics:
            o["semantics"] = rng.integers(0, 42, (12, 14, 14)).astype(np.uint8)
        obs[vp] = o
    fields = {f: (a.shape, a.dtype) for f, a in obs["A"].items()}
    with observations.ArrayStoreWriter(path, fields, shard_size=4) as w:
        for vp, arrays in obs.items():
            w.add("toy", vp, **arrays)
    return observations.open_store(path)


_TOY_ITEMS: list = []  # the toy_maps instructions, for tests that build a second maps folder


@pytest.fixture(scope="module")
def toy_maps(tmp_path_factory, tok):
    from bevbert_jax.maps import build, dataset
    from bevbert_jax.world import scenes
    from bevbert_jax.world.instructions import InstrItem

    root = tmp_path_factory.mktemp("toy")
    (root / "conn").mkdir()
    data = scenes.to_connectivity(IDS, np.array(POS, float), EDGES)
    (root / "conn" / "toy_connectivity.json").write_text(json.dumps(data))
    store = _write_store(root / "obs", np.random.default_rng(0))
    texts = [
        "walk past the sofa and turn left into the kitchen",
        "go straight then stop at the door",
        "exit the bedroom and wait by the stairs on your right",
    ]
    paths = [["A", "B", "C"], ["D", "A", "G", "C"], ["A", "B", "E", "F"]]
    items = [
        InstrItem(f"{k}_0", str(k), "toy", p, 0.3 * k, t, tok.encode(t, 24))
        for k, (p, t) in enumerate(zip(paths, texts))
    ]
    _TOY_ITEMS[:] = items
    cfg = _cfg()
    inputs = inputs_lib.Inputs(
        items, scenes.Scenes(root / "conn"), store, dict(observations=str(root / "obs"))
    )
    build.build_maps(cfg, root / "maps", inputs=inputs, shard_size=4, progress=False)
    return cfg, root, dataset.open_maps(root / "maps", store=store)


def test_eligible_indices_on_built_maps(toy_maps):
    from bevbert_jax.maps import build, dataset
    from bevbert_jax.world import scenes

    cfg, root, ds = toy_maps
    full = T.eligible_indices(ds, "mlm")
    assert len(ds) == 3 + 4 + 4 and len(full) == 3
    for i in full:
        meta = ds.meta(int(i))
        assert meta["t"] == meta["path_len"] - 1 and len(meta["vps"]) == meta["path_len"]
    assert T.eligible_indices(ds, "msi").tolist() == list(range(len(ds)))
    bare = _write_store(root / "obs_nosem", np.random.default_rng(0), semantics=False)
    inputs = inputs_lib.Inputs(
        _TOY_ITEMS, scenes.Scenes(root / "conn"), bare, dict(observations=str(root / "obs_nosem"))
    )
    build.build_maps(cfg, root / "maps_nosem", inputs=inputs, shard_size=4, progress=False)
    with pytest.raises(DataError, match="semantics"):
        T.eligible_indices(dataset.open_maps(root / "maps_nosem", store=bare), "msi")


def test_round_trip_through_the_tiny_model_and_losses(toy_maps, tok):
    jax = pytest.importorskip("jax")
    from bevbert_jax.models import bevbert
    from bevbert_jax.pretrain.losses import reduce_loss, task_losses

    cfg, _, ds = toy_maps
    b = T.ExampleBuilder(cfg, tok)
    batches = {}
    for task in ("mlm", "hsap", "msi"):
        idx = T.eligible_indices(ds, task)[:4]
        ex = [b.example(ds, i, task, seed=0, epoch=0) for i in idx]
        x = T.collate(ex)
        spec = batch_lib.batch_spec(cfg, tasks=(task,))
        assert set(x) == set(spec), task
        for k, v in spec.items():
            assert x[k].shape == (len(idx),) + v.shape and x[k].dtype == v.dtype, (task, k)
        batches[task] = x
    # MLM's labels are the instruction's words; [MASK] sits at the masked positions only
    m = batches["mlm"]
    w = m["mlm_weights"] > 0
    assert w.sum(1).min() >= 1
    orig = np.stack([ds[int(i)]["txt_ids"] for i in T.eligible_indices(ds, "mlm")[:4]])
    got = np.take_along_axis(orig, m["mlm_positions"], 1)
    assert np.array_equal(got[w], m["mlm_labels"][w])
    assert not np.isin(m["mlm_labels"][w], [CLS, SEP, PAD]).any()

    model = bevbert.from_config(cfg)
    params = jax.jit(lambda k: bevbert.init_params(model, cfg, k))(jax.random.key(0))
    for task, x in batches.items():
        out = jax.jit(lambda p, x, task=task: model.apply({"params": p}, x, task))(params, x)
        values, weights = task_losses(task, out, x)
        loss = float(reduce_loss(values, weights))
        assert np.isfinite(loss) and float(np.sum(weights)) > 0, task
        assert loss < 1e6, (task, loss)  # no target on a masked logit


def test_object_examples_through_the_tiny_model_and_losses(tok):
    jax = pytest.importorskip("jax")
    from bevbert_jax.models import bevbert
    from bevbert_jax.pretrain.losses import reduce_loss, task_losses

    cfg = _cfg(**OBJ)
    tasks = ("mrc", "hsap", "og")
    b = T.ExampleBuilder(cfg, tok)
    x0 = _object_sample(cfg)
    model = bevbert.from_config(cfg, tasks=tasks)
    params = jax.jit(lambda k: bevbert.init_params(model, cfg, k))(jax.random.key(0))
    for task in ("mrc", "og"):
        x = T.collate([b(task, x0, T.example_rng(0, 0, i, task)) for i in range(2)])
        assert set(x) == set(batch_lib.batch_spec(cfg, tasks=(task,)))
        out = jax.jit(lambda p, x, task=task: model.apply({"params": p}, x, task))(params, x)
        values, weights = task_losses(task, out, x)
        loss = float(reduce_loss(values, weights))
        assert np.isfinite(loss) and 0 < loss < 1e6 and float(np.sum(weights)) > 0, task
