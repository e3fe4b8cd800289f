"""navigate.policy and navigate.rollout on a tiny synthetic world with random parameters.

What is checked, each against an independent computation:

- the replayed loss's logits are the logits the rollout acted on (teacher and argmax rollouts);
- one online step equals the offline model (``model.apply(..., 'hsap')`` on the standard batch
  layout) on the same inputs, with the metric map built by the numpy builder from the store;
- the loss is a numpy cross-entropy of those logits against the recorded labels;
- the policy step compiles once per bucket, finished episodes leave the batch;
- the rematerialised gradient equals whole-episode autograd;
- the packed replay (labelled rows only) equals the step-by-step replay, loss and gradient;
- a store missing a viewpoint the graph reaches is refused before any model call.
"""

from __future__ import annotations

import collections
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bevbert_jax import batch as batch_lib
from bevbert_jax import geometry, testing
from bevbert_jax.config import load as config_lib
from bevbert_jax.errors import DataError
from bevbert_jax.maps import metric
from bevbert_jax.models import bevbert
from bevbert_jax.navigate import agent
from bevbert_jax.navigate import rollout as rollout_lib
from bevbert_jax.navigate.env import NavEnv
from bevbert_jax.navigate.policy import bucket_for
from bevbert_jax.world import observations, scenes


def _agent(root, spec: str = "tiny") -> dict:
    """A tiny world made at ``root``, its train episodes and a random-parameter agent on it."""
    from bevbert_jax import synthetic

    cfg = config_lib.load_config(spec, [*testing.TINY_WORLD, f"data.root={root}"], stage="finetune")
    synthetic.make_world(cfg, root, progress=False, log=None)
    env = NavEnv.from_config(cfg)
    _, eps = agent.load_split(cfg, "train")
    model = bevbert.from_config(cfg)
    params = jax.jit(lambda k: bevbert.init_params(model, cfg, k))(jax.random.key(0))
    policy = agent.make_policy(cfg, model, env)
    return dict(root=root, cfg=cfg, env=env, eps=eps, model=model, params=params, policy=policy)


@pytest.fixture(scope="module")
def nav(tmp_path_factory):
    return _agent(tmp_path_factory.mktemp("navpolicy") / "world")


def _varied(eps, n):
    """``n`` episodes with different path lengths where the split has them (they end at
    different steps of a teacher rollout)."""
    by_len = {}
    for e in eps:
        by_len.setdefault(len(e.path), e)
    picked = sorted(by_len.values(), key=lambda e: -len(e.path))[:n]
    rest = [e for e in eps if e not in picked]
    return picked + rest[: n - len(picked)]


@pytest.fixture(scope="module")
def recorded(nav):
    """Teacher and argmax rollouts of the same 4 episodes, recorded, and their replays."""
    policy, params = nav["policy"], nav["params"]
    eps = _varied(nav["eps"], nav["cfg"].batch_size)
    replay = jax.jit(lambda p, e: policy.episode_loss(p, e, jax.random.key(1), deterministic=True))
    out = {}
    for mode in ("teacher", "argmax"):
        logs, rec = rollout_lib.rollout(
            policy, params, nav["env"], eps, mode=mode, record=True, teacher_scores=True
        )
        episodes = rec.episodes(0.2 if mode == "teacher" else 1.0)
        loss, aux = replay(params, episodes)
        out[mode] = dict(logs=logs, rec=rec, episodes=episodes, loss=loss, aux=aux)
    return eps, out


def _taken(logs, t_max):
    """bool [E, T]: the steps each episode decided at."""
    m = np.zeros((len(logs), t_max), bool)
    for i, e in enumerate(logs):
        m[i, : len(e["decisions"])] = True
    return m


