"""Alg. 2 (navigate.py) on hand-built graphs in the toy world, with oracle models (toy_world.py).

Goal localisation: a unicycle cannot drive sideways or backwards, so the true steps from o_t
to o_g depend on where o_g lies relative to o_t's heading: d(o_t -> o_g) != d(o_g -> o_t).
Exploration stops short of the goal, facing it (d(o_t -> o_g) < delta1); that node is the
goal's vertex, although from the goal pose it is behind the robot.
Subgoal budget: a subgoal is given up after H steps on it, counted from when it was planned.
"""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
from toy_world import OracleModel, ToyEnv, decode_pose

from recon_jax import agent_model as am
from recon_jax import explore as E
from recon_jax import explore_run as ER
from recon_jax import graph as G
from recon_jax import navigate as N
from recon_jax.config import ModelConfig

MCFG = ModelConfig(image_width=64, image_height=48, width=0.25, blocks=4)
CFG = E.ExploreConfig(capacity=4, horizon_s=1.0, path_max_len=4, finetune=False)


class HeadingOracle(OracleModel):
    """OracleModel whose distance is the unicycle's time to the goal position: turn in place
    towards it, then drive (in steps). Directed: a goal behind the robot costs a half turn."""

    def decode_features(self, z, features):
        mean, log_std = super().decode_features(z, features)
        rel = z[:, :2] * 10.0 - features[:, :2]
        rng = jnp.hypot(rel[:, 0], rel[:, 1])
        err = jnp.arctan2(rel[:, 1], rel[:, 0]) - features[:, 2]
        err = jnp.abs(jnp.mod(err + math.pi, 2 * math.pi) - math.pi)
        err = jnp.where(rng > 1e-3, err, 0.0)
        steps = (rng / self.v_max + err / self.w_max) / self.dt
        return mean.at[:, 2].set(steps / self.cfg.distance_scale), log_std


def _graph(env, node_poses, edges, capacity=CFG.capacity):
    """A one-world batch [1, ...] of a graph with nodes at node_poses and the given edges."""
    g = G.init_graph(capacity, (48, 64, 3))
    far = jnp.full((capacity,), jnp.inf)
    for pose in np.asarray(node_poses, np.float32):
        g, _ = G.add_node(g, env.render(pose[None])[0], jnp.asarray(pose), far, far, 20.0)
    for (a, b), w in edges.items():
        g = G.set_edge(g, a, b, w)
    return jax.tree.map(lambda x: x[None], g)


def test_goal_vertex_is_the_node_the_goal_is_reached_from():
    env = ToyEnv(1)
    agent = am.split_model(HeadingOracle(MCFG))
    goal_pose = np.array([[3.0, 0.0, 0.0]], np.float32)  # facing +x
    # Node 1: where exploration stopped, 0.5 m short of the goal and facing it (2 steps to the
    # goal; from the goal pose it is behind: half a turn + 0.5 m = 14.6 steps). Node 2: 1 m past
    # the goal, straight ahead of it (4 steps from the goal; 16.6 steps to the goal).
    node_poses = np.array([[0.0, 0.0, 0.0], [2.5, 0.0, 0.0], [4.0, 0.0, 0.0]], np.float32)
    graph = _graph(env, node_poses, {})
    goal = env.render(goal_pose)
    m = agent.acting()
    (_, _, d_to_goal), (_, _, d_from_goal) = am.node_pairs(
        m, goal, m.obs_features(goal), graph.node_obs, ("from", "to")
    )
    np.testing.assert_allclose(d_to_goal[0, :3], [12.0, 2.0, 4 + 4 * math.pi], rtol=1e-3)
    np.testing.assert_allclose(
        d_from_goal[0, :3], [12 + 4 * math.pi, 2 + 4 * math.pi, 4.0], rtol=1e-3
    )

    state = env.reset(jax.random.key(0), node_poses[:1])
    s = N.init_nav(
        CFG, agent, graph, state, env.observe(state), goal, state.pose, jax.random.key(1)
    )
    assert int(s.v_goal[0]) == 1


