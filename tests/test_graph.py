"""Topological graph: invariants, reference shortest paths (scipy / networkx), vmap, persistence."""

import jax
import jax.numpy as jnp
import networkx as nx
import numpy as np
import pytest
from damaged_files import flip_member_byte
from scipy.sparse.csgraph import dijkstra as scipy_dijkstra

from recon_jax import graph as G
from recon_jax.errors import UserError

IMG = (8, 8, 3)
M = 12
# Jitted once per shape: eager dispatch of the many small ops would dominate the test time.
add_node = jax.jit(G.add_node)
set_edge = jax.jit(G.set_edge)
increment_count = jax.jit(G.increment_count)
least_explored_neighbor = jax.jit(G.least_explored_neighbor)
associate = jax.jit(G.associate)


def _random_graph(seed, n_nodes, capacity=M, p_edge=0.35, threshold=10.0):
    """Inserts n_nodes nodes with random predicted distances through add_node (jitted)."""
    rng = np.random.default_rng(seed)
    g = G.init_graph(capacity, IMG)
    for i in range(n_nodes):
        obs = jnp.full(IMG, i, jnp.uint8)
        pose = jnp.array([i, -i, 0.1 * i], jnp.float32)
        # Edges exist with prob. p_edge (weight in [0, threshold)), else a distance >= threshold.
        to = np.where(rng.random(capacity) < p_edge, rng.uniform(0, threshold, capacity), 50.0)
        fr = np.where(rng.random(capacity) < p_edge, rng.uniform(0, threshold, capacity), 50.0)
        g, idx = add_node(g, obs, pose, jnp.asarray(to), jnp.asarray(fr), threshold)
        assert int(idx) == i
    return g


def _weights_for_scipy(g):
    d = np.asarray(g.dist, np.float64)
    w = np.where(np.isfinite(d), d, 0.0)
    np.fill_diagonal(w, 0.0)
    # scipy treats 0 as "no edge"; our clamped zero-weight edges become a tiny positive weight.
    w = np.where(np.isfinite(d) & (d == 0) & ~np.eye(len(d), dtype=bool), 1e-9, w)
    return w


def test_empty_graph_and_first_insert():
    g = G.init_graph(4, IMG)
    assert G.check_graph(g) == []
    idx, d = associate(jnp.zeros(4), g)
    assert int(idx) == -1 and np.isinf(float(d))
    assert int(least_explored_neighbor(g, idx, 15.0)) == -1
    g, i = add_node(g, jnp.ones(IMG, jnp.uint8), jnp.zeros(3), jnp.zeros(4), jnp.zeros(4), 5.0)
    assert int(i) == 0 and int(g.num_nodes) == 1 and int(g.counts[0]) == 1
    assert float(g.dist[0, 0]) == 0.0 and np.isinf(np.asarray(g.dist)[0, 1:]).all()
    assert G.check_graph(g) == []


def test_edge_rule_and_clamping():
    g = G.init_graph(4, IMG)
    z = jnp.zeros(4)
    g, _ = add_node(g, jnp.zeros(IMG, jnp.uint8), jnp.zeros(3), z, z, 5.0)
    g, _ = add_node(g, jnp.zeros(IMG, jnp.uint8), jnp.zeros(3), z, z, 5.0)
    # Node 2: to node 0 predicted -1 (clamped to 0), to node 1 at 7 >= 5 (no edge);
    # from node 0 at 4.9 (edge), from node 1 at 3 (edge). Slot 3 is invalid: ignored.
    g, i = add_node(
        g,
        jnp.zeros(IMG, jnp.uint8),
        jnp.zeros(3),
        jnp.array([-1.0, 7.0, 0.0, 1.0]),
        jnp.array([4.9, 3.0, 0.0, 1.0]),
        5.0,
    )
    d = np.asarray(g.dist)
    assert int(i) == 2
    assert d[2, 0] == 0.0 and np.isinf(d[2, 1]) and np.isclose(d[0, 2], 4.9) and d[1, 2] == 3.0
    assert np.isinf(d[3]).all() and np.isinf(d[:, 3]).all()
    assert G.check_graph(g) == []


