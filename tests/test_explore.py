"""Alg. 1 (exploration) and Alg. 2 (navigation) over batched stand-in worlds (tests/toy_world.py).

Two models: a hand-built oracle (reads poses from the images) where the right answer is known,
and the tiny untrained LatentGoalModel for "runs end to end, with fine-tuning, and stays sane".
"""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import nnx
from scipy.stats import chi2
from toy_world import OracleModel, ToyEnv, decode_pose

from recon_jax import agent_model as am
from recon_jax import explore as E
from recon_jax import explore_run as ER
from recon_jax import graph as G
from recon_jax import losses
from recon_jax import navigate as N
from recon_jax.config import ModelConfig
from recon_jax.models.goal_model import LatentGoalModel, sample_latent

# blocks=4 (2026-12-25): a third of the 13-block model's compile time, the same layer types.
# Figures this file's comments quote as measured before that date came from the 13-block
# model; its assertions were rerun with 4 blocks and pass.
MCFG = ModelConfig(image_width=64, image_height=48, width=0.25, blocks=4)
# Small and fast: 1 s horizon (4 steps at 4 Hz), tiny graph, no fine-tuning by default.
CFG = E.ExploreConfig(
    capacity=8, horizon_s=1.0, time_limit_s=6.0, nav_time_limit_s=6.0, buffer_segments=8,
    path_max_len=8, finetune=False,
)  # fmt: skip


def test_prior_tail_prob_matches_chi2():
    z = (
        jax.random.normal(jax.random.key(0), (6, 64))
        * jnp.array([0.2, 0.8, 1.0, 1.2, 1.5, 2.0])[:, None]
    )
    ref = chi2(64).sf(np.sum(np.asarray(z, np.float64) ** 2, axis=-1))
    np.testing.assert_allclose(np.asarray(am.prior_tail_prob(z)), ref, rtol=1e-4, atol=1e-7)
    # The typical set passes eps = 1e-2, a latent 2 sigma out in every dimension fails.
    assert float(am.prior_tail_prob(jnp.ones(64))) > 0.4
    assert float(am.prior_tail_prob(2 * jnp.ones(64))) < 1e-2


def _numbered_buffer(actions, length):
    """A SegmentBuffer of N worlds x S segments, horizon H (from actions [N, S, H, 2]) whose
    frames carry their own address: pixel value = 10 * global segment id + time index."""
    n, s, h = actions.shape[:3]
    frames = np.zeros((n, s, h + 1, 2, 2, 3), np.uint8)
    for w in range(n):
        for g in range(s):
            for t in range(h + 1):
                frames[w, g, t] = 10 * (s * w + g) + t
    return E.SegmentBuffer(
        jnp.asarray(frames), jnp.asarray(actions), jnp.asarray(length), jnp.zeros(n), jnp.zeros(n)
    )


def test_sample_batch_relabels_segment_endpoints():
    # Two worlds x two segments, horizon 4; frame value = 10 * segment id + time index.
    h = 4
    actions = np.arange(2 * 2 * h * 2, dtype=np.float32).reshape(2, 2, h, 2)
    length = np.array([[4, 0], [2, 3]], np.int32)  # segment (0, 1) empty
    buf = _numbered_buffer(actions, length)
    b = jax.jit(am.sample_batch, static_argnums=2)(buf, jax.random.key(3), 512)
    obs = np.asarray(b["obs"])[:, 0, 0, 0].astype(int)
    goal = np.asarray(b["goal"])[:, 0, 0, 0].astype(int)
    seg, t = obs // 10, obs % 10
    assert set(seg.tolist()) <= {0, 2, 3}  # never the empty segment
    seg_len = length.reshape(-1)[seg]
    np.testing.assert_array_equal(goal, 10 * seg + seg_len)  # the goal is frames[length]
    np.testing.assert_array_equal(np.asarray(b["distance"]), seg_len - t)  # H - t
    assert (t < seg_len).all()
    np.testing.assert_array_equal(np.asarray(b["action"]), actions.reshape(4, h, 2)[seg, t])
    # Sampling is proportional to length: 4 : 2 : 3 of 9 steps.
    freq = np.bincount(seg, minlength=4)[[0, 2, 3]] / len(seg)
    np.testing.assert_allclose(freq, [4 / 9, 2 / 9, 3 / 9], atol=0.07)


def test_sample_batch_negatives_come_from_another_segment_of_the_same_world():
    h = 4
    actions = np.ones((2, 3, h, 2), np.float32)
    length = np.array([[4, 0, 0], [2, 3, 4]], np.int32)  # world 0: one segment, no negatives
    buf = _numbered_buffer(actions, length)
    sample = jax.jit(am.sample_batch, static_argnums=(2, 3, 4, 5))
    # min gap 4 steps = one horizon: segments >= 2 apart in write order (world 1: 0 and 2; 1 has
    # none: its neighbours share a frame with it).
    b = sample(buf, jax.random.key(5), 3000, 0.5, 40.0, 4)
    obs = np.asarray(b["obs"])[:, 0, 0, 0].astype(int)
    goal = np.asarray(b["goal"])[:, 0, 0, 0].astype(int)
    neg = np.asarray(b["negative"])
    seg, gseg, gt = obs // 10, goal // 10, goal % 10
    world, gworld = seg // 3, gseg // 3
    assert not neg[world == 0].any()  # world 0 has no other segment
    assert not neg[seg == 4].any()  # world 1's middle segment: both others too close in time
    assert abs(neg[(seg == 3) | (seg == 5)].mean() - 0.5) < 0.05
    np.testing.assert_array_equal(gworld[neg], world[neg])  # the same world ...
    assert (np.abs(gseg[neg] - seg[neg]) == 2).all()  # ... a segment 2 writes away
    assert (gt[neg] <= length.reshape(-1)[gseg[neg]]).all()  # a stored frame of it
    np.testing.assert_array_equal(np.asarray(b["distance"])[neg], 40.0)
    # The positives are unchanged: segment endpoints, H - t.
    pos = ~neg
    seg_len = length.reshape(-1)[seg[pos]]
    np.testing.assert_array_equal(goal[pos], 10 * seg[pos] + seg_len)
    np.testing.assert_array_equal(np.asarray(b["distance"])[pos], seg_len - obs[pos] % 10)
    # Without negatives the batch has no flag and equals the paper's relabelling.
    b0 = sample(buf, jax.random.key(5), 64, 0.0, 40.0, 4)
    assert "negative" not in b0
    # With no gap any other segment qualifies; with a gap of 2 horizons or more, none here.
    assert np.asarray(sample(buf, jax.random.key(5), 3000, 0.5, 40.0, 0)["negative"])[
        seg == 4
    ].any()
    assert not np.asarray(sample(buf, jax.random.key(5), 3000, 0.5, 40.0, 5)["negative"]).any()


