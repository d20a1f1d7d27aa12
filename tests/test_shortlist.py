"""Association against a shortlist of nodes (recon_jax/shortlist.py, ExploreConfig
.association_shortlist): which nodes it picks, that their distances are the full pass's, and
that an exploration whose graph never outgrows the shortlist is the full one exactly."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from toy_world import OracleModel, ToyEnv

from recon_jax import agent_model as am
from recon_jax import explore as E
from recon_jax import explore_run as ER
from recon_jax import graph as G
from recon_jax import shortlist as SL
from recon_jax.config import ModelConfig
from recon_jax.models.goal_model import LatentGoalModel

MCFG = ModelConfig(image_width=64, image_height=48, width=0.25, blocks=4)
CFG = E.ExploreConfig(
    capacity=8, horizon_s=1.0, time_limit_s=6.0, nav_time_limit_s=6.0, buffer_segments=8,
    path_max_len=8, finetune=False,
)  # fmt: skip


def test_pick_takes_the_recent_nodes_then_the_most_similar():
    rng = np.random.default_rng(0)
    n, m, f = 3, 10, 5
    feats_nodes = rng.normal(size=(n, m, f)).astype(np.float32)
    num = np.array([10, 6, 2])
    valid = np.arange(m)[None, :] < num[:, None]
    query = rng.normal(size=(n, f)).astype(np.float32)
    unit_nodes = SL.unit(jnp.asarray(feats_nodes))
    desc = SL.unit(jnp.asarray(query))
    idx, ok = SL.pick(unit_nodes, jnp.asarray(valid), desc, 4, 1)
    idx, ok = np.asarray(idx), np.asarray(ok)
    for w in range(n):
        # by hand: the last node added, then the highest cosine among the other valid nodes
        cos = feats_nodes[w] @ query[w]
        cos /= np.linalg.norm(feats_nodes[w], axis=1) * np.linalg.norm(query[w])
        recent = num[w] - 1
        others = [j for j in np.argsort(-cos) if valid[w, j] and j != recent]
        want = [recent, *others][:4]
        assert idx[w, : len(want)].tolist() == want
        assert ok[w].tolist() == [True] * len(want) + [False] * (4 - len(want))
    # a graph of 2 nodes: both picked, the other two entries are marked absent
    assert sorted(idx[2, :2].tolist()) == [0, 1]


def test_pick_ranks_recency_among_valid_slots_of_a_graph_with_gaps():
    # slots 0, 2, 3 hold nodes (a graph loaded from a file may have gaps); the query is node 0
    valid = jnp.array([[True, False, True, True, False, False]])
    rng = np.random.default_rng(1)
    nodes = SL.unit(jnp.asarray(rng.normal(size=(1, 6, 4)).astype(np.float32)))
    desc = nodes[:, 0]
    # recent = 0: by similarity alone, node 0 (cosine 1) first, no slot forced ahead
    idx, ok = SL.pick(nodes, valid, desc, 2, 0)
    assert int(idx[0, 0]) == 0 and bool(ok[0, 0])
    # recent = 1: the last valid slot (3) first, then node 0
    idx, _ = SL.pick(nodes, valid, desc, 2, 1)
    assert idx[0].tolist() == [3, 0]
    # recent = 2: slots 3 and 2, newest first; 3 of 3 asked with one gap: no empty slot picked
    idx, ok = SL.pick(nodes, valid, desc, 2, 2)
    assert idx[0].tolist() == [3, 2]
    idx, ok = SL.pick(nodes, valid, desc, 4, 0)
    assert sorted(idx[0, :3].tolist()) == [0, 2, 3] and ok[0].tolist() == [True] * 3 + [False]


def test_pairs_on_scatters_the_shortlist_back_to_its_slots():
    n, m = 2, 6
    node_obs = jnp.arange(n * m, dtype=jnp.uint8).reshape(n, m, 1, 1, 1) * jnp.ones((1, 1, 2, 2, 3))
    node_obs = node_obs.astype(jnp.uint8)
    idx = jnp.array([[4, 1, 0], [5, 2, 3]], jnp.int32)
    ok = jnp.array([[True, True, False], [True, True, True]])

    def run(sub, sub_ok):  # d = the image's pixel value: which node was paired is visible
        assert sub.shape == (n, 3, 2, 2, 3)
        d = sub[:, :, 0, 0, 0].astype(jnp.float32)
        mean = jnp.ones((n, 3, 4))
        return [(mean, mean, d)]

    ((mean, _, d),) = SL.pairs_on(run, node_obs, idx, ok)
    want = np.full((n, m), np.inf)
    want[0, 4], want[0, 1] = 4, 1  # slot 0 of world 0 was picked but not ok: absent
    want[1, 5], want[1, 2], want[1, 3] = 11, 8, 9
    np.testing.assert_array_equal(np.asarray(d), want)
    np.testing.assert_array_equal(np.asarray(mean)[..., 0], np.isfinite(want).astype(np.float32))


def test_config_checks_the_recent_count():
    with pytest.raises(ValueError, match="association_recent"):
        E.ExploreConfig(association_shortlist=4, association_recent=5)
    assert not E.shortlisting(E.ExploreConfig(capacity=8, association_shortlist=8))
    assert E.shortlisting(E.ExploreConfig(capacity=8, association_shortlist=7))


@pytest.fixture(scope="module")
def model_graph():
    """The tiny random LatentGoalModel and a graph of 6 random node images in 2 worlds."""
    agent = am.split_model(LatentGoalModel(MCFG, rngs=nnx.Rngs(0)))
    n, m = 2, 8
    images = jax.random.randint(jax.random.key(1), (n, m, 48, 64, 3), 0, 256).astype(jnp.uint8)
    num = jnp.array([6, 3])
    valid = jnp.arange(m)[None, :] < num[:, None]
    g = jax.vmap(lambda _: G.init_graph(m, (48, 64, 3)))(jnp.arange(n))
    g = g.replace(node_obs=images, valid=valid, num_nodes=num)
    obs = jax.random.randint(jax.random.key(2), (n, 48, 64, 3), 0, 256).astype(jnp.uint8)
    return agent, g, obs


def test_thumbnail_by_hand():
    # 48 x 64: 8 x 8 blocks. Block (row 1, column 2) of the red channel is 80, the rest 0: the
    # thumbnail holds 80 there and 0 elsewhere, less the mean 80 / 144.
    frame = np.zeros((48, 64, 3), np.uint8)
    frame[8:16, 16:24, 0] = 80
    t = np.asarray(SL.thumbnail(jnp.asarray(frame))).reshape(6, 8, 3)
    want = np.zeros((6, 8, 3))
    want[1, 2, 0] = 80.0
    np.testing.assert_allclose(t, want - 80.0 / 144, atol=1e-4)
    # brighter everywhere: the same thumbnail; a size 6 x 8 does not divide: resized, same shape
    np.testing.assert_allclose(SL.thumbnail(jnp.asarray(frame + 20)), t.reshape(-1), atol=1e-4)
    odd = SL.thumbnail(jnp.zeros((2, 50, 70, 3), jnp.uint8))
    assert odd.shape == (2, 144) and np.allclose(odd, 0.0)
    with pytest.raises(ValueError, match="descriptor"):
        SL.descriptor("edges", jnp.zeros((1, 48, 64, 3), jnp.uint8), None)


@pytest.mark.parametrize("kind", SL.DESCRIPTORS)
def test_shortlisted_pairs_are_the_full_pairs_on_the_picked_nodes(model_graph, kind):
    agent, g, obs = model_graph
    cfg = dataclasses.replace(
        CFG, association_shortlist=4, association_recent=1, association_descriptor=kind
    )

    @jax.jit
    def both(a):
        m = a.acting()
        feats = m.obs_features(obs)
        nu = SL.node_unit_features(m, g.node_obs, g.valid, kind=kind)
        full = E.graph_pairs(cfg, m, obs, feats, g, ("to", "from"))
        short = E.graph_pairs(cfg, m, obs, feats, g, ("to", "from"), nu)
        picked = SL.pick(nu, g.valid, SL.descriptor(kind, obs, feats), 4, 1)
        node_feats = jax.vmap(m.obs_features)(g.node_obs)
        return (
            full,
            short,
            picked,
            nu,
            jax.vmap(lambda o, f: SL.descriptor(kind, o, f))(g.node_obs, node_feats),
        )

    full, short, (idx, ok), nu, want_unit = jax.device_get(both(agent))
    valid = np.asarray(g.valid)
    np.testing.assert_allclose(nu[valid], want_unit[valid], atol=1e-5)
    for w in range(2):
        chosen = idx[w][ok[w]]
        assert len(chosen) == min(4, int(g.num_nodes[w]))
        assert int(g.num_nodes[w]) - 1 in chosen.tolist()  # the recent node
        for (_, _, d_full), (_, _, d_short) in zip(full, short, strict=True):
            np.testing.assert_allclose(d_short[w, chosen], d_full[w, chosen], rtol=1e-4, atol=1e-4)
            others = np.setdiff1d(np.arange(8), chosen)
            assert np.isinf(d_short[w, others]).all()
    # world 1 has 3 nodes, under K = 4: every node is scored, as without a shortlist
    for (_, _, d_full), (_, _, d_short) in zip(full, short, strict=True):
        np.testing.assert_allclose(d_short[1, :3], d_full[1, :3], rtol=1e-4, atol=1e-4)


def test_exploration_within_the_shortlist_is_the_full_exploration():
    """The toy exploration fills 7 of 8 slots; a shortlist of 7 (active: under the capacity)
    then always holds every node, so the run is the full association's exactly, and the
    state's node features are those of its nodes."""
    env = ToyEnv(2)
    agent = am.split_model(OracleModel(MCFG))
    starts = np.array([[0.0, 0.0, 0.0], [-2.0, 1.0, 1.0]], np.float32)
    goals = np.array([[4.0, 4.0, 0.0], [2.0, -3.0, 0.0]], np.float32)
    runs = []
    for k in (0, 7):
        cfg = dataclasses.replace(CFG, eps=1.0, association_shortlist=k)
        runs.append(ER.run_exploration(env, agent, cfg, jax.random.key(4), starts, goals))
    full, short = runs
    assert full.state.node_unit is None and short.state.node_unit is not None
    gf, gs = full.state.graph, short.state.graph
    assert (np.asarray(gs.num_nodes) == 7).all()
    for name in ("valid", "counts", "num_nodes", "node_obs"):
        np.testing.assert_array_equal(np.asarray(getattr(gs, name)), np.asarray(getattr(gf, name)))
    df, ds = np.asarray(gf.dist), np.asarray(gs.dist)
    np.testing.assert_array_equal(np.isinf(ds), np.isinf(df))
    np.testing.assert_allclose(ds[np.isfinite(df)], df[np.isfinite(df)], atol=1e-5)
    for a, b in zip(full.trajectories, short.trajectories, strict=True):
        np.testing.assert_allclose(b, a, atol=1e-5)
    v = np.asarray(gs.valid)
    want = SL.unit(SL.thumbnail(gs.node_obs))  # the default descriptor, "pixels"
    np.testing.assert_allclose(np.asarray(short.state.node_unit)[v], np.asarray(want)[v], atol=1e-6)