def test_overflow_is_reported_and_state_unchanged():
    g = _random_graph(0, 3, capacity=3)
    assert not bool(g.overflow)
    g2, idx = add_node(
        g, jnp.full(IMG, 99, jnp.uint8), jnp.ones(3), jnp.zeros(3), jnp.zeros(3), 9.0
    )
    assert int(idx) == -1 and bool(g2.overflow)
    for f in ("node_obs", "node_pose", "counts", "valid", "dist", "num_nodes"):
        np.testing.assert_array_equal(np.asarray(getattr(g2, f)), np.asarray(getattr(g, f)))
    assert G.check_graph(g2) == []


def test_associate_ignores_invalid_slots():
    g = _random_graph(1, 4)
    d = jnp.array([5.0, 3.0, 4.0, 8.0] + [-100.0] * (M - 4))  # invalid slots look closest
    idx, dist = associate(d, g)
    assert int(idx) == 1 and float(dist) == 3.0


def test_least_explored_neighbor_hand_built():
    g = G.init_graph(5, IMG)
    big = jnp.full(5, 100.0)
    for _ in range(5):
        g, _ = add_node(g, jnp.zeros(IMG, jnp.uint8), jnp.zeros(3), big, big, 20.0)
    # From node 0: node 1 at 10, node 2 at 5, node 3 at 16 (>= delta2: no neighbour), node 4 at 12.
    for j, w in [(1, 10.0), (2, 5.0), (3, 16.0), (4, 12.0)]:
        g = set_edge(g, 0, j, w)
    g = increment_count(g, 2)  # counts: [1, 1, 2, 1, 1]
    # Neighbours {1, 2, 4}; min count 1 in {1, 4}; nearest of those is 1 (10 < 12).
    assert int(least_explored_neighbor(g, 0, 15.0)) == 1
    g = increment_count(g, 1)  # counts [1, 2, 2, 1, 1] -> only 4 has count 1
    assert int(least_explored_neighbor(g, 0, 15.0)) == 4
    # Node 3 has no outgoing edges: fallback to itself.
    assert int(least_explored_neighbor(g, 3, 15.0)) == 3
    # The paper's V_n holds v itself (E(0, 0) = 0): node 0 and node 4 tie at count 1 and node 0
    # is nearer; once node 0's count is 2 its neighbour 4 is the frontier again.
    assert int(G.least_explored_neighbor(g, 0, 15.0, include_self=True)) == 0
    assert int(G.least_explored_neighbor(increment_count(g, 0), 0, 15.0, include_self=True)) == 4
    g2 = increment_count(g, -1)  # no-op
    np.testing.assert_array_equal(np.asarray(g2.counts), np.asarray(g.counts))
    assert G.check_graph(g) == []


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_shortest_paths_match_scipy_and_networkx(seed):
    n = 9
    g = _random_graph(seed, n)
    w = _weights_for_scipy(g)
    ref = scipy_dijkstra(w[:n, :n], directed=True)
    nxg = nx.DiGraph()
    d = np.asarray(g.dist)
    for i in range(n):
        for j in range(n):
            if i != j and np.isfinite(d[i, j]):
                nxg.add_edge(i, j, weight=float(d[i, j]))
    sp = jax.jit(G.shortest_path, static_argnums=3)
    dj = jax.jit(G.dijkstra)
    for src in range(n):
        dist, _, _ = dj(g, src)
        np.testing.assert_allclose(np.asarray(dist)[:n], ref[src], rtol=1e-5, atol=1e-6)
        assert np.isinf(np.asarray(dist)[n:]).all()
        nx_len = nx.single_source_dijkstra_path_length(nxg, src) if src in nxg else {src: 0.0}
        for dst in range(n):
            path, length, reachable = sp(g, src, dst, M)
            assert bool(reachable) == np.isfinite(ref[src, dst]) == (dst in nx_len)
            if not reachable:
                assert int(length) == 0 and (np.asarray(path) == -1).all()
                continue
            p = np.asarray(path)[: int(length)]
            assert p[0] == src and p[-1] == dst and (np.asarray(path)[int(length) :] == -1).all()
            cost = sum(d[a, b] for a, b in zip(p[:-1], p[1:], strict=True))
            np.testing.assert_allclose(cost, nx_len[dst], rtol=1e-5, atol=1e-5)