def test_sample_batch_negative_gap_follows_the_ring_buffer_write_order():
    # 4 slots, 6 segments written: slots 0, 1 hold segments 4, 5 (newest), slots 2, 3 hold 2, 3.
    # With a one-horizon gap (>= 2 writes apart): slot 0 (segment 4) pairs only with slot 2
    # (segment 2), slot 3 (segment 3) only with slot 1 (segment 5), and the adjacent slots 1
    # and 2 hold segments 5 and 2, 3 writes apart, so they pair too.
    h = 4
    length = np.full((1, 4), 4, np.int32)
    buf = _numbered_buffer(np.ones((1, 4, h, 2), np.float32), length)
    buf = buf.replace(cursor=jnp.array([2], jnp.int32), total=jnp.array([6], jnp.int32))
    b = jax.jit(am.sample_batch, static_argnums=(2, 3, 4, 5))(
        buf, jax.random.key(0), 4000, 1.0, 40.0, 4
    )
    seg = np.asarray(b["obs"])[:, 0, 0, 0].astype(int) // 10
    gseg = np.asarray(b["goal"])[:, 0, 0, 0].astype(int) // 10
    written = np.array([4, 5, 2, 3])  # segment number held by each slot
    assert np.asarray(b["negative"]).all()
    assert (np.abs(written[seg] - written[gseg]) >= 2).all()
    pairs = {(int(a), int(c)) for a, c in zip(seg, gseg, strict=True)}
    assert pairs == {(0, 2), (2, 0), (1, 3), (3, 1), (1, 2), (2, 1)}


@pytest.fixture(scope="module")
def oracle_setup():
    env = ToyEnv(2)
    return env, am.split_model(OracleModel(MCFG))


def test_goal_in_view_is_solved_quickly(oracle_setup):
    env, agent = oracle_setup
    starts = np.array([[0.0, 0.0, 0.0], [1.0, 1.0, math.pi / 2]], np.float32)
    goals = np.array([[3.0, 0.0, 0.0], [1.0, 4.0, math.pi / 2]], np.float32)  # 3 m straight ahead
    occ = env.occupancy()
    results, ex, nav = N.run_episodes(env, agent, CFG, jax.random.key(0), starts, goals, [occ] * 2)
    for r in results:
        # Stops on belief d < delta1 = 4 steps (1 m at 1 m/s, 4 Hz): 2 m of driving, 8 steps.
        assert r["success"] and r["explore_success"]
        assert r["exploration_time_s"] == pytest.approx(2.25, abs=0.51)
        assert r["navigation_time_s"] <= r["exploration_time_s"] + 0.5
        # T* to the 1.5 m success region is 1.5 s; the agent stops 1 m out, so SCT ~ 1.5 / 2.25.
        assert r["t_star_s"] == pytest.approx(1.5, abs=0.11)
        assert 0.5 < r["sct"] <= 1.0 and 0.5 < r["explore_sct"] <= 1.0
        assert not r["overflow"] and r["graph_nodes"] >= 2
        assert G.check_graph(r["graph"]) == []
        final = r["trajectory"][-1]
        assert np.hypot(*(final[:2] - goals[r["world"], :2])) < 1.05
        assert r["area_covered_m2"] > 2.0 * 2.0  # 2 m x 2 r (r = 1 m) stripe at least
    # Straight ahead: the trajectory stays on the start-goal line.
    tr = results[0]["trajectory"]
    assert np.abs(tr[:, 1]).max() < 1e-3 and np.abs(tr[:, 2]).max() < 1e-3
    assert ex.stopped.all() and nav.stopped.all()


def test_stop_confirmation_counts_passes_in_a_row():
    p = E.ExploreConfig(stop_confirm_steps=3.0).params()
    streak = jnp.zeros(2, jnp.int32)
    seen = []
    for passed in ([1, 1], [1, 0], [0, 1], [1, 1], [1, 1]):
        arrived, streak = E.confirmed(jnp.asarray(passed, bool), streak, p)
        seen.append((np.asarray(arrived).tolist(), np.asarray(streak).tolist()))
    assert seen == [([False, False], [1, 1]), ([False, False], [2, 0]), ([False, False], [0, 1]),
                    ([False, False], [1, 2]), ([False, True], [2, 3])]  # fmt: skip


def test_stop_confirmation_drives_on_and_counts_across_cycles():
    # Three copies of the goal-in-view world, per-world stop_confirm_steps 1, 3, 5 (traced: one
    # compiled cycle). The oracle's stop test first passes after s1 steps and keeps passing as
    # the robot drives on at 0.25 m per step, so k passes in a row end the run k - 1 steps
    # later. The 4-step cycles put a cycle start inside the k = 5 run: counted once there
    # (the cycle's test and SubgoalNavigate's first step see the same frame).
    env = ToyEnv(3)
    agent = am.split_model(OracleModel(MCFG))
    starts = np.zeros((3, 3), np.float32)
    goals = np.tile(np.array([[3.0, 0.0, 0.0]], np.float32), (3, 1))
    p = CFG.params().replace(stop_confirm_steps=jnp.array([1.0, 3.0, 5.0]))
    run = ER.run_exploration(env, agent, CFG, jax.random.key(0), starts, goals, params=p)
    s1 = int(run.steps[0])
    assert 8 <= s1 <= 10 and run.stopped.all()
    assert run.steps.tolist() == [s1, s1 + 2, s1 + 4]
    final_x = [tr[-1, 0] for tr in run.trajectories]  # it drove on towards the goal
    assert final_x[1] - final_x[0] == pytest.approx(0.5, abs=0.02)  # 2 steps of 0.25 m
    assert final_x[2] > final_x[1] + 0.1  # (the oracle slows down within 0.5 m of it)


def test_infeasible_goal_explores_from_frontier_and_overflow_is_flagged(oracle_setup):
    env, agent = oracle_setup
    # eps = 1 (traced: same compiled cycle): the goal is never feasible, so the agent never
    # stops; in cycle 1 the only node is the start (nearest = least explored, d = 0 < delta1):
    # "explore at frontier" with a prior sample. Capacity 3 overflows after 2 cycles.
    cfg = dataclasses.replace(CFG, capacity=3, eps=1.0)
    starts = np.zeros((2, 3), np.float32)
    modes = []
    run = ER.run_exploration(
        env, agent, cfg, jax.random.key(1), starts, starts + 2.0,
        log=lambda c, s, out: modes.append(np.asarray(out["mode"])),
    )  # fmt: skip
    assert (modes[0] == 1).all() and all((m > 0).all() for m in modes)
    assert not run.stopped.any()
    assert run.cycles == cfg.max_cycles and (run.steps == cfg.max_cycles * cfg.horizon).all()
    g = run.state.graph
    assert np.asarray(g.overflow).all() and (np.asarray(g.num_nodes) == 3).all()
    # Visit counts: every cycle drove, so each adds 1 to the vertex its o_H is associated with
    # (an existing node: increment_count before add_node), and the 2 nodes that fit start at
    # count 1 (add_node): 1 (start) + 6 + 2 = 9 in each world; the 4 dropped inserts add none.
    assert (np.asarray(g.counts).sum(1) == 1 + cfg.max_cycles + 2).all()
    for i in range(2):
        assert G.check_graph(jax.tree.map(lambda x, i=i: x[i], g)) == []


def test_the_cycle_donates_its_state_but_not_the_callers_arrays(oracle_setup):
    # run_exploration's cycle writes each new state over the one it was given (donation), so
    # the state is not held twice; the caller's own arrays stay usable. start poses given as
    # a float32 jax array are the very array jnp.asarray returns inside.
    env, agent = oracle_setup
    cfg = dataclasses.replace(CFG, capacity=3, eps=1.0)  # the compiled cycle of the test above
    starts = jnp.zeros((2, 3), jnp.float32)
    run = ER.run_exploration(env, agent, cfg, jax.random.key(1), starts, np.asarray(starts) + 2)
    assert not starts.is_deleted() and float(jnp.sum(starts)) == 0.0
    cycle = ER.env_jit(env, ("cycle", cfg), None)  # the one run_exploration compiled
    # compiled once for the whole run: the first state has the types of every later one (a
    # weak-typed d_to_nodes from init_state once made the second cycle compile again)
    assert run.cycles >= 2 and cycle._cache_size() == 1
    given = jax.tree.map(jnp.copy, run.state)
    new, _ = cycle(agent, cfg.params(), given)
    assert given.graph.node_obs.is_deleted() and given.buffer.frames.is_deleted()
    np.testing.assert_array_equal(new.graph.num_nodes, run.state.graph.num_nodes)  # full
    assert int(new.steps[0]) == int(run.state.steps[0]) + cfg.horizon


