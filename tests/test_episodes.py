"""RECON's loop on the REAL simulator (MJX-Warp env on CPU), plus the episode helpers.

The loop test uses the hand-built oracle of tests/toy_world.py on real frames that carry the
ground-truth pose in row 0 (PoseStampedEnv): in open ground with the goal 3 m ahead (world 0)
or 3 m to the left (world 1), Alg. 1 must drive there and stop, Alg. 2 must reach it again.
"""

import math

import jax
import numpy as np
import pytest
from toy_world import OracleModel, PoseStampedEnv

from recon_jax import agent_model as am
from recon_jax import episodes, viz
from recon_jax import explore_run as ER
from recon_jax import graph as G
from recon_jax import navigate as N
from recon_jax.config import ModelConfig
from recon_jax.errors import UserError
from recon_jax.sim import conditions, scenes
from recon_jax.sim.env import BatchedEnv, EnvConfig

MCFG = ModelConfig(image_width=64, image_height=48, width=0.25, blocks=4)


def _open_ground():
    """Two obstacle-free worlds; starts at the origin facing +x; goals 3 m ahead / 3 m left."""
    w = scenes.generate_worlds(2, family="farmland", seed=0, size_m=30.0, goal_distance_m=3.0)
    start = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]], np.float32)
    goal = np.array([[3.0, 0.0, 0.0], [0.0, 3.0, math.pi / 2]], np.float32)
    return w.replace(active=np.zeros_like(w.active), start=start, goal=goal)


@pytest.fixture(scope="module", autouse=True)
def fast_compiles():
    """~30% less XLA:CPU compile time (measured); restored for the other test modules."""
    old = jax.config.read("jax_disable_most_optimizations")
    jax.config.update("jax_disable_most_optimizations", True)
    yield
    jax.config.update("jax_disable_most_optimizations", old)


@pytest.fixture(scope="module")
def open_ground_run():
    worlds = _open_ground()
    env = BatchedEnv(EnvConfig(num_worlds=2, image_width=64, image_height=48), worlds)
    # Speed limits and control rate from the env (1.5 m/s, 2 rad/s, 4 Hz). delta1 = 2 steps
    # = 0.75 m at full speed: the oracle stops well inside the 1.5 m success radius.
    cfg = N.E.ExploreConfig.from_env(
        env.cfg, capacity=8, horizon_s=1.0, time_limit_s=6.0, nav_time_limit_s=6.0,
        buffer_segments=4, path_max_len=8, finetune=False, delta1=2.0,
    )  # fmt: skip
    oracle = OracleModel(MCFG, v_max=cfg.max_linear, dt=cfg.dt, w_max=cfg.max_angular)
    occ, origin, res = scenes.occupancy_grid(worlds, 0.25)
    maps = [(occ[i], origin, res) for i in range(2)]
    stamped = PoseStampedEnv(env)
    out = N.run_episodes(
        stamped, am.split_model(oracle), cfg, jax.random.key(0), worlds.start, worlds.goal, maps
    )
    return cfg, worlds, maps, out, stamped


def test_oracle_reaches_goal_in_open_ground_on_real_env(open_ground_run):
    cfg, worlds, _, (results, ex, nav), _ = open_ground_run
    assert cfg.max_linear == 1.5 and cfg.max_angular == 2.0 and cfg.horizon == 4
    # T* to the 1.5 m success region: 1.5 m at 1.5 m/s = 1 s straight ahead; the left goal
    # needs a quarter turn at 2 rad/s (0.79 s), partly driven through (the planner turns as it
    # drives): between the straight line and turning first. Lattice resolution 0.25 m.
    assert results[0]["t_star_s"] == pytest.approx(1.0, abs=0.2)
    assert 1.0 < results[1]["t_star_s"] < 1.0 + math.pi / 4
    for r in results:
        assert r["success"] and r["explore_success"] and r["believed_at_goal"]
        final = r["trajectory"][-1]
        d_goal = np.hypot(*(final[:2] - worlds.goal[r["world"], :2]))
        assert d_goal < 0.8  # stopped on belief d < delta1 (0.75 m) one step late at most
        # 2.25 m of driving at 1.5 m/s (+ spin-up, + the turn in world 1), a few cycles.
        assert 1.5 <= r["exploration_time_s"] <= 3.5
        assert r["navigation_time_s"] <= r["exploration_time_s"] + 0.5
        assert 0.3 < r["sct"] <= 1.0 and not r["overflow"] and r["graph_nodes"] >= 2
        assert G.check_graph(r["graph"]) == []
    # Straight ahead: the trajectory stays on the start-goal line (real physics, no drift).
    tr = results[0]["trajectory"]
    assert np.abs(tr[:, 1]).max() < 0.02 and np.abs(tr[:, 2]).max() < 0.02
    # The left goal: turn first, then drive; the final heading points at the goal (+y).
    assert abs(results[1]["trajectory"][-1, 2] - math.pi / 2) < 0.3
    assert ex.stopped.all() and nav.stopped.all()