def test_path_longer_than_max_len_is_flagged():
    g = G.init_graph(6, IMG)
    big = jnp.full(6, 100.0)
    for _ in range(6):
        g, _ = add_node(g, jnp.zeros(IMG, jnp.uint8), jnp.zeros(3), big, big, 5.0)
    for i in range(5):  # chain 0 -> 1 -> ... -> 5
        g = set_edge(g, i, i + 1, 1.0)
    path, length, reachable = G.shortest_path(g, 0, 5, 3)
    assert bool(reachable) and int(length) == 6
    np.testing.assert_array_equal(np.asarray(path), [0, 1, 2])


def test_vmap_equals_per_graph():
    graphs = [_random_graph(s, 7) for s in range(3)]
    batch = jax.tree.map(lambda *xs: jnp.stack(xs), *graphs)
    srcs, dsts = jnp.array([0, 2, 5]), jnp.array([6, 1, 3])
    bp, bl, br = jax.vmap(lambda g, s, t: G.shortest_path(g, s, t, M))(batch, srcs, dsts)
    big = jnp.full((3, M), 100.0)
    obs = jnp.zeros((3, *IMG), jnp.uint8)
    b2, bidx = jax.vmap(G.add_node, in_axes=(0, 0, 0, 0, 0, None))(
        batch, obs, jnp.zeros((3, 3)), big, big, 5.0
    )
    for k, g in enumerate(graphs):
        p, ln, r = G.shortest_path(g, srcs[k], dsts[k], M)
        np.testing.assert_array_equal(np.asarray(bp[k]), np.asarray(p))
        assert int(bl[k]) == int(ln) and bool(br[k]) == bool(r)
        gk, ik = add_node(g, obs[k], jnp.zeros(3), big[k], big[k], 5.0)
        assert int(bidx[k]) == int(ik) == 7
        np.testing.assert_array_equal(np.asarray(b2.dist[k]), np.asarray(gk.dist))


def test_save_load_round_trip(tmp_path):
    g = _random_graph(5, 6)
    g = increment_count(g, 3)
    f = tmp_path / "graph.npz"
    G.save_graph(f, g)
    h = G.load_graph(f)
    for name in G._FIELDS:
        np.testing.assert_array_equal(np.asarray(getattr(h, name)), np.asarray(getattr(g, name)))
    assert G.check_graph(h) == []


def test_driven_edges_are_recorded_saved_and_planned_over(tmp_path):
    g = _random_graph(5, 6)
    g = set_edge(g, 0, 4, 7.0, True)
    g = set_edge(g, 4, 5, 3.0, True)
    g = set_edge(g, 1, 2, 2.0)  # predicted only
    g = set_edge(g, 0, 9, 1.0, True)  # slot 9 is empty: refused, not marked
    d = np.asarray(g.driven)
    assert d[0, 4] and d[4, 5] and not d[1, 2] and not d[0, 9] and d.sum() == 2
    assert G.check_graph(g) == []
    only = G.driven_only(g)
    w = np.asarray(only.dist)
    assert w[0, 4] == 7.0 and w[4, 5] == 3.0 and np.isinf(w).sum() == M * M - 2
    path, length, ok = G.shortest_path(only, 0, 5, 8)
    assert bool(ok) and np.asarray(path)[: int(length)].tolist() == [0, 4, 5]
    # A new node in a slot starts with no driven edges; persistence keeps the marks.
    f = tmp_path / "graph.npz"
    G.save_graph(f, g)
    np.testing.assert_array_equal(np.asarray(G.load_graph(f).driven), d)
    # A file written before driven edges were recorded loads with none.
    with np.load(f) as z:
        data = {k: z[k] for k in z.files if k != "driven"}
    old = tmp_path / "old.npz"
    np.savez(old, **data)
    assert not np.asarray(G.load_graph(old).driven).any()