def _hand_graph(node_obs, node_poses, counts, edges, capacity):
    """One world's graph (numpy arrays: no eager jax ops, whose op-by-op dispatch costs seconds)
    with nodes node_obs [K, h, w, 3] at node_poses [K, 3] in slots 0..K-1, visit counts [K]
    and edges {(src, dst): steps} (not driven)."""
    k, m = len(node_obs), capacity

    def slots(x, dtype):
        out = np.zeros((m, *np.shape(x)[1:]), dtype)
        out[:k] = x
        return out

    dist = np.full((m, m), np.inf, np.float32)
    dist[np.arange(k), np.arange(k)] = 0.0
    for (a, b), w in edges.items():
        dist[a, b] = w
    return G.GraphState(
        node_obs=slots(node_obs, np.uint8), node_pose=slots(node_poses, np.float32),
        counts=slots(counts, np.int32), valid=np.arange(m) < k, dist=dist,
        driven=np.zeros((m, m), bool), num_nodes=np.int32(k), overflow=np.bool_(False),
    )  # fmt: skip


def test_one_cycle_drives_to_the_least_explored_neighbour_and_counts_the_visit(oracle_setup):
    # One Alg. 1 cycle worked by hand, eps = 1 (never feasible). Both worlds: node 0 at the
    # origin (count 3), node 1 at x = 3 m (count 1), edges of 12 steps both ways; the robot
    # faces +x at x = -0.25 m (world 0) / +0.25 m (world 1). The oracle's d bar is the range
    # over 1 m/s x 0.25 s: o_t -> nodes 0, 1 is (1, 13) / (1, 11) steps, so v = node 0, whose
    # only neighbour within delta2 = 15 is node 1 (the least explored: the frontier), d bar
    # 13 / 11 >= delta1 = 4: mode 2, drive to the frontier with z_front = node 1's latent
    # (3, 0) / 10 (std e^-9). Full speed (1 m/s: range >= 0.5 m) for H = 4 steps of 0.25 m
    # ends at x = 0.75 / 1.25 m, nearer node 0 (3 / 5 steps) than node 1 (9 / 7): node 0's
    # count 3 -> 4, and o_H becomes node 2 (count 1) with predicted edges to and from nodes 0
    # and 1 (all < edge_threshold 20) and the temporal edge v = 0 -> 2 of min(predicted, steps
    # driven): min(3, 4) = 3 / min(5, 4) = 4 (both sides of the min).
    env, agent = oracle_setup
    cfg = dataclasses.replace(CFG, capacity=3, eps=1.0)  # the compiled cycle of the tests above
    starts = np.array([[-0.25, 0.0, 0.0], [0.25, 0.0, 0.0]], np.float32)
    nodes = np.array([[0.0, 0.0, 0.0], [3.0, 0.0, 0.0]], np.float32)
    # the node images from start_episode's jitted render (the frames at its start poses, the
    # photos at its goal poses), compiled once per env
    _, img0, img1 = ER.start_episode(env, jax.random.key(0), nodes[[0, 0]], nodes[[1, 1]])
    graphs = []
    for i in range(2):
        node_obs = np.stack([np.asarray(img0)[i], np.asarray(img1)[i]])
        g = _hand_graph(node_obs, nodes, [3, 1], {(0, 1): 12.0, (1, 0): 12.0}, cfg.capacity)
        assert G.check_graph(g) == []
        graphs.append(g)
    graph = jax.tree.map(lambda *x: jnp.asarray(np.stack(x)), *graphs)
    env_state, obs, goal = ER.start_episode(env, jax.random.key(0), starts, -starts - 2.0)
    s = E.init_state(cfg, env_state, obs, goal, jnp.asarray(starts), jax.random.key(1))
    s = jax.tree.map(jnp.copy, s.replace(graph=graph))
    cycle = ER.env_jit(env, ("cycle", cfg), lambda: ER.donating_cycle(env, cfg))
    new, out = cycle(agent, cfg.params(), s)
    assert np.asarray(out["mode"]).tolist() == [2, 2]
    assert np.asarray(new.steps).tolist() == [4, 4] and not np.asarray(new.done).any()
    np.testing.assert_allclose(np.asarray(new.pose), [[0.75, 0, 0], [1.25, 0, 0]], atol=2e-3)
    g = new.graph
    assert np.asarray(g.counts).tolist() == [[4, 1, 1]] * 2
    assert np.asarray(g.num_nodes).tolist() == [3, 3] and not np.asarray(g.overflow).any()
    np.testing.assert_allclose(
        np.asarray(g.node_pose)[:, 2], [[0.75, 0, 0], [1.25, 0, 0]], atol=2e-3
    )
    want = np.array(
        [[[0, 12, 3], [12, 0, 9], [3, 9, 0]], [[0, 12, 4], [12, 0, 7], [5, 7, 0]]], np.float32
    )  # dist[w, src, dst]
    np.testing.assert_allclose(np.asarray(g.dist), want, atol=0.02)
    driven = np.zeros((2, 3, 3), bool)
    driven[:, 0, 2] = True
    np.testing.assert_array_equal(np.asarray(g.driven), driven)
    g = jax.device_get(g)
    assert all(G.check_graph(jax.tree.map(lambda x, i=i: x[i], g)) == [] for i in range(2))


@pytest.mark.slow  # ~40-50 s CPU: compiles the MobileNet cycle, navigation and fine-tuning
def test_untrained_model_with_finetuning_is_sane():
    env = ToyEnv(2)
    model = LatentGoalModel(MCFG, rngs=nnx.Rngs(0))
    agent = am.split_model(model)
    # An untrained decoder predicts d ~ 0 everywhere, so it would "arrive" at once; eps = 1
    # makes every goal infeasible so the agent explores until the time limit.
    cfg = dataclasses.replace(
        CFG, time_limit_s=3.0, nav_time_limit_s=2.0, eps=1.0, finetune=True, finetune_batch=8,
        finetune_chunk=2, finetune_max_steps=2,
    )  # fmt: skip
    starts = np.array([[0.0, 0.0, 0.0], [-2.0, 1.0, 1.0]], np.float32)
    goals = np.array([[4.0, 4.0, 0.0], [2.0, -3.0, 0.0]], np.float32)
    occ = env.occupancy()
    results, ex, nav = N.run_episodes(env, agent, cfg, jax.random.key(2), starts, goals, [occ] * 2)
    assert ex.finetune_losses and all(np.isfinite(ex.finetune_losses))
    # a round is one chunk here (finetune_max_steps = finetune_chunk), at most one per cycle
    assert ex.finetune_rounds == len(ex.finetune_losses) and 1 <= ex.finetune_rounds <= ex.cycles
    # Fine-tuning changed the shared weights.
    moved = jax.tree.map(lambda a, b: float(jnp.max(jnp.abs(a - b))), ex.agent.params, agent.params)
    assert max(jax.tree.leaves(moved)) > 0
    buf = ex.state.buffer
    assert (np.asarray(buf.length) <= cfg.horizon).all() and int(np.asarray(buf.total).sum()) > 0
    limit_s = cfg.max_cycles * cfg.horizon * cfg.dt
    assert not ex.stopped.any() and ex.cycles == cfg.max_cycles == 3
    for r in results:
        for k in ("exploration_time_s", "navigation_time_s", "area_covered_m2", "t_star_s"):
            assert np.isfinite(r[k]) and r[k] >= 0
        assert r["exploration_time_s"] == pytest.approx(limit_s)
        assert r["graph_nodes"] == 1 + cfg.max_cycles  # start node + one per cycle
        assert 0.0 <= r["sct"] <= 1.0 and 0.0 <= r["explore_sct"] <= 1.0
        assert 1 <= r["graph_nodes"] <= cfg.capacity and not r["overflow"]
        assert G.check_graph(r["graph"]) == []
        assert len(r["trajectory"]) == 1 + round(r["exploration_time_s"] / cfg.dt)
        assert np.isfinite(r["trajectory"]).all() and np.isfinite(r["nav_trajectory"]).all()
        # Success is judged from ground truth: a stop inside the radius (where the run ended
        # is not enough: a run the time limit ends is a failure).
        final = r["nav_trajectory"][-1]
        inside = np.hypot(*(final[:2] - goals[r["world"], :2])) < 1.5
        stopped = r["navigation_time_s"] < cfg.nav_max_cycles * cfg.horizon * cfg.dt
        assert r["success"] == (inside and stopped)