def test_a_replanned_subgoal_gets_its_own_horizon():
    # Nodes on the x axis: 0 start, 3 at 1.1 m (no edge from 0), 1 at 3 m, 2 (the goal's) at 6 m.
    # Cycle 1 plans 0 -> 1 -> 2 and drives 1 m (4 steps at 1 m/s) towards node 1 without
    # reaching it: H steps spent. Cycle 2 associates to node 3, off the path, and replans
    # 3 -> 1 -> 2: node 1 is a fresh subgoal and must be driven to, not skipped at once because
    # the previous subgoal used up its H steps.
    env = ToyEnv(1)
    agent = am.split_model(OracleModel(MCFG))
    nodes = [[0.0, 0.0, 0.0], [3.0, 0.0, 0.0], [6.0, 0.0, 0.0], [1.1, 0.0, 0.0]]
    graph = _graph(env, nodes, {(0, 1): 12.0, (1, 2): 12.0, (3, 1): 8.0})
    cfg = dataclasses.replace(CFG, nav_time_limit_s=2.0 * CFG.horizon_s)
    seen = []

    def log(c, s, out):
        path = np.asarray(s.path[0, : int(s.path_len[0])]).tolist()
        seen.append((int(out["vertex"][0]), path, int(s.pos[0])))

    start, goal = np.zeros((1, 3), np.float32), np.array([[6.5, 0.0, 0.0]], np.float32)
    N.run_navigation(env, agent, graph, cfg, jax.random.key(0), start, goal, log=log)
    assert seen[0] == (0, [0, 1, 2], 0)  # still on the way to node 1 after H steps
    assert seen[1] == (3, [3, 1, 2], 0)  # replanned; node 1 is still the subgoal
    # both cycles ran one compile: init_nav's state has the types of the cycle's output
    assert ER.env_jit(env, ("nav_cycle", cfg), None)._cache_size() == 1


def test_chunked_association_navigates_the_same():
    # The replanning scene in a graph of 8 slots, 4 used: in chunks of 2 slots init_nav and
    # nav_cycle skip {4, 5} and {6, 7}; vertices, paths and trajectories must not change.
    env = ToyEnv(1)
    agent = am.split_model(OracleModel(MCFG))
    nodes = [[0.0, 0.0, 0.0], [3.0, 0.0, 0.0], [6.0, 0.0, 0.0], [1.1, 0.0, 0.0]]
    graph = _graph(env, nodes, {(0, 1): 12.0, (1, 2): 12.0, (3, 1): 8.0}, capacity=8)
    start, goal = np.zeros((1, 3), np.float32), np.array([[6.5, 0.0, 0.0]], np.float32)
    runs = []
    for c in (0, 2):
        cfg = dataclasses.replace(CFG, capacity=8, nav_time_limit_s=4.0, association_chunk=c)
        seen = []
        log = lambda c, s, out, seen=seen: seen.append(
            (int(out["vertex"][0]), np.asarray(s.path[0]).tolist(), int(s.pos[0]))
        )
        nav = N.run_navigation(env, agent, graph, cfg, jax.random.key(0), start, goal, log=log)
        runs.append((nav, seen))
    (full, seen_full), (chunked, seen_chunked) = runs
    assert seen_chunked == seen_full and len(seen_full) == 4
    assert int(chunked.state.v_goal[0]) == int(full.state.v_goal[0]) == 2
    np.testing.assert_allclose(chunked.trajectories[0], full.trajectories[0], atol=1e-5)
    np.testing.assert_array_equal(chunked.steps, full.steps)


class PhotoOracle(OracleModel):
    """OracleModel whose distance also counts the turn to the goal PHOTO's heading (z[:, 2]):
    like a learned goal model, it recognises the goal only when the view matches, so a robot
    at the goal's position facing another way is told it is far (range + heading error)."""

    def encode(self, obs, goal):
        mean, log_std = super().encode(obs, goal)
        return mean.at[:, 2].set(decode_pose(goal)[:, 2] / 10.0), log_std

    def decode_features(self, z, features):
        mean, log_std = super().decode_features(z, features)
        err = jnp.mod(z[:, 2] * 10.0 - features[:, 2] + math.pi, 2 * math.pi) - math.pi
        extra = jnp.abs(err) / (self.w_max * self.dt)
        return mean.at[:, 2].add(extra / self.cfg.distance_scale), log_std