def test_load_bad_files(tmp_path):
    with pytest.raises(UserError, match="not found"):
        G.load_graph(tmp_path / "missing.npz")
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip")
    with pytest.raises(UserError, match="junk.npz"):
        G.load_graph(junk)
    g = _random_graph(0, 2)
    arrays = {f: np.asarray(getattr(g, f)) for f in G._FIELDS}
    bad = tmp_path / "bad.npz"
    np.savez(bad, **arrays)  # no header
    with pytest.raises(UserError, match="header"):
        G.load_graph(bad)
    G.save_graph(bad, g)
    with np.load(bad) as z:
        data = dict(z)
    data["dist"] = data["dist"][:, :3]
    np.savez(bad, **data)
    with pytest.raises(UserError, match="dist"):
        G.load_graph(bad)
    # A header that is JSON but not an object with shapes, and a graph whose arrays disagree
    # (num_nodes says 6, no slot is valid): one-line errors naming the file.
    G.save_graph(bad, g)
    with np.load(bad) as z:
        data = dict(z)
    for header in ("[1, 2]", '{"format": "recon_jax.graph"}'):
        np.savez(bad, **{**data, "header": np.asarray(header)})
        with pytest.raises(UserError, match=r"bad\.npz: graph header"):
            G.load_graph(bad)
    g3 = _random_graph(3, 6)
    G.save_graph(bad, g3)
    with np.load(bad) as z:
        data = dict(z)
    np.savez(bad, **{**data, "valid": np.zeros_like(data["valid"])})
    with pytest.raises(UserError, match=r"bad\.npz: inconsistent graph: num_nodes 6 != valid"):
        G.load_graph(bad)
    # A batch of graphs is checked graph by graph (it loaded unchecked, and `recon navigate`
    # takes a batch of one): a negative weight in the second of two is named.
    g5 = _random_graph(5, 6)
    broken = g5.replace(dist=g5.dist.at[0, 1].set(-3.0))
    assert G.check_graph(broken) and G.check_graph(g5) == []
    G.save_graph(bad, jax.tree.map(lambda a, b: jnp.stack([a, b]), g5, broken))
    with pytest.raises(
        UserError, match=r"bad\.npz: inconsistent graph \(graph \[1\]\): .*negative"
    ):
        G.load_graph(bad)
    G.save_graph(bad, jax.tree.map(lambda a: jnp.stack([a, a]), g5))
    assert G.load_graph(bad).valid.shape == (2, M)


def test_load_truncated_or_corrupt_archive_is_a_user_error(tmp_path):
    g = _random_graph(1, 3)
    good = tmp_path / "good.npz"
    G.save_graph(good, g)
    trunc = tmp_path / "trunc.npz"
    trunc.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    want = r"trunc\.npz: not a readable recon_jax graph \.npz \(BadZipFile: File is not a zip"
    with pytest.raises(UserError, match=want):
        G.load_graph(trunc)
    flip = tmp_path / "flip.npz"
    flip.write_bytes(good.read_bytes())
    flip_member_byte(flip, "node_obs.npy")
    want = r"flip\.npz: not a readable recon_jax graph \.npz \(BadZipFile: Bad CRC-32 for file"
    with pytest.raises(UserError, match=want):
        G.load_graph(flip)


def _sound_graph():
    """4 slots, nodes 0..2 valid, slot 3 empty; edges 0 -> 1 (driven), 1 -> 2, 2 -> 0."""
    g = G.init_graph(4, IMG)
    far = jnp.full(4, 100.0)
    for _ in range(3):
        g, _ = add_node(g, jnp.zeros(IMG, jnp.uint8), jnp.zeros(3), far, far, 5.0)
    g = set_edge(g, 0, 1, 2.0, True)
    g = set_edge(g, 1, 2, 3.0)
    g = set_edge(g, 2, 0, 0.0)  # a zero weight is an edge, not a violation
    return jax.tree.map(np.asarray, g)


def _broken(g, field, index, value):
    a = np.array(getattr(g, field))
    a[index] = value
    return g.replace(**{field: a})