def _bar_buffer(n=2, s=4, h=4, size=32):
    """Segments whose frames show a bright bar at row 6 t + 2 on a per-segment background: the
    distance label (length - t) is the bar's offset between o_t and the endpoint, and the action
    (0.5, +-0.5) follows the background's red channel, so both are learnable from the pixels."""
    rng = np.random.default_rng(0)
    frames = np.zeros((n, s, h + 1, size, size, 3), np.uint8)
    actions = np.zeros((n, s, h, 2), np.float32)
    length = np.full((n, s), h, np.int32)
    length[:, 1], length[:, 3] = 2, 3  # cut short (collision / stop): other endpoints
    for w in range(n):
        for g in range(s):
            turn = 1.0 if (w + g) % 2 else -1.0
            background = np.array([160 if turn > 0 else 40, *rng.integers(30, 90, 2)], np.uint8)
            frames[w, g] = background
            for t in range(h + 1):
                frames[w, g, t, 6 * t + 2 : 6 * t + 5] = 255
            actions[w, g] = (0.5, 0.5 * turn)
    return E.SegmentBuffer(
        jnp.asarray(frames), jnp.asarray(actions), jnp.asarray(length),
        jnp.zeros(n, jnp.int32), jnp.full(n, s, jnp.int32),
    )  # fmt: skip


@pytest.fixture
def optimised_compiles():
    """XLA's full pipeline for one test (conftest turns most of it off): slower to compile, but
    a test that runs a compiled step hundreds of times gains more than it loses."""
    old = jax.config.read("jax_disable_most_optimizations")
    jax.config.update("jax_disable_most_optimizations", False)
    yield
    jax.config.update("jax_disable_most_optimizations", old)


@pytest.mark.slow  # ~30-35 s on 2 CPU cores, most of it compiling the 20-step chunk
def test_finetuning_on_collected_segments_lowers_eq2_on_them(optimised_compiles):
    buffer = _bar_buffer()
    model = LatentGoalModel(ModelConfig(image_width=32, image_height=32, width=0.25, blocks=4),
                            rngs=nnx.Rngs(0))  # fmt: skip
    agent = am.split_model(model)
    # Every stored (o_t, o_length, a_t, length - t), scored in one batch by the train-mode
    # model (batch statistics, as fine-tuning sees them) with one fixed latent draw.
    length = np.asarray(buffer.length)
    w, g, t = np.nonzero(np.arange(4)[None, None, :] < length[..., None])
    stored = {
        "obs": buffer.frames[w, g, t], "goal": buffer.frames[w, g, length[w, g]],
        "action": buffer.actions[w, g, t], "distance": jnp.asarray(length[w, g] - t, jnp.float32),
    }  # fmt: skip
    assert len(t) == 26

    @jax.jit
    def on_stored(agent):
        m = nnx.merge(agent.gd_train, agent.params, agent.rest, copy=True)
        metrics = losses.recon_loss(m, stored, jax.random.key(0), 0.01)[1]
        # the distances those metrics score (recon_loss's latent draw: the same key)
        mean, log_std = m.encode(stored["obs"], stored["goal"])
        dec, _ = m.decode(sample_latent(jax.random.key(0), mean, log_std), stored["obs"])
        return metrics, dec[:, 2] * m.cfg.distance_scale

    optimizer = optax.adam(1e-3)
    opt_state = optimizer.init(agent.params)
    ft = am.make_finetune(optimizer, batch_size=16, chunk=20)
    before, key = jax.device_get(on_stored(agent)[0]), jax.random.key(0)
    for _ in range(25):
        key, k = jax.random.split(key)
        agent, opt_state, _ = ft(agent, opt_state, buffer, k, jnp.float32(0.01))
    after, pred = jax.device_get(on_stored(agent))
    # measured (2-core CPU, 4 blocks, 500 steps of 16): Eq. 2 8.6 -> -4.2, action MAE
    # 0.95 -> 0.037, distance MAE 6.5 -> 0.27 steps, correlation with the labels r = 0.95.
    assert after["loss"] < 0.15 * before["loss"] and after["nll"] < 0.15 * before["nll"]
    assert after["action_mae"] < 0.4 * before["action_mae"]
    assert after["distance_mae_steps"] < 0.5 * before["distance_mae_steps"]
    # Those bars are relative to a random init, which a constant prediction already beats, as
    # does fine-tuning on scrambled labels (each example's action and distance rolled by one in
    # the batch: 0.27, 0.98 steps, r = -0.05). So, absolute bars: beat the best constant
    # predictor (the labels' median: action off by 0.25, distance by 11 / 13 = 0.85 steps),
    # the action by half, and rank the distances (r). Batch 16, not 8: with 8 the distance is
    # learnt in 500 steps for some batch draws and not others (fine-tuning keys 0-3: MAE
    # 0.36-2.99 steps, r 0.18-0.92; action 0.06-0.11); with 16, keys 0-3 give 0.27-0.59 steps,
    # r 0.85-0.95, action 0.03-0.07 (scrambled: 0.98-1.22 steps, r -0.30 to -0.02, action
    # 0.27-0.30).
    label, action = np.asarray(stored["distance"]), np.asarray(stored["action"])
    np.testing.assert_allclose(np.abs(pred - label).mean(), after["distance_mae_steps"], rtol=1e-4)
    assert after["action_mae"] < 0.5 * np.abs(action - np.median(action, 0)).mean()
    assert after["distance_mae_steps"] < np.abs(label - np.median(label)).mean()
    assert np.corrcoef(pred, label)[0, 1] > 0.6


def test_backup_override_reverses_then_turns_after_a_hit():
    # World 0 hit something at the previous step: 4 commands of -0.5 m/s, then 4 of +-1.5 rad/s
    # (sim/robot.BackupConfig), then the policy again; world 1 keeps the policy's command.
    from recon_jax.sim import robot as R

    cfg = E.ExploreConfig()
    bs, key = R.backup_init(2), jax.random.key(0)
    policy = jnp.array([[1.0, 0.2], [1.0, 0.2]])
    hit = jnp.array([True, False])
    seen = []
    for t in range(9):
        a, bs = E.backup_override(cfg, bs, hit if t == 0 else jnp.zeros(2, bool), policy, key)
        seen.append(np.asarray(a))
    seen = np.stack(seen)
    np.testing.assert_allclose(seen[:4, 0], [[-0.5, 0.0]] * 4)
    assert np.all(seen[4:8, 0, 0] == 0.0) and np.all(np.abs(seen[4:8, 0, 1]) == 1.5)
    assert len(set(np.sign(seen[4:8, 0, 1]))) == 1  # one turn direction per manoeuvre
    np.testing.assert_allclose(seen[8, 0], [1.0, 0.2])
    np.testing.assert_allclose(seen[:, 1], np.tile([1.0, 0.2], (9, 1)))
    off = dataclasses.replace(cfg, backup=False)
    a, _ = E.backup_override(off, R.backup_init(2), hit, policy, key)
    np.testing.assert_array_equal(a, policy)