@pytest.mark.parametrize("mode", ["teacher", "argmax"])
def test_replayed_logits_are_the_rollouts(recorded, nav, mode):
    eps, runs = recorded
    r = runs[mode]
    replayed = np.asarray(r["aux"]["logits"]).swapaxes(0, 1)  # [E, T, N]
    taken = _taken(r["logs"], replayed.shape[1])
    assert taken.sum() > len(eps)  # more than one step per episode on average
    np.testing.assert_allclose(replayed[taken], r["rec"].logits[taken], rtol=1e-5, atol=1e-5)
    assert not np.isfinite(r["rec"].logits[~taken]).any()  # steps not taken are not recorded


def test_teacher_rollout_walks_the_expert_path(recorded, nav):
    """Teacher forcing decides once on every expert-path node (the last one stops)."""
    eps, runs = recorded
    max_steps = int(nav["cfg"].agent.max_steps)
    lens = set()
    for ep, log in zip(eps, runs["teacher"]["logs"]):
        want = list(ep.path[:max_steps])
        assert log["decisions"] == want
        assert [s[0] for s in log["trajectory"]] == want
        lens.add(len(want))
        if len(ep.path) <= max_steps:
            assert log["stop_reason"] == "stop"
    assert len(lens) > 1  # the episodes end at different steps (used by the bucket test)


def _arrival_headings(log):
    """The agent's heading at each decision, from the trajectory: the decision at step t is
    where move t-1 ended (a shortest path reaches its end only at its end)."""
    traj, out, p = log["trajectory"], [], 0
    for t, vp in enumerate(log["decisions"]):
        if t:
            p = next(k for k in range(p + 1, len(traj)) if traj[k][0] == vp)
        assert traj[p][0] == vp
        out.append(traj[p][1])
    return out


def _kappa1(graph, decisions, t):
    """The kappa=1 nodes at step t by hand: the current viewpoint and every visited viewpoint
    adjacent to it (both visited, so the agent knows that edge, and an edge is the shortest
    path between its ends)."""
    cur = decisions[t]
    return {cur} | {v for v in decisions[:t] if graph.has_edge(cur, v)}