@pytest.mark.parametrize(
    ("field", "index", "value", "problems"),
    [
        pytest.param("num_nodes", (), 2, ["num_nodes 2 != valid.sum() 3"], id="num_nodes"),
        pytest.param("valid", 3, True, ["num_nodes 3 != valid.sum() 4",
                     "a valid node has count < 1", "non-zero diagonal on a valid node"],
                     id="slot-marked-valid"),
        pytest.param("counts", 3, 1, ["non-zero counts on invalid slots"], id="count-empty-slot"),
        pytest.param("counts", 1, 0, ["a valid node has count < 1"], id="count-zero"),
        pytest.param("dist", (0, 3), 1.0, ["edges to or from invalid slots"], id="edge-to-empty"),
        pytest.param("dist", (3, 2), 1.0, ["edges to or from invalid slots"], id="edge-from-empty"),
        pytest.param("dist", (3, 3), 0.0, ["edges to or from invalid slots"], id="empty-self-loop"),
        pytest.param("dist", (1, 1), 2.0, ["non-zero diagonal on a valid node"], id="diagonal"),
        pytest.param("dist", (2, 2), np.inf, ["non-zero diagonal on a valid node"], id="diag-inf"),
        pytest.param("dist", (1, 2), -1.0, ["negative edge weight"], id="negative"),
        pytest.param("dist", (0, 1), np.inf, ["a driven edge without a weight"], id="driven-lost"),
        pytest.param("driven", (1, 0), True, ["a driven edge without a weight"], id="driven-none"),
        pytest.param("driven", (0, 3), True, ["a driven edge without a weight"],
                     id="driven-to-empty"),
        pytest.param("dist", (1, 1), -1.0,
                     ["non-zero diagonal on a valid node", "negative edge weight"],
                     id="negative-diagonal"),
    ],
)  # fmt: skip
def test_check_graph_reports_each_broken_invariant(field, index, value, problems):
    # One invariant of a sound graph broken at a time: check_graph names exactly it (in its
    # fixed order when one change breaks several).
    g = _sound_graph()
    assert G.check_graph(g) == []
    assert G.check_graph(_broken(g, field, index, value)) == problems


def test_a_distance_at_the_edge_threshold_is_no_edge():
    # edge_weights' rule: an edge iff the (clamped) distance is < edge_threshold, strictly.
    valid = jnp.array([True, True, True, False])
    w = np.asarray(G.edge_weights(jnp.array([5.0, 4.999, -2.0, 1.0]), valid, 5.0))
    assert np.isinf(w[0]) and np.isclose(w[1], 4.999) and w[2] == 0.0 and np.isinf(w[3])
    # Through ExpandGraph: predicted exactly 5 both ways at threshold 5 -> no edge either way.
    g = G.init_graph(4, IMG)
    five = jnp.full(4, 5.0)
    g, _ = add_node(g, jnp.zeros(IMG, jnp.uint8), jnp.zeros(3), five, five, 5.0)
    g, i = add_node(g, jnp.zeros(IMG, jnp.uint8), jnp.zeros(3), five, five, 5.0)
    d = np.asarray(g.dist)
    assert int(i) == 1 and np.isinf(d[0, 1]) and np.isinf(d[1, 0])
    # The paper's rule (edge_threshold = inf) keeps every finite prediction.
    assert float(G.edge_weights(jnp.array([1e6]), jnp.array([True]), jnp.inf)[0]) == 1e6


def test_least_explored_neighbor_boundary_and_ties():
    g = G.init_graph(5, IMG)
    big = jnp.full(5, 100.0)
    for _ in range(5):
        g, _ = add_node(g, jnp.zeros(IMG, jnp.uint8), jnp.zeros(3), big, big, 20.0)
    # V_n = {v' != v : E(v, v') < delta2}, strictly: node 1 at exactly delta2 = 15 is out.
    # Node 1 (count 1) at 15, node 2 (count 2) at 10: the neighbour is node 2; were node 1 in,
    # its lower count would win.
    g1 = set_edge(set_edge(increment_count(g, 2), 0, 1, 15.0), 0, 2, 10.0)
    assert int(least_explored_neighbor(g1, 0, 15.0)) == 2
    assert int(least_explored_neighbor(set_edge(g, 0, 1, 15.0), 0, 15.0)) == 0  # none: v
    # Ties: the same count (1) and the same distance (7) at slots 4 and 1 -> the lowest slot.
    g2 = set_edge(set_edge(g, 0, 4, 7.0), 0, 1, 7.0)
    assert int(least_explored_neighbor(g2, 0, 15.0)) == 1
    # Equal counts at different distances: the nearer (slot 4 at 6 beats slot 1 at 7).
    assert int(least_explored_neighbor(set_edge(g2, 0, 4, 6.0), 0, 15.0)) == 4