def test_a_back_up_begun_at_a_cycles_end_runs_on_into_the_next():
    # A manoeuvre with 6 of its 8 commands left (2 reversing, then 4 turning) handed to
    # SubgoalNavigate (as the cycle hands over the one it carries): its first commands are the
    # manoeuvre's, not the policy's, and what is left comes back for the next cycle.
    from recon_jax.sim import robot as R

    env = ToyEnv(1)
    agent = am.split_model(OracleModel(MCFG))
    m = agent.acting()
    cfg, p = CFG, CFG.params()
    state = env.reset(jax.random.key(0), jnp.zeros((1, 3)))
    obs = env.observe(state)
    goal = env.render(jnp.array([[3.0, 0.0, 0.0]]))
    z = jnp.zeros((1, MCFG.latent_dim)).at[0, :2].set(jnp.array([0.3, 0.0]))  # drive to +x
    carried = R.BackupState(remaining=jnp.array([6]), turn_sign=jnp.array([1.0]))
    out = E.subgoal_navigate(env, m, cfg, p, state, obs, goal, z, jnp.ones(1, bool),
                             jax.random.key(1), backup=carried, hit=jnp.zeros(1, bool))  # fmt: skip
    actions, bs = np.asarray(out[5])[0], out[10]
    h = cfg.horizon
    expect = [[-0.5, 0.0]] * 2 + [[0.0, 1.5]] * min(4, h - 2)
    np.testing.assert_allclose(actions[: len(expect)], expect, atol=1e-6)
    assert int(bs.remaining[0]) == max(0, 6 - h)
    # Without a carried manoeuvre the policy drives from the first step.
    fresh = E.subgoal_navigate(env, m, cfg, p, state, obs, goal, z, jnp.ones(1, bool),
                               jax.random.key(1))  # fmt: skip
    assert np.asarray(fresh[5])[0, 0, 0] > 0


class CountingOracle(OracleModel):
    """OracleModel that records the batch size of every encoder call the device executes
    (jax.debug.callback runs only in the branch of a lax.cond that is taken)."""

    def __init__(self, cfg, calls):
        super().__init__(cfg)
        self.calls = calls

    def encode(self, obs, goal):
        jax.debug.callback(lambda b: self.calls.append(int(b)), obs.shape[0])
        return super().encode(obs, goal)


def test_chunked_node_pairs_skip_empty_chunks_and_match_one_call():
    # 2 worlds x 7 slots in chunks of 3: {0-2}, {3-5} and {4-6} (the last overlaps, no padding).
    calls = []
    m, env = CountingOracle(MCFG, calls), ToyEnv(2)
    node_obs = jax.vmap(env.render)(
        jax.random.uniform(jax.random.key(0), (2, 7, 3), minval=-3.0, maxval=3.0)
    )
    obs = env.render(jnp.array([[0.0, 0.0, 0.0], [1.0, -1.0, 2.0]]))
    dirs = ("to", "from")
    pairs = jax.jit(
        lambda valid, c: am.node_pairs_chunked(
            m, obs, m.obs_features(obs), node_obs, valid, c, dirs
        ),
        static_argnums=1,
    )
    prefix = jnp.arange(7)[None] < jnp.array([[2], [4]])  # slots 0-1 and 0-3 used
    ref = pairs(prefix, 0)  # one call over every slot, as before chunking
    jax.block_until_ready(ref)
    assert calls == [2 * 2 * 7]  # both directions x N x M
    calls.clear()
    out = pairs(prefix, 3)
    jax.block_until_ready(out)
    assert calls == [2 * 2 * 3] * 2  # chunks {0-2}, {3-5} run; {4-6} skipped
    v = np.asarray(prefix)
    for r, o in zip(ref, out, strict=True):
        for a, b in zip(r, o, strict=True):
            assert a.shape == b.shape
            np.testing.assert_allclose(np.asarray(b)[v], np.asarray(a)[v], rtol=1e-6, atol=1e-5)
        assert np.isinf(np.asarray(o[2])[:, 6]).all() and not np.asarray(o[0])[:, 6].any()
    # Not a prefix (a loaded graph may hold anything): {0-2} and {4-6} run, {3-5} is skipped.
    calls.clear()
    scattered = jnp.zeros((2, 7), bool).at[0, 0].set(True).at[1, 6].set(True)
    out = pairs(scattered, 3)
    jax.block_until_ready(out)
    assert calls == [2 * 2 * 3] * 2
    v = np.asarray(scattered)
    for r, o in zip(ref, out, strict=True):
        for a, b in zip(r, o, strict=True):
            np.testing.assert_allclose(np.asarray(b)[v], np.asarray(a)[v], rtol=1e-6, atol=1e-5)


def test_association_pixel_cap_shrinks_the_chunk_not_the_result():
    hw = (48, 64)
    # 1,024 worlds x 16 slots x 2 directions = 32,768 pairs of 64x48: exactly the default cap.
    cap = E.ExploreConfig().association_max_pixels
    assert am.effective_chunk(1024, 64, 16, 2, hw, cap) == 16
    assert am.effective_chunk(4096, 64, 16, 2, hw, cap) == 4  # 131,072 pairs -> 32,768
    assert am.effective_chunk(1024, 64, 16, 2, (120, 160), cap) == 2  # 6.25x the pixels
    assert am.effective_chunk(10**6, 64, 16, 2, hw, cap) == 1  # never below one slot
    assert am.effective_chunk(4, 64, 0, 2, hw, cap) == 64  # 0 = all slots, under the cap
    assert am.effective_chunk(4096, 64, 16, 2, hw, 0) == 16  # no cap
    # In use: 2 worlds x 7 slots, chunks of 3 asked, a cap of 2 x 2 x 2 pairs -> chunks of 2.
    calls = []
    m, env = CountingOracle(MCFG, calls), ToyEnv(2)
    node_obs = jax.vmap(env.render)(
        jax.random.uniform(jax.random.key(1), (2, 7, 3), minval=-3.0, maxval=3.0)
    )
    obs = env.render(jnp.array([[0.0, 0.0, 0.0], [1.0, -1.0, 2.0]]))
    valid = jnp.arange(7)[None] < jnp.array([[5], [3]])
    run = lambda c, px: am.node_pairs_chunked(
        m, obs, m.obs_features(obs), node_obs, valid, c, ("to", "from"), px
    )
    ref = jax.block_until_ready(run(0, 0))
    calls.clear()
    out = jax.block_until_ready(run(3, 2 * 2 * 2 * hw[0] * hw[1]))
    assert calls == [2 * 2 * 2] * 3  # chunks {0-1}, {2-3}, {4-5} run; {5-6} skipped
    v = np.asarray(valid)
    for r, o in zip(ref, out, strict=True):
        for a, b in zip(r, o, strict=True):
            np.testing.assert_allclose(np.asarray(b)[v], np.asarray(a)[v], rtol=1e-6, atol=1e-5)