def test_a_small_shortlist_explores_with_a_sound_graph():
    """K = 2 of up to 7 nodes: association and edges see 2 nodes a cycle; the run finishes,
    the graphs keep their invariants, and no edge was made to a node outside the shortlist of
    the cycle that added it (at most 2 predicted in-edges and 2 out-edges a new node, plus the
    driven one)."""
    env = ToyEnv(2)
    agent = am.split_model(OracleModel(MCFG))
    starts = np.array([[0.0, 0.0, 0.0], [-2.0, 1.0, 1.0]], np.float32)
    goals = np.array([[4.0, 4.0, 0.0], [2.0, -3.0, 0.0]], np.float32)
    cfg = dataclasses.replace(CFG, eps=1.0, association_shortlist=2, association_recent=1)
    run = ER.run_exploration(env, agent, cfg, jax.random.key(4), starts, goals)
    g = run.state.graph
    assert (np.asarray(g.num_nodes) == 7).all()
    for w in range(2):
        one = jax.tree.map(lambda x, w=w: x[w], g)
        assert G.check_graph(one) == []
        dist = np.asarray(one.dist)
        for j in range(1, 7):  # node j's edges to older nodes: from its own cycle's shortlist
            older = np.isfinite(dist[j, :j]) | np.isfinite(dist[:j, j])
            assert older.sum() <= 2 + 1