def test_graph_nodes_record_the_route(open_ground_run):
    _, worlds, _, (results, _, _), _ = open_ground_run
    g = results[0]["graph"]
    nodes, segs = viz.graph_segments(g)
    assert len(nodes) == results[0]["graph_nodes"]
    # Node 0 is the start; every later node lies on the driven route (at a recorded pose).
    np.testing.assert_allclose(nodes[0], worlds.start[0, :2], atol=1e-6)
    tr = results[0]["trajectory"][:, :2]
    for p in nodes[1:]:
        assert np.min(np.hypot(*(tr - p).T)) < 1e-5
    assert len(segs) >= len(nodes) - 1  # at least the temporal edges chain the nodes
    # Those temporal edges are the driven ones: each cycle that added a node drove to it, so
    # every node but the start has a driven edge into it, from a node inserted before it.
    d = np.asarray(g.driven)
    n = len(nodes)
    assert all(d[:j, j].any() for j in range(1, n)) and not d[n:].any() and not d[:, n:].any()
    assert len(viz.driven_segments(g)) >= n - 1


def test_navigation_in_changed_worlds_is_the_same_run(open_ground_run):
    # nonstationary.py drives Alg. 2 in changed worlds with run_navigation(fields=...). Given
    # the unchanged worlds' fields it must be the very run without them; under a lighting
    # change the robot sees other frames, but the goal photos stay the ones taken before.
    cfg, worlds, _, (_, ex, _), env = open_ground_run
    key = jax.random.key(7)
    same = env.env.world_fields(worlds)
    runs = [
        N.run_navigation(
            env, ex.agent, ex.state.graph, cfg, key, worlds.start, worlds.goal, fields=f
        )  # fmt: skip
        for f in (None, same)
    ]
    for a, b in zip(runs[0].trajectories, runs[1].trajectories, strict=True):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(runs[0].steps, runs[1].steps)
    assert runs[0].stopped.all()
    dark = env.env.world_fields(conditions.apply_condition(worlds, "twilight"))
    _, obs, goal = ER.start_episode(env, key, worlds.start, worlds.goal)
    _, obs_dark, goal_dark = ER.start_episode(env, key, worlds.start, worlds.goal, dark)
    np.testing.assert_array_equal(goal_dark, goal)
    rows = slice(1, None)  # row 0 carries the pose code, the same under any light
    assert np.abs(np.asarray(obs_dark, float) - np.asarray(obs, float))[:, rows].mean() > 10


def test_t_star_window_equals_full_map_in_open_ground(open_ground_run):
    cfg, worlds, maps, (results, _, _), _ = open_ground_run
    for i in range(2):
        full = N.world_t_star(cfg, maps[i], worlds.start[i], worlds.goal[i])
        win = episodes.t_star_windowed(cfg, maps[i], worlds.start[i], worlds.goal[i], 2.0)
        assert win == pytest.approx(full) and results[i]["t_star_s"] == pytest.approx(full)