def _explore_unchunked_and_chunked(env, agent):
    """The same short exploration with association over all slots at once and in chunks of 3.

    eps = 1: never feasible, so both explore for all 6 cycles and fill 7 of the 8 slots: the
    graph starts with 1 node (chunks {3-5}, {5-7} skipped) and ends with every chunk in use.
    """
    starts = np.array([[0.0, 0.0, 0.0], [-2.0, 1.0, 1.0]], np.float32)
    goals = np.array([[4.0, 4.0, 0.0], [2.0, -3.0, 0.0]], np.float32)
    runs = []
    for c in (0, 3):
        cfg = dataclasses.replace(CFG, eps=1.0, association_chunk=c)
        runs.append(ER.run_exploration(env, agent, cfg, jax.random.key(4), starts, goals))
    return runs


def _assert_same_exploration(full, chunked):
    """Same graph (dist to 1e-5, everything else exactly), same trajectories (1e-5 m)."""
    assert full.cycles == chunked.cycles == CFG.max_cycles
    gf, gc = full.state.graph, chunked.state.graph
    assert (np.asarray(gf.num_nodes) == 1 + CFG.max_cycles).all()
    for name in ("valid", "counts", "num_nodes", "overflow", "node_obs"):
        np.testing.assert_array_equal(np.asarray(getattr(gc, name)), np.asarray(getattr(gf, name)))
    df, dc = np.asarray(gf.dist), np.asarray(gc.dist)
    np.testing.assert_array_equal(np.isinf(dc), np.isinf(df))
    np.testing.assert_allclose(dc[np.isfinite(df)], df[np.isfinite(df)], rtol=1e-5, atol=1e-5)
    for a, b in zip(full.trajectories, chunked.trajectories, strict=True):
        np.testing.assert_allclose(b, a, atol=1e-5)
    np.testing.assert_array_equal(chunked.steps, full.steps)


def test_chunked_association_gives_the_same_exploration_oracle(oracle_setup):
    _assert_same_exploration(*_explore_unchunked_and_chunked(*oracle_setup))


def test_reused_association_gives_the_same_exploration(oracle_setup):
    """o_t's distances carried from the last cycle's o_H pass (ExploreConfig.reuse_association)
    explore exactly as a fresh o_t pass each cycle; the carried ones are the fresh ones; a
    stale cache is recomputed, and a fresh one is really what the cycle reads."""
    env, agent = oracle_setup
    starts = np.array([[0.0, 0.0, 0.0], [-2.0, 1.0, 1.0]], np.float32)
    goals = np.array([[4.0, 4.0, 0.0], [2.0, -3.0, 0.0]], np.float32)
    runs = [
        ER.run_exploration(
            env,
            agent,
            dataclasses.replace(CFG, eps=1.0, reuse_association=reuse),
            jax.random.key(4),
            starts,
            goals,
        )  # fmt: skip
        for reuse in (False, True)
    ]
    _assert_same_exploration(*runs)
    s, m = runs[1].state, agent.acting()
    assert bool(jnp.all(s.d_fresh)) and not bool(jnp.any(runs[0].state.d_fresh))
    ((_, _, fresh),) = E.node_scorer(CFG, m, s)(s.obs, m.obs_features(s.obs), ("to",))
    v = np.asarray(s.graph.valid)
    np.testing.assert_allclose(np.asarray(s.d_to_nodes)[v], np.asarray(fresh)[v], atol=1e-5)
    # One more cycle from a wrong cache: marked stale it is recomputed (same graph as from the
    # right cache); trusted, it misassociates o_t (all distances 0: slot 0 is the nearest), so
    # the cycle's temporal edge starts at slot 0.
    cfg = dataclasses.replace(CFG, eps=1.0)
    step = jax.jit(lambda a, p, s: E.cycle(env, cfg, a, p, s))
    p = cfg.params()
    wrong = s.replace(d_to_nodes=jnp.zeros_like(s.d_to_nodes))
    right_out, _ = step(agent, p, s)
    stale_out, _ = step(agent, p, E.mark_stale(wrong))
    trusted_out, _ = step(agent, p, wrong)
    np.testing.assert_array_equal(
        np.asarray(stale_out.graph.counts), np.asarray(right_out.graph.counts)
    )
    np.testing.assert_allclose(np.asarray(stale_out.pose), np.asarray(right_out.pose), atol=1e-5)
    np.testing.assert_array_equal(
        np.asarray(stale_out.graph.driven), np.asarray(right_out.graph.driven)
    )
    new = CFG.max_cycles + 1  # the slot this cycle fills (slots 0..6 were filled before)
    assert np.asarray(trusted_out.graph.driven)[:, 0, new].all()
    assert not np.asarray(right_out.graph.driven)[:, 0, new].any()


def _partly_filled_graphs(image_shape, filled, key):
    """Toy-world graphs of 6 slots, world i with its first filled[i] valid (random node poses),
    and one random frame per world: (graph [N, ...], obs [N, h, w, 3])."""
    env, n = ToyEnv(len(filled)), len(filled)
    k_nodes, k_obs = jax.random.split(key)
    graph = jax.vmap(lambda _: G.init_graph(6, image_shape))(jnp.arange(n))
    poses = jax.random.uniform(k_nodes, (n, 6, 3), minval=-4.0, maxval=4.0)
    graph = graph.replace(
        node_obs=jax.vmap(env.render)(poses),
        valid=jnp.arange(6)[None] < jnp.array(filled)[:, None],
    )
    return graph, env.render(jax.random.uniform(k_obs, (n, 3), minval=-4.0, maxval=4.0))


def test_chunked_association_gives_the_same_pairs_tiny_model():
    """The MobileNet's association in chunks of 2 slots equals one call over all slots, both
    directions, with partly filled graphs (the whole exploration under chunking is the oracle
    test above; this checks the real network's numerics without compiling the cycle)."""
    agent = am.split_model(LatentGoalModel(MCFG, rngs=nnx.Rngs(0)))
    graph, obs = _partly_filled_graphs(MCFG.image_shape, (6, 3, 1), jax.random.key(11))

    def pairs(chunk):
        cfg = dataclasses.replace(CFG, association_chunk=chunk)
        m = agent.acting()
        run = lambda o, g: E.graph_pairs(cfg, m, o, m.obs_features(o), g, ("to", "from"))
        return jax.jit(run)(obs, graph)

    whole, chunked = pairs(0), pairs(2)
    valid = np.asarray(graph.valid)
    for a, b in zip(whole, chunked, strict=True):
        for x, y in zip(a, b, strict=True):
            x, y = np.asarray(x), np.asarray(y)
            np.testing.assert_allclose(x[valid], y[valid], rtol=1e-5, atol=1e-5)
    d = np.asarray(whole[0][2])
    assert np.isfinite(d[valid]).all() and np.ptp(d[valid]) > 0  # real, varied distances


def test_feasible_max_steps_adds_a_distance_condition():
    # Posterior N(0, I)-like latents pass r(z) > eps; only the distance condition differs.
    n, dim = 6, 64
    mean, log_std = jnp.zeros((n, dim)), jnp.full((n, dim), -20.0)  # z = mean = 0: tail 1
    d_goal = jnp.array([1.0, 3.9, 5.0, 7.9, 8.0, 30.0])
    key = jax.random.key(0)
    paper = E.ExploreConfig().params()
    _, feasible, arrived = E.goal_test(mean, log_std, d_goal, key, paper)
    assert feasible.all()  # inf: the paper's test alone
    np.testing.assert_array_equal(arrived, d_goal < 4.0)
    p = E.ExploreConfig(feasible_max_steps=8.0).params()
    _, feasible, arrived = E.goal_test(mean, log_std, d_goal, key, p)
    np.testing.assert_array_equal(feasible, [True, True, True, True, False, False])
    np.testing.assert_array_equal(arrived, d_goal < 4.0)  # arrival unchanged below delta1