def test_final_spin_finds_the_goal_photos_heading():
    # The goal photo was taken at the origin facing -y. The robot starts 0.3 m behind it,
    # facing it (+y); the goal's vertex is the start node, so the plan is used up at once.
    # Without the final turn it drives the 0.3 m to the goal position and stays there, facing
    # the opposite way to the photo (half a turn: 12.6 steps, d bar > delta1) until the time
    # limit. With it, it first turns in place (left: +y, -x, -y) and stops once range +
    # heading error < delta1 = 4 steps (0.3 m = 1.2 steps, so within 0.7 rad of -y: about
    # pi - 0.7 rad = 10 steps at 1 rad/s).
    env = ToyEnv(1)
    agent = am.split_model(PhotoOracle(MCFG))
    start = np.array([[0.0, -0.3, math.pi / 2]], np.float32)
    goal = np.array([[0.0, 0.0, -math.pi / 2]], np.float32)
    graph = _graph(env, start, {})
    cfg = dataclasses.replace(CFG, nav_time_limit_s=8.0, horizon_s=4.0)
    runs = {}
    for spin in (False, True):
        c = dataclasses.replace(cfg, final_spin=spin)
        runs[spin] = N.run_navigation(env, agent, graph, c, jax.random.key(0), start, goal)
    plain, spun = runs[False], runs[True]
    assert not plain.stopped[0] and plain.steps[0] == 32
    assert np.hypot(*plain.trajectories[0][-1, :2]) < 0.1  # at the goal, facing the wrong way
    assert spun.stopped[0] and 8 <= spun.steps[0] <= 12
    end = spun.trajectories[0][-1]
    assert np.hypot(end[0], end[1] + 0.3) < 0.02  # turned in place
    assert abs(np.mod(end[2] + math.pi / 2 + math.pi, 2 * math.pi) - math.pi) < 0.75


def test_driven_edges_plan_the_explored_route():
    # Nodes on the x axis at 0, 3 and 6 m; exploration drove 0 -> 1 -> 2 (driven edges of 12
    # steps each) and predicted 0 -> 2 at 15 steps. Over all edges the plan is the one hop
    # [0, 2]; over driven edges only it retraces the route [0, 1, 2].
    env = ToyEnv(1)
    agent = am.split_model(OracleModel(MCFG))
    graph = _graph(env, [[0.0, 0.0, 0.0], [3.0, 0.0, 0.0], [6.0, 0.0, 0.0]], {(0, 2): 15.0})
    for a, b in ((0, 1), (1, 2)):
        graph = jax.vmap(lambda g, a=a, b=b: G.set_edge(g, a, b, 12.0, driven=True))(graph)
    start, goal = np.zeros((1, 3), np.float32), np.array([[6.5, 0.0, 0.0]], np.float32)
    plans = {}
    for edges in ("all", "driven"):
        seen = []
        log = lambda c, s, out, seen=seen: seen.append(
            np.asarray(s.path[0, : int(s.path_len[0])]).tolist()
        )
        cfg = dataclasses.replace(CFG, nav_time_limit_s=CFG.horizon_s, nav_edges=edges)
        N.run_navigation(env, agent, graph, cfg, jax.random.key(0), start, goal, log=log)
        plans[edges] = seen[0]
    assert plans == {"all": [0, 2], "driven": [0, 1, 2]}