def test_t_star_window_falls_back_to_the_full_map():
    # A wall across the window with a gap only outside it: the window has no path.
    occ = np.zeros((80, 80), bool)  # 20 m x 20 m at 0.25 m, origin (-10, -10)
    occ[:, 40] = True
    occ[2:4, 40] = False  # gap near y = -9.4
    cfg = N.E.ExploreConfig(max_linear=1.0, max_angular=1.0)
    start, goal = np.array([-3.0, 5.0, 0.0]), np.array([3.0, 5.0, 0.0])
    m = (occ, (-10.0, -10.0), 0.25)
    t = episodes.t_star_windowed(cfg, m, start, goal, margin_m=2.0)
    assert math.isfinite(t) and t == pytest.approx(N.world_t_star(cfg, m, start, goal))
    assert t > (2 * math.hypot(3.0, 14.4) - 3.0) / 1.0  # had to detour through the gap


def test_t_star_window_is_exact_past_its_bound(monkeypatch):
    # A wall across the window whose only gap is in the window's first row (y in [3, 3.25)):
    # the window's path detours to its edge and is slower than a path that leaves the window
    # could be (2 * hypot(3, 2) - 1.5 = 5.7 m at 1 m/s into the 1.5 m success disk), so a
    # second, wider window is planned; it holds every faster path, and its T* is the map's.
    occ = np.zeros((80, 80), bool)  # 20 m x 20 m at 0.25 m, origin (-10, -10)
    occ[:, 40] = True
    occ[52, 40] = False  # the window spans rows 52 ... (y >= 3.0 with margin 2 around y = 5)
    occ[20, 40] = False  # a second gap outside the first window (y = -5): not faster
    cfg = N.E.ExploreConfig(max_linear=1.0, max_angular=1.0)
    m = (occ, (-10.0, -10.0), 0.25)
    start, goal = np.array([-3.0, 5.0, 0.0]), np.array([3.0, 5.0, 0.0])
    planned, plan = [], N.world_t_star

    def counted(cfg, occ_map, *a, **k):  # the shape of every map planned on
        planned.append(np.asarray(occ_map[0]).shape)
        return plan(cfg, occ_map, *a, **k)

    monkeypatch.setattr(N, "world_t_star", counted)
    t = episodes.t_star_windowed(cfg, m, start, goal, margin_m=2.0)
    assert t == pytest.approx(plan(cfg, m, start, goal)) and t > 2 * math.hypot(3, 2) - 1.5
    assert len(planned) == 2 and (80, 80) not in planned  # two windows, never the whole map
    assert planned[1][0] > planned[0][0]
    planned.clear()
    occ[52:60, 40] = False  # a wide gap inside the window: its plan is within the bound
    t = episodes.t_star_windowed(cfg, m, start, goal, margin_m=2.0)
    assert len(planned) == 1 and t <= 2 * math.hypot(3.0, 2.0) - 1.5
    assert t == pytest.approx(plan(cfg, m, start, goal))


def test_json_ready_splits_scalars_and_arrays():
    r = {"world": np.int64(3), "success": np.bool_(True), "sct": np.float32(0.5),
         "t_star_s": math.inf, "family": "farmland", "trajectory": np.zeros((2, 3))}  # fmt: skip
    scalars, arrays = episodes.json_ready(r)
    assert scalars == {"world": 3, "success": True, "sct": 0.5, "t_star_s": None,
                       "family": "farmland"}  # fmt: skip
    assert type(scalars["world"]) is int and type(scalars["success"]) is bool
    assert list(arrays) == ["trajectory"]


def test_episode_spec_rejects_bad_values():
    for spec, msg in [
        (episodes.EpisodeSpec(0), "--worlds"),
        (episodes.EpisodeSpec(1, goal_distance_m=-2.0), "--goal-distance"),
        (episodes.EpisodeSpec(1, goal_distance_m=500.0), "--goal-distance"),
        # 80 m needs (80 + 8) / 0.8 = 110 m: the message names the map that would fit
        (episodes.EpisodeSpec(1, goal_distance_m=80.0, size_m=100.0), "--size-m 110 or more"),
        (episodes.EpisodeSpec(1, seed=-1), "--seed"),
    ]:
        with pytest.raises(UserError, match=msg):
            spec.validate()