class _RelativeOracle(OracleModel):
    """z = the goal's position in the robot frame AT ENCODING TIME (/ 10); the decoder steers from
    z alone. With a latent fixed for the horizon it keeps the turn it started with; re-encoded
    every step (goal_servo) it turns until it faces the goal, then drives to it."""

    def encode(self, obs, goal):
        p, g = decode_pose(obs), decode_pose(goal)
        rel = g[:, :2] - p[:, :2]
        c, s = jnp.cos(p[:, 2]), jnp.sin(p[:, 2])
        local = jnp.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1]], -1)
        mean = jnp.zeros((obs.shape[0], self.cfg.latent_dim)).at[:, :2].set(local / 10.0)
        return mean, jnp.full_like(mean, -9.0)

    def decode_features(self, z, features):
        rel = z[:, :2] * 10.0
        rng, err = jnp.hypot(rel[:, 0], rel[:, 1]), jnp.arctan2(rel[:, 1], rel[:, 0])
        w = jnp.clip(2.0 * err, -self.w_max, self.w_max)
        v = self.v_max * jnp.clip(jnp.cos(err), 0.0, 1.0) * jnp.clip(rng / 0.5, 0.0, 1.0)
        mean = jnp.stack([v, w, rng / (self.v_max * self.dt) / self.cfg.distance_scale], -1)
        return mean, jnp.full_like(mean, -3.0)


def test_goal_servo_re_encodes_the_goal_latent_every_step():
    env, agent = ToyEnv(1), am.split_model(_RelativeOracle(MCFG))
    cfg = dataclasses.replace(CFG, horizon_s=3.0, time_limit_s=3.0)  # one 12-step cycle
    starts = np.array([[0.0, 0.0, 0.0]], np.float32)
    goals = np.array([[0.0, 3.0, 0.0]], np.float32)  # 3 m to the left: 90 degrees off
    ends = {}
    for servo in (False, True):
        run = ER.run_exploration(
            env, agent, dataclasses.replace(cfg, goal_servo=servo), jax.random.key(0),
            starts, goals,
        )  # fmt: skip
        ends[servo] = np.hypot(*(run.trajectories[0][-1, :2] - goals[0, :2]))
    # Fixed latent: "turn left, range 3 m, goal 90 degrees off" for all 12 steps: it spins in
    # place (v = cos 90 = 0) and ends where it started. Re-encoded: it turns to face the goal
    # (~1.6 s at 1 rad/s) and drives the rest of the cycle.
    assert ends[False] == pytest.approx(3.0, abs=0.05)
    assert ends[True] < 2.2


def test_bfloat16_association_stays_within_its_tolerance():
    """association_dtype="bfloat16" on the shipped model: the same associated nodes, distances
    within 5% + 0.1 steps of float32 and posterior means within 0.1 (the stated tolerance;
    measured here since eval-mode BatchNorm normalises in float32: up to 0.26 steps, 2.9% of
    the distance, and 0.06; before, with BatchNorm wholly in bfloat16, 0.81 steps, 7.7%, and
    0.15, against the stop threshold delta1 = 4), float32 outputs."""
    from pathlib import Path

    from recon_jax.checkpoint import load_model

    model, mcfg = load_model(Path(__file__).resolve().parents[1] / "data" / "pretrained")
    agent = am.split_model(model)
    graph, obs = _partly_filled_graphs(mcfg.image_shape, (6, 4, 1), jax.random.key(7))

    def pairs(dtype):
        cfg = dataclasses.replace(CFG, association_dtype=dtype, association_chunk=0)
        run = lambda a, o, g: E.graph_pairs(cfg, a.acting(), o, a.acting().obs_features(o), g,
                                            ("to", "from"))  # fmt: skip
        lowered = jax.jit(run).lower(agent, obs, graph)  # traced once: program text and run
        return lowered.compile()(agent, obs, graph), lowered.as_text()

    (ref, program32), (low, program16) = pairs("float32"), pairs("bfloat16")
    assert "bf16" in program16 and "bf16" not in program32
    valid = np.asarray(graph.valid)
    for (mu32, _, d32), (mu16, _, d16) in zip(ref, low, strict=True):
        assert d16.dtype == jnp.float32 and mu16.dtype == jnp.float32
        d32, d16 = np.asarray(d32)[valid], np.asarray(d16)[valid]
        assert np.all(np.isfinite(d16))
        assert np.all(np.abs(d16 - d32) <= 0.05 * np.abs(d32) + 0.1), (d32, d16)
        err = np.abs(np.asarray(mu16) - np.asarray(mu32))[valid]
        # Posterior means: norms ~2.5 here; measured error up to 0.06 per component.
        assert err.max() < 0.1
    # The associated vertex (nearest valid node) is the same in every world.
    to32, to16 = np.asarray(ref[0][2]), np.asarray(low[0][2])
    masked = lambda d: np.where(valid, d, np.inf).argmin(axis=1)
    assert (masked(to16) == masked(to32)).all()
    with pytest.raises(ValueError, match="association_dtype"):
        E.ExploreConfig(association_dtype="float16")
    # Strategy names are checked too: a typo must not run RECON's default silently.
    for field in ("subgoal_strategy", "frontier", "nav_edges"):
        with pytest.raises(ValueError, match=f"ExploreConfig.{field}"):
            E.ExploreConfig(**{field: "random_neighbour"})


class LateOracle(OracleModel):
    """OracleModel as a late-fusion model: its 'frame features' are the decoded poses and its
    encoder head reads the goal's, so it encodes exactly as OracleModel does."""

    def frame_features(self, images):
        return decode_pose(images)

    def encode_frame_features(self, f_obs, f_goal):
        mean = jnp.zeros((f_obs.shape[0], self.cfg.latent_dim)).at[:, :2].set(f_goal[:, :2] / 10)
        return mean, jnp.full_like(mean, -9.0)

    def encode(self, obs, goal):
        return self.encode_frame_features(self.frame_features(obs), self.frame_features(goal))


def test_cached_node_features_give_the_same_exploration():
    """A late-fusion model explores with the nodes' features cached (association runs only the
    heads); the same model without the cache (early-fusion path) explores identically, and the
    cache at the end holds every valid node's features."""
    late_cfg = dataclasses.replace(MCFG, encoder_fusion="late")
    env = ToyEnv(2)
    plain, late = am.split_model(OracleModel(MCFG)), am.split_model(LateOracle(late_cfg))
    assert not am.is_late_fusion(plain.acting()) and am.is_late_fusion(late.acting())
    full, _ = _explore_unchunked_and_chunked(env, plain)
    cached, chunked_cached = _explore_unchunked_and_chunked(env, late)
    assert full.state.node_feats is None and cached.state.node_feats is not None
    _assert_same_exploration(full, cached)
    _assert_same_exploration(full, chunked_cached)
    g = cached.state.graph
    want = am.node_features(late.acting(), g.node_obs, g.valid)
    # Under a pixel cap of one slot per call (C = 1) the features are the same.
    one_slot = g.node_obs.shape[0] * g.node_obs.shape[2] * g.node_obs.shape[3]
    capped = am.node_features(late.acting(), g.node_obs, g.valid, 16, max_pixels=one_slot)
    for a, b in ((capped.enc, want.enc), (capped.dec, want.dec)):
        np.testing.assert_allclose(
            np.asarray(a)[np.asarray(g.valid)], np.asarray(b)[np.asarray(g.valid)], atol=1e-6
        )
    v = np.asarray(g.valid)
    nf = cached.state.node_feats
    for got, ref in ((nf.enc, want.enc), (nf.dec, want.dec)):
        np.testing.assert_allclose(np.asarray(got)[v], np.asarray(ref)[v], atol=1e-6)
    # The node poses the cache holds are the graph's node poses (decode_pose is exact to 1 cm).
    np.testing.assert_allclose(
        np.asarray(nf.enc)[v][:, :2], np.asarray(g.node_pose)[v][:, :2], atol=0.02
    )