def test_a_plan_longer_than_the_path_buffer_is_replanned_not_cut():
    # A chain of 6 nodes 1.5 m apart on the x axis, edges only between neighbours, the goal's
    # node the last: its plan has 6 nodes and the buffer holds 3 (path_max_len). The stored
    # prefix is flagged cut, the robot drives to its last node (never to the goal image while
    # the goal's node is not in the buffer) and replans from there until the plan fits.
    env = ToyEnv(1)
    agent = am.split_model(OracleModel(MCFG))
    nodes = [[-5.0 + 1.5 * i, 0.0, 0.0] for i in range(6)]  # x = -5 ... 2.5 in the 12 m box
    graph = _graph(env, nodes, {(i, i + 1): 6.0 for i in range(5)}, capacity=6)
    cfg = dataclasses.replace(CFG, capacity=6, path_max_len=3, nav_time_limit_s=12.0)
    seen = []

    def log(c, s, out):
        path = np.asarray(s.path[0, : int(s.path_len[0])]).tolist()
        seen.append((int(out["vertex"][0]), path, bool(s.path_cut[0])))

    start = np.array([[-5.0, 0.0, 0.0]], np.float32)
    goal = np.array([[3.0, 0.0, 0.0]], np.float32)
    nav = N.run_navigation(env, agent, graph, cfg, jax.random.key(0), start, goal, log=log)
    assert seen[0] == (0, [0, 1, 2], True)
    plans = [p for _, p, _ in seen]
    # Every stored plan is a piece of the chain towards node 5, and the last one reaches it.
    for p in plans:
        assert p == list(range(p[0], p[0] + len(p)))
    assert any(p[-1] == 5 and not cut for _, p, cut in seen)
    assert bool(nav.stopped[0])  # reached the goal image at the end of the chain
    assert abs(nav.trajectories[0][-1, 0] - 3.0) < 1.0


def test_a_vertex_further_along_the_path_is_skipped_ahead_to():
    # Alg. 2: AssociateToVertex(o_t) lies on the rest of the path -> skip ahead to it, no
    # replan. Nodes on the x axis at 0, 1.5, 3 and 6 m (a chain, the goal's node the last);
    # the stored path is [0, 1, 2, 3] at pos 0, but the robot stands on node 2 (x = 3, facing
    # +x). OracleModel's d(o_t -> node) is range / (v_max dt): 0 for node 2, so v = 2, which
    # is path[2]: pos jumps to 2 and the subgoal is node 3 at 6 m (12 steps > delta1 = 4, no
    # switch). CFG: H = horizon_s * control_hz = 4 steps of dt = 0.25 s at v_max = 1 m/s
    # straight ahead (heading error 0, range > 0.5 m: full speed), so it ends at x = 4.0.
    # Staying at pos 0 would make node 1 (x = 1.5, behind it) the subgoal: the oracle turns
    # in place (cos(err) <= 0 -> v = 0) and the robot does not get past x = 3.
    env = ToyEnv(1)
    agent = am.split_model(OracleModel(MCFG))
    nodes = [[0.0, 0.0, 0.0], [1.5, 0.0, 0.0], [3.0, 0.0, 0.0], [6.0, 0.0, 0.0]]
    graph = _graph(env, nodes, {(0, 1): 6.0, (1, 2): 6.0, (2, 3): 12.0})
    start = np.array([[3.0, 0.0, 0.0]], np.float32)
    goal_pose = np.array([[6.5, 0.0, 0.0]], np.float32)  # d(node 3 -> goal) = 2: v_goal = 3
    state = env.reset(jax.random.key(0), start)
    init = jax.jit(lambda a, gr, es, o, gl, ps, k: N.init_nav(CFG, a, gr, es, o, gl, ps, k))
    obs, goal = env.observe(state), env.render(goal_pose)
    s = init(agent, graph, state, obs, goal, state.pose, jax.random.key(1))  # jit: one compile
    assert int(s.v_goal[0]) == 3
    s = s.replace(
        path=jnp.array([[0, 1, 2, 3]], jnp.int32),
        path_len=jnp.array([4], jnp.int32),
        pos=jnp.zeros((1,), jnp.int32),
    )
    p = CFG.params()
    assert CFG.horizon == 4 and CFG.dt == 0.25 and float(p.max_linear) == 1.0
    s, out = jax.jit(lambda a, p, s: N.nav_cycle(env, CFG, a, p, s))(agent, p, s)
    assert not bool(out["replanned"][0]) and int(out["vertex"][0]) == 2
    assert int(s.pos[0]) == 2
    np.testing.assert_array_equal(np.asarray(s.path[0]), [0, 1, 2, 3])  # the path is kept
    assert not bool(s.done[0])
    poses = np.asarray(out["poses"][0])
    np.testing.assert_allclose(poses[:, 0], [3.25, 3.5, 3.75, 4.0], atol=1e-4)
    np.testing.assert_allclose(poses[-1, 1:], [0.0, 0.0], atol=1e-4)  # straight on, no turn