def test_a_late_fusion_model_refuses_the_shortlist():
    """Late fusion caches every node's features already (association runs only dense heads):
    the shortlist is for early fusion and says so instead of being ignored."""
    late = dataclasses.replace(MCFG, encoder_fusion="late")
    agent = am.split_model(LatentGoalModel(late, rngs=nnx.Rngs(0)))
    env = ToyEnv(1)
    cfg = dataclasses.replace(CFG, association_shortlist=2)
    with pytest.raises(ValueError, match="early fusion only"):
        ER.run_exploration(env, agent, cfg, jax.random.key(0), np.zeros((1, 3), np.float32),
                           np.array([[3.0, 0.0, 0.0]], np.float32))  # fmt: skip


def test_navigation_within_the_shortlist_is_the_full_navigation():
    """Alg. 2 on the explored graph (7 nodes): a shortlist of 7 scores every node, so the
    navigation is the full one; its descriptors are the nodes' thumbnails."""
    from recon_jax import navigate as N

    env = ToyEnv(2)
    agent = am.split_model(OracleModel(MCFG))
    starts = np.array([[0.0, 0.0, 0.0], [-2.0, 1.0, 1.0]], np.float32)
    goals = np.array([[4.0, 4.0, 0.0], [2.0, -3.0, 0.0]], np.float32)
    occ = env.occupancy()
    runs = []
    for k in (0, 7):
        cfg = dataclasses.replace(CFG, eps=1.0, association_shortlist=k, association_recent=k)
        runs.append(N.run_episodes(env, agent, cfg, jax.random.key(5), starts, goals, [occ] * 2))
    (r_full, _, nav_full), (r_short, _, nav_short) = runs
    assert nav_full.state.node_unit is None and nav_short.state.node_unit is not None
    for a, b in zip(nav_full.trajectories, nav_short.trajectories, strict=True):
        np.testing.assert_allclose(b, a, atol=1e-5)
    np.testing.assert_array_equal(nav_short.replans, nav_full.replans)
    assert [r["success"] for r in r_short] == [r["success"] for r in r_full]
    g = nav_short.state.graph
    v = np.asarray(g.valid)
    want = SL.unit(SL.thumbnail(g.node_obs))
    np.testing.assert_allclose(
        np.asarray(nav_short.state.node_unit)[v], np.asarray(want)[v], atol=1e-6
    )