def test_set_node_features_writes_only_where_asked():
    nf = am.NodeFeatures(enc=jnp.zeros((3, 4, 2)), dec=jnp.zeros((3, 4, 1)))
    slot, write = jnp.array([1, -1, 3]), jnp.array([True, True, False])
    out = am.set_node_features(nf, slot, jnp.ones((3, 2)), jnp.full((3, 1), 2.0), write)
    enc, dec = np.asarray(out.enc), np.asarray(out.dec)
    assert (enc[0, 1] == 1).all() and dec[0, 1, 0] == 2  # written
    assert not enc[1].any() and not enc[2].any()  # overflow (-1) and write=False: untouched
    assert enc.sum() == 2 and dec.sum() == 2


class _HeadingOracle(OracleModel):
    """The oracle, but it recognises its goal only near the photo's heading (like the learned
    model, RESULTS.md 1g): d = range / step + 8 steps per radian of heading error; and it does
    not move when it stands at the goal's position (so only a look-around turns it)."""

    def encode(self, obs, goal):
        mean, log_std = super().encode(obs, goal)
        return mean.at[:, 2].set(decode_pose(goal)[:, 2] / 10.0), log_std

    def decode_features(self, z, features):
        mean, log_std = super().decode_features(z, features)
        rng = jnp.hypot(*(z[:, :2] * 10.0 - features[:, :2]).T)
        err = jnp.mod(z[:, 2] * 10.0 - features[:, 2] + math.pi, 2 * math.pi) - math.pi
        d = mean[:, 2] + 8.0 * jnp.abs(err) / self.cfg.distance_scale
        still = (rng < 0.1)[:, None]
        mean = jnp.stack([mean[:, 0], mean[:, 1], d], -1)
        return jnp.where(still, mean.at[:, :2].set(0.0), mean), log_std


def test_look_around_turns_in_place_until_the_goal_is_recognised():
    # Three robots standing on their goal's position facing 180 degrees away from the photo's
    # heading, where the heading oracle reads d = 8 pi = 25 steps (the stop test needs < 4, i.e.
    # within 0.5 rad). Per-world traced settings, one compiled cycle:
    # 0: look_trigger_steps 0 (off, the paper): it never stops;
    # 1: trigger 30: it turns at 1 rad/s (0.25 rad per step) and stops once within 0.5 rad,
    #    after ceil((pi - 0.5) / 0.25) = 11 steps;
    # 2: trigger 30 and delta1 0 (the stop test never passes): a full turn of
    #    ceil(2 pi / 0.25) = 26 steps, then 40 steps (look_cooldown_s 10 s) still, then again.
    cfg = dataclasses.replace(CFG, capacity=24, time_limit_s=20.0)
    env = ToyEnv(3)
    agent = am.split_model(_HeadingOracle(MCFG))
    starts = np.tile(np.array([[0.0, 0.0, -math.pi / 2]], np.float32), (3, 1))
    goals = np.tile(np.array([[0.0, 0.0, math.pi / 2]], np.float32), (3, 1))
    p = cfg.params().replace(
        look_trigger_steps=jnp.array([0.0, 30.0, 30.0]), delta1=jnp.array([4.0, 4.0, 0.0])
    )
    run = ER.run_exploration(env, agent, cfg, jax.random.key(0), starts, goals, params=p)
    assert run.stopped.tolist() == [False, True, False]
    assert int(run.steps[1]) == 11
    yaw0, yaw1, yaw2 = (tr[:, 2] for tr in run.trajectories)
    np.testing.assert_allclose(yaw0, -math.pi / 2, atol=1e-6)  # never turned
    assert abs(yaw1[-1] - (-math.pi / 2 + 11 * 0.25)) < 1e-4
    turns = np.round(np.diff(yaw2) / 0.25).astype(int)
    assert turns[:26].tolist() == [1] * 26 and turns[26:66].tolist() == [0] * 40
    assert turns[66:].tolist() == [1] * len(turns[66:]) and len(turns) == 80


class _BelowZeroOracle(_HeadingOracle):
    """The heading oracle with its distance 100 steps lower: below 0 everywhere (a linear head
    can predict that)."""

    def decode_features(self, z, features):
        mean, log_std = super().decode_features(z, features)
        return mean.at[:, 2].add(-100.0 / self.cfg.distance_scale), log_std


def test_look_trigger_zero_is_off_even_below_zero():
    # Predicted distances below 0 with the stop test switched off (delta1 far below): world 0
    # (look_trigger_steps 0, off) never turns; world 1 (trigger 1 step) does.
    cfg = dataclasses.replace(CFG, capacity=24, time_limit_s=4.0)
    agent = am.split_model(_BelowZeroOracle(MCFG))
    starts = np.tile(np.array([[0.0, 0.0, -math.pi / 2]], np.float32), (2, 1))
    goals = np.tile(np.array([[0.0, 0.0, math.pi / 2]], np.float32), (2, 1))
    p = cfg.params().replace(
        look_trigger_steps=jnp.array([0.0, 1.0]), delta1=jnp.array([-1e3, -1e3])
    )
    run = ER.run_exploration(ToyEnv(2), agent, cfg, jax.random.key(0), starts, goals, params=p)
    yaw0, yaw1 = (tr[:, 2] for tr in run.trajectories)
    np.testing.assert_allclose(yaw0, -math.pi / 2, atol=1e-6)
    assert np.abs(np.diff(yaw1)).max() == pytest.approx(0.25, abs=1e-4)


def test_from_env_sizes_the_graph_to_the_time_limit():
    # One node per cycle plus the start: 1200 s at H = 2 s and 4 Hz is 600 cycles, 601 slots (a
    # fixed 256 would overflow after 255 cycles); an explicit capacity is kept.
    from recon_jax.sim.env import EnvConfig

    env_cfg = EnvConfig(num_worlds=1)
    cfg = E.ExploreConfig.from_env(env_cfg, horizon_s=2.0, time_limit_s=1200.0)
    assert cfg.max_cycles == 600 and cfg.capacity == 601
    assert E.ExploreConfig.from_env(env_cfg, horizon_s=5.0).capacity == 241
    assert E.ExploreConfig.from_env(env_cfg, capacity=8, horizon_s=2.0).capacity == 8


def test_finetune_cap_must_be_whole_chunks():
    # Each round runs whole compiled chunks: a cap of 5 steps with chunks of 10 would run 10.
    with pytest.raises(ValueError, match="finetune_max_steps"):
        E.ExploreConfig(finetune_chunk=10, finetune_max_steps=5)
    with pytest.raises(ValueError, match="finetune_max_steps"):
        E.ExploreConfig(finetune_chunk=10, finetune_max_steps=25)
    assert E.ExploreConfig(finetune_chunk=10, finetune_max_steps=30).finetune_max_steps == 30