def test_online_step_equals_the_offline_model(recorded, nav):
    cfg, env, model, params = nav["cfg"], nav["env"], nav["model"], nav["params"]
    assert int(cfg.maps.kappa) == 1  # _kappa1
    eps, runs = recorded
    s = batch_lib.sizes(cfg)
    fwd = jax.jit(lambda p, b: model.apply({"params": p}, b, "hsap", True)["fused_logits"])
    checked = 0
    for mode in ("teacher", "argmax"):
        host, logs, logits = runs[mode]["rec"].host, runs[mode]["logs"], runs[mode]["rec"].logits
        for i, (ep, log) in enumerate(zip(eps, logs)):
            g = env.graph(ep.scan)
            headings = _arrival_headings(log)
            assert headings[0] == pytest.approx(ep.heading)
            n_steps = len(log["decisions"])
            for t in sorted({0, n_steps // 2, n_steps - 1}):
                vps = sorted(_kappa1(g, log["decisions"], t))
                if len(vps) > int(cfg.maps.max_kappa_nodes):
                    continue  # truncated by the config: the order of the cut is the code's
                cur = log["decisions"][t]
                obs = [env.observe(ep.scan, v, 0.0) for v in vps]
                feats, counts = metric.build_metric_map(
                    np.stack([o.grid_feats for o in obs]),
                    np.stack([o.depth for o in obs]),
                    np.tile(geometry.MAP_VIEW_HEADINGS, (len(vps), 1)),
                    np.stack([g.position(v) for v in vps]),
                    g.position(cur),
                    headings[t],
                    map_scale=int(cfg.maps.map_scale),
                    cell_size=float(cfg.maps.cell_size),
                    height_threshold=float(cfg.maps.height_threshold),
                )
                # the recorded panoramas are the store's views of the viewpoints walked
                for k in range(t + 1):
                    want = env.observe(ep.scan, log["decisions"][k], 0.0).view_feats
                    np.testing.assert_allclose(host["pano_feats"][i, k, : geometry.NUM_VIEWS], want)
                walked = np.arange(s["T"]) <= t  # later steps: not observed yet
                b = {
                    "txt_ids": ep.txt_ids,
                    "txt_mask": ep.txt_mask,
                    "map_feats": feats,
                    "map_mask": counts > 0,
                }
                for k in ("pano_feats", "pano_angles", "pano_nav_types", "pano_mask"):
                    x = host[k][i]
                    b[k] = np.where(walked.reshape((-1,) + (1,) * (x.ndim - 1)), x, 0)
                for k in (
                    "node_view_idx",
                    "node_view_w",
                    "node_step_ids",
                    "node_loc_fts",
                    "node_mask",
                    "node_visited",
                    "node_dists",
                    "node_cell",
                    "map_nav",
                    "map_start_loc_fts",
                ):
                    b[k] = host[k][i, t]
                spec = {f.name: f.dtype for f in batch_lib.FIELDS}
                b = {k: jnp.asarray(np.asarray(v, spec[k])[None]) for k, v in b.items()}
                offline = np.asarray(fwd(params, b))[0]
                np.testing.assert_allclose(offline, logits[i, t], rtol=1e-4, atol=1e-4)
                checked += 1
    assert checked >= 8


def test_loss_is_the_weighted_cross_entropy(recorded, nav):
    cfg = nav["cfg"]
    _, runs = recorded
    for mode, weight in (("teacher", 0.2), ("argmax", 1.0)):
        r = runs[mode]
        logits = np.asarray(r["aux"]["logits"], np.float64).swapaxes(0, 1)  # [E, T, N]
        target = r["rec"].host["target"]
        total, n = 0.0, 0
        for e in range(target.shape[0]):
            for t in range(target.shape[1]):
                if target[e, t] < 0:
                    continue
                z = logits[e, t]
                logp = z - z.max() - np.log(np.exp(z - z.max()).sum())
                total += -logp[target[e, t]] * weight
                n += 1
        taken = _taken(r["logs"], target.shape[1])
        assert n == taken.sum()  # every step taken has a label (the expert always has one)
        assert int(r["aux"]["steps"]) == n
        assert float(r["loss"]) == pytest.approx(total / int(cfg.batch_size), rel=1e-5)


def test_one_compile_per_bucket_and_finished_episodes_leave(nav, monkeypatch):
    cfg, env, params, policy = nav["cfg"], nav["env"], nav["params"], nav["policy"]
    b_max = int(cfg.batch_size)
    calls = []
    real = policy.step

    def spy(params, bufs, txt, txt_mask, rows, t, step):
        calls.append((len(rows), int((np.asarray(rows) < b_max).sum()), int(t[0])))
        return real(params, bufs, txt, txt_mask, rows, t, step)

    monkeypatch.setattr(policy, "step", spy)
    eps = _varied(nav["eps"], b_max)
    seen_sizes = set()
    for n in (b_max, 3, 1, 2, b_max):
        calls.clear()
        logs, _ = rollout_lib.rollout(
            policy, params, env, eps[:n], mode="teacher", teacher_scores=True
        )
        lens = [len(e["decisions"]) for e in logs]
        assert len(calls) == max(lens)
        for size, real_rows, t in calls:
            running = sum(k > t for k in lens)  # episodes still deciding at step t
            assert real_rows == running
            assert size == bucket_for(running, b_max)
            seen_sizes.add(size)
    assert {1, 2, b_max} <= seen_sizes  # smaller buckets were used
    # each bucket traced once, whatever ran before on this policy (the other tests' rollouts)
    assert policy.traces["text"] == 1
    steps = {k: v for k, v in policy.traces.items() if k.startswith("step/")}
    assert {f"step/{b}" for b in seen_sizes} <= set(steps) and set(steps.values()) == {1}


@pytest.mark.slow  # two compiles of the episode's gradient (~50 s on 2 cores)
def test_remat_gradient_equals_whole_episode_autograd(recorded, nav):
    policy, params = nav["policy"], nav["params"]
    _, runs = recorded
    episodes = runs["teacher"]["episodes"]

    def grad(remat):
        f = lambda p: policy.episode_loss(p, episodes, jax.random.key(3), remat=remat)[0]
        return jax.jit(jax.grad(f))(params)

    g1, g0 = grad(True), grad(False)
    leaves = jax.tree_util.tree_leaves_with_path(g0)
    assert sum(float(jnp.abs(x).sum()) > 0 for _, x in leaves) > len(leaves) // 2
    for (path, a), b in zip(leaves, jax.tree_util.tree_leaves(g1)):
        np.testing.assert_allclose(
            np.asarray(b), np.asarray(a), rtol=1e-4, atol=1e-6, err_msg=jax.tree_util.keystr(path)
        )


def test_pack_rows_orders_each_shards_labelled_rows_first():
    """pack_rows against a loop over the rows: in each shard the labelled (episode, step) rows
    come first, in (episode, step) order, then the others; chunk c holds each shard's packed
    rows c * E/G ... (c + 1) * E/G - 1, every row stays in its shard, and a chunk is active
    when it holds a labelled row."""
    from bevbert_jax.navigate.policy import pack_rows

    rng = np.random.default_rng(0)
    e, t, groups = 6, 5, 2
    labelled = rng.random((e, t)) < 0.4
    labelled[3:] = False  # the second shard: one labelled row only
    labelled[4, 2] = True
    got = {k: np.asarray(v) for k, v in pack_rows(jnp.asarray(labelled), groups).items()}
    el = e // groups
    for g in range(groups):
        cells = [(i, s) for i in range(g * el, (g + 1) * el) for s in range(t)]
        want = [c for c in cells if labelled[c]] + [c for c in cells if not labelled[c]]
        for pos, (i, s) in enumerate(want):
            c, j = divmod(pos, el)
            assert (got["e"][c, g * el + j], got["t"][c, g * el + j]) == (i, s)
    n_lab = [labelled[g * el : (g + 1) * el].sum() for g in range(groups)]
    want_active = [any(c * el < n for n in n_lab) for c in range(t)]
    assert got["active"].tolist() == want_active
    assert want_active.count(True) == -(-max(n_lab) // el)  # ceil(most labelled / E/G)


def test_packed_replay_equals_the_step_by_step_replay(recorded, nav):
    """The packed replay (labelled rows only, by chunks, within 2 shards) gives the loss,
    the labelled-step count and the gradient of the step-by-step replay of every episode at
    every step; the teacher and argmax recordings together, as the train step gets them."""
    policy, params = nav["policy"], nav["params"]
    _, runs = recorded
    a, b = runs["teacher"]["episodes"], runs["argmax"]["episodes"]
    episodes = {k: jnp.concatenate([jnp.asarray(a[k]), jnp.asarray(b[k])]) for k in a}
    labelled = np.asarray(episodes["target"]) >= 0
    assert 0 < labelled.sum() < labelled.size * 0.8  # there are rows to leave out

    def run(**kw):
        def f(p):
            loss, aux = policy.episode_loss(p, episodes, jax.random.key(3), **kw)
            return loss, aux["steps"]

        (loss, steps), g = jax.jit(jax.value_and_grad(f, has_aux=True))(params)
        return float(loss), int(steps), g

    ref = run(pack=False)
    assert ref[1] == labelled.sum()
    # 2 shards (1 shard, the fine-tuning of one device, is the replay of the tests above)
    got = run(groups=2)
    assert got[1] == ref[1]
    np.testing.assert_allclose(got[0], ref[0], rtol=1e-5)
    leaves = jax.tree_util.tree_leaves_with_path(ref[2])
    for (path, x), y in zip(leaves, jax.tree_util.tree_leaves(got[2])):
        name = jax.tree_util.keystr(path)
        np.testing.assert_allclose(np.asarray(y), np.asarray(x), rtol=1e-4, atol=1e-6, err_msg=name)


@pytest.mark.slow  # a REVERIE world and two compiles of the gradient (~80 s on 2 cores)
def test_packed_replay_with_objects_equals_the_step_by_step_replay(tmp_path):
    """REVERIE: the packed replay carries the objects (their tokens, masks and OG labels) with
    its rows: the navigation and OG losses, the logits of the steps taken and the gradient equal
    the step-by-step replay's."""
    a = _agent(tmp_path / "world", "tiny:dataset=reverie")
    cfg, env, eps, params, policy = a["cfg"], a["env"], a["eps"], a["params"], a["policy"]
    _, rec = rollout_lib.rollout(
        policy, params, env, eps[: cfg.batch_size], mode="argmax", record=True
    )
    episodes = rec.episodes(1.0)
    assert (np.asarray(episodes["og_target"]) >= 0).any()

    def run(**kw):
        def f(p):
            loss, aux = policy.episode_loss(p, episodes, jax.random.key(3), True, **kw)
            return loss, (aux["og_loss"], aux["logits"])

        (loss, (og, logits)), g = jax.jit(jax.value_and_grad(f, has_aux=True))(params)
        return float(loss), float(og), np.asarray(logits), g

    ref, got = run(pack=False), run()
    assert ref[1] > 0
    np.testing.assert_allclose(got[:2], ref[:2], rtol=1e-5)
    taken = np.asarray(episodes["target"]).T >= 0  # [T, E] as the logits
    np.testing.assert_allclose(got[2][taken], ref[2][taken], rtol=1e-5, atol=1e-5)
    for x, y in zip(jax.tree_util.tree_leaves(ref[3]), jax.tree_util.tree_leaves(got[3])):
        np.testing.assert_allclose(np.asarray(y), np.asarray(x), rtol=1e-4, atol=1e-6)


def test_store_missing_a_reached_viewpoint_is_refused_before_the_model(nav, tmp_path):
    cfg, env = nav["cfg"], nav["env"]
    ep = max(nav["eps"], key=lambda e: len(e.path))
    drop = ep.path[-1]  # reached only at the end of the episode
    keys = [k for k in env.store.keys() if k != (ep.scan, drop)]
    folder = tmp_path / "obs_missing"
    observations.copy_store(env.store, folder, keys=keys, progress=False)
    bad = NavEnv(
        scenes.Scenes(nav["root"] / "connectivity"),
        observations.open_store(folder),
        view_feat_dim=int(cfg.model.view_feat_dim),
        grid_feat_dim=int(cfg.model.grid_feat_dim),
    )
    policy = agent.make_policy(cfg, nav["model"], bad)
    called = collections.Counter()

    def no_model(name):
        def f(*a, **k):
            called[name] += 1
            raise AssertionError(f"{name} ran before the store was checked")

        return f

    policy.step, policy.encode_text = no_model("step"), no_model("encode_text")
    for mode in ("teacher", "argmax"):
        with pytest.raises(DataError) as e:
            rollout_lib.rollout(policy, nav["params"], bad, [ep], mode=mode)
        msg = str(e.value)
        assert drop in msg and ep.scan in msg and str(folder) in msg
    assert not called


def test_teacher_forcing_runs_no_model(nav, monkeypatch):
    """The teacher's actions are the labels: a recording teacher rollout calls neither the text
    encoder nor the policy step, and records the same inputs and labels as one that does."""
    policy, params, env = nav["policy"], nav["params"], nav["env"]
    eps = _varied(nav["eps"], nav["cfg"].batch_size)
    _, with_model = rollout_lib.rollout(
        policy, params, env, eps, mode="teacher", record=True, teacher_scores=True
    )

    def boom(*a, **k):
        raise AssertionError("the teacher rollout ran the model")

    monkeypatch.setattr(policy, "step", boom)
    monkeypatch.setattr(policy, "encode_text", boom)
    _, host_only = rollout_lib.rollout(policy, params, env, eps, mode="teacher", record=True)
    a, b = with_model.episodes(0.2), host_only.episodes(0.2)
    assert sorted(a) == sorted(b)
    for k in a:
        np.testing.assert_array_equal(np.asarray(a[k]), np.asarray(b[k]), err_msg=k)


def test_a_metric_only_agent_rolls_out_on_its_local_action_space(nav):
    """The metric-only model has no pano encoder (nothing reads its tokens): its rollouts run,
    their replayed logits are the logits acted on, and the only choosable nodes are those with
    a cell in the local metric map (node_cell >= 0), the stop node included."""
    from bevbert_jax.models.heads import NEG_INF

    cfg = config_lib.load_config(
        "tiny",
        [*testing.TINY_WORLD, f"data.root={nav['root']}", "model.map_variant=metric"],
        stage="finetune",
    )
    model = bevbert.from_config(cfg)
    params = jax.jit(lambda k: bevbert.init_params(model, cfg, k))(jax.random.key(0))
    assert "pano" not in params
    policy = agent.make_policy(cfg, model, nav["env"])
    eps = nav["eps"][: cfg.batch_size]
    logs, rec = rollout_lib.rollout(policy, params, nav["env"], eps, mode="argmax", record=True)
    replay = jax.jit(lambda p, e: policy.episode_loss(p, e, jax.random.key(1), deterministic=True))
    _, aux = replay(params, rec.episodes(1.0))
    replayed = np.asarray(aux["logits"]).swapaxes(0, 1)
    taken = _taken(logs, replayed.shape[1])
    assert taken.sum() >= len(eps)
    np.testing.assert_allclose(replayed[taken], rec.logits[taken], rtol=1e-5, atol=1e-5)
    choosable = rec.logits[taken] > NEG_INF / 2
    in_map = rec.host["node_cell"][taken] >= 0
    assert choosable.any(axis=-1).all()
    assert not (choosable & ~in_map).any()
    assert (rec.host["node_mask"][taken] & ~in_map).any()  # nodes it could not choose


def test_oracle_stop_ends_sampled_walks_on_the_goal_and_off_labels_the_walk_past(nav, monkeypatch):
    """``agent.oracle_stop`` (the reference): a sampled training walk that reaches its goal
    ends there. Off, walks go on past the goal, and every decision on or past it is labelled
    stop (the stop_at_best agent goes back); before the goal, labels are unchanged."""
    from bevbert_jax.maps.topo import STOP

    policy, params, env = nav["policy"], nav["params"], nav["env"]
    B = int(nav["cfg"].batch_size)
    # goals one edge from the start: a random policy reaches (and passes) them often
    eps = [dataclasses.replace(e, path=tuple(e.path[:2])) for e in nav["eps"][: 6 * B]]
    seen = collections.Counter()
    for oracle in (True, False):
        cfg = config_lib.from_json_dict(config_lib.to_json_dict(nav["cfg"]))
        cfg.agent.oracle_stop = oracle
        monkeypatch.setattr(policy, "cfg", cfg)
        for k in range(0, len(eps), B):
            chunk = eps[k : k + B]
            rngs = [np.random.default_rng(100 + k + j) for j in range(len(chunk))]
            logs, rec = rollout_lib.rollout(
                policy, params, env, chunk, mode="sample", rng=rngs, record=True
            )
            for i, (ep, log) in enumerate(zip(chunk, logs)):
                dec = log["decisions"]
                at = [t for t, v in enumerate(dec) if v == ep.goal]
                labels = rec.host["target"][i, : len(dec)]
                if oracle:
                    assert at in ([], [len(dec) - 1]), (dec, ep.goal)
                    seen["oracle_reached"] += bool(at)
                    continue
                if at:
                    assert (labels[at[0] :] == STOP).all(), (dec, labels)
                    assert (labels[: at[0]] != STOP).all(), (dec, labels)
                    seen["walked_past"] += at[0] < len(dec) - 1
    # the sampling reached goals with the oracle, and walked past one without it
    assert seen["oracle_reached"] > 0 and seen["walked_past"] > 0, seen
