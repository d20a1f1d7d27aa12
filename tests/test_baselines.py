"""Baselines and ablations through the shared harness, on the toy stand-in env with the oracle
model (tests/toy_world.py: it reads poses from the images, so the right behaviour is known).

The toy env gains planar depth (info["depth"], depth_bearings) for the ANS baseline.
"""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from toy_world import OracleModel, ToyEnv

from recon_jax import agent_model as am
from recon_jax import explore as E
from recon_jax import explore_run as ER
from recon_jax import graph as G
from recon_jax import navigate as N
from recon_jax.baselines import METHODS, RESULT_KEYS, ans, fit_joint_prior, ppo
from recon_jax.config import ModelConfig

# blocks=4 (2026-12-25): a third of the 13-block model's compile time, the same layer types.
# Figures this file's comments quote as measured before that date came from the 13-block
# model; its assertions were rerun with 4 blocks and pass.
MCFG = ModelConfig(image_width=64, image_height=48, width=0.25, blocks=4)
CFG = E.ExploreConfig(
    capacity=8, horizon_s=1.0, time_limit_s=4.0, nav_time_limit_s=3.0, buffer_segments=8,
    path_max_len=8, finetune=False,
)  # fmt: skip
FOV = math.pi / 2


class DepthToyEnv(ToyEnv):
    """ToyEnv plus planar depth of its column raycaster (walls only)."""

    def depth_bearings(self):
        w = self.hw[1]
        b = FOV * (0.5 - (np.arange(w) + 0.5) / w)
        return b.astype(np.float32), np.cos(b).astype(np.float32)

    def _depth(self, pose):
        b = jnp.asarray(self.depth_bearings()[0])
        ang = pose[:, 2:3] + b
        dx, dy = jnp.cos(ang), jnp.sin(ang)
        x, y, h = pose[:, 0:1], pose[:, 1:2], self.half
        tx = jnp.where(dx > 0, (h - x) / jnp.maximum(dx, 1e-9), (-h - x) / jnp.minimum(dx, -1e-9))
        ty = jnp.where(dy > 0, (h - y) / jnp.maximum(dy, 1e-9), (-h - y) / jnp.minimum(dy, -1e-9))
        t = jnp.minimum(tx, ty) * jnp.cos(b)
        return jnp.broadcast_to(t[:, None, :], (pose.shape[0], self.hw[0], self.hw[1]))

    def step(self, state, action):
        state, obs, info = super().step(state, action)
        return state, obs, {**info, "depth": self._depth(state.pose)}


STARTS = np.array([[0.0, 0.0, 0.0], [1.0, 1.0, math.pi / 2]], np.float32)
GOALS = np.array([[3.0, 0.0, 0.0], [1.0, 4.0, math.pi / 2]], np.float32)  # 3 m straight ahead


@pytest.fixture(scope="module")
def setup():
    env = DepthToyEnv(2)
    agents = {
        True: am.split_model(OracleModel(MCFG)),
        False: am.split_model(OracleModel(dataclasses.replace(MCFG, bottleneck=False))),
    }
    return env, agents, [env.occupancy()] * 2


@pytest.fixture(scope="module")
def all_results(setup):
    env, agents, maps = setup
    out = {}
    rng = np.random.default_rng(1)
    cal = [np.asarray(env.render(jnp.asarray(rng.uniform(-4, 4, (16, 3)), jnp.float32)))
           for _ in range(2)]  # fmt: skip
    log, progress = [], []
    for name, m in METHODS.items():
        opts = {
            "progress": lambda phase, c, s, out, name=name: progress.append((name, phase, c)),
            "ans": ans.ANSConfig(resolution=0.5, max_range=6.0),
            "ppo": ppo.PPOConfig(rollout_steps=4, epochs=2, minibatches=2, hidden=16),
            "calibration": cal,
            "log": log,
        }
        out[name] = m.run(env, agents[m.bottleneck], CFG, jax.random.key(0), STARTS, GOALS, maps,
                          options=opts)  # fmt: skip
    out["_ppo_log"], out["_progress"] = log, progress
    return out


def test_every_method_yields_the_same_sane_result_dicts(setup, all_results):
    env, agents, maps = setup
    ref, _, _ = N.run_episodes(env, agents[True], CFG, jax.random.key(0), STARTS, GOALS, maps)
    assert set(ref[0]) | {"method"} == set(RESULT_KEYS)
    limit_ex = CFG.max_cycles * CFG.horizon * CFG.dt
    # PPO trained (both RL methods log one update per rollout) with finite losses and rewards.
    log = all_results.pop("_ppo_log")
    assert len(log) >= 2 and all(np.isfinite([e["loss"], e["reward"]]).all() for e in log)
    # Every method reports each cycle of both phases to options["progress"]: ANS replans and
    # PPO rolls out every 4 control steps here, one cycle of H = 4 (common.step_progress).
    assert CFG.horizon == 4
    progress = all_results.pop("_progress")
    for name in METHODS:
        for phase, cycles in (("explore", CFG.max_cycles), ("navigate", CFG.nav_max_cycles)):
            seen = [c for n, ph, c in progress if n == name and ph == phase]
            assert seen and seen == list(range(1, len(seen) + 1)) and len(seen) <= cycles
    for name, results in all_results.items():
        assert len(results) == 2
        for r in results:
            assert set(r) == set(RESULT_KEYS) and r["method"] == name
            assert 0 <= r["exploration_time_s"] <= limit_ex + 1e-6
            assert 0 <= r["navigation_time_s"] <= CFG.nav_time_limit_s + CFG.horizon_s
            assert 0.0 <= r["sct"] <= 1.0 and 0.0 <= r["explore_sct"] <= 1.0
            assert r["t_star_s"] == pytest.approx(1.5, abs=0.11)
            # One recorded pose per control step driven, starting at the start pose.
            assert len(r["trajectory"]) == 1 + round(r["exploration_time_s"] / CFG.dt)
            np.testing.assert_allclose(r["trajectory"][0], STARTS[r["world"]], atol=1e-6)
            assert np.isfinite(r["trajectory"]).all() and np.isfinite(r["nav_trajectory"]).all()
            final = r["nav_trajectory"][-1]
            inside = np.hypot(*(final[:2] - GOALS[r["world"], :2])) < 1.5
            stopped = r["navigation_time_s"] < CFG.nav_max_cycles * CFG.horizon * CFG.dt
            assert r["success"] == (inside and stopped)  # a stop inside the radius
            # It drove: more than the 1 m disc around a robot that stayed at its start.
            assert r["area_covered_m2"] > 1.2 * np.pi


def test_goal_directed_methods_reach_a_goal_in_view(all_results):
    # With the oracle the goal is feasible from the start: every method that rolls out the goal
    # latent drives straight there (2 m, then stops 1 m short), exactly like RECON.
    recon = all_results["recon"]
    for name in ("recon", "ecr", "ving", "reactive", "vanilla_sampling", "infobot"):
        for r, r0 in zip(all_results[name], recon, strict=True):
            assert r["success"] and r["explore_success"], name
            # InfoBot samples its (PPO) actions around the IB policy: allow it a little longer.
            tol = 1.01 if name == "infobot" else 0.51
            assert r["exploration_time_s"] == pytest.approx(r0["exploration_time_s"], abs=tol)
    assert all(r["graph_nodes"] == 0 and r["graph"] is None for r in all_results["reactive"])
    assert all(G.check_graph(r["graph"]) == [] for r in all_results["ving"])


def test_exploration_hooks_change_behaviour(setup):
    env, agents, _ = setup
    # eps = 1: never feasible -> always "explore at frontier" (reactive: from where it is).
    cfg = dataclasses.replace(CFG, eps=1.0, use_graph=False, capacity=1)
    runs = {}
    for strat in ("recon", "random_actions"):
        c = dataclasses.replace(cfg, subgoal_strategy=strat)
        runs[strat] = ER.run_exploration(env, agents[True], c, jax.random.key(3), STARTS, STARTS)
    for r in runs.values():
        assert (np.asarray(r.state.graph.num_nodes) == 1).all()  # no memory
        assert not r.stopped.any() and (r.steps == cfg.max_cycles * cfg.horizon).all()
    # Random action sequences follow the collection random walk: forward, within the limits.
    acts = np.asarray(E._random_actions(jax.random.key(0), 64, 20, cfg.params()))
    assert acts.shape == (64, 20, 2) and (acts[..., 0] >= 0).all()
    assert (acts[..., 0] <= cfg.max_linear + 1e-6).all()
    assert (np.abs(acts[..., 1]) <= cfg.max_angular + 1e-6).all() and acts[..., 1].std() > 0.05
    t0, t1 = runs["recon"].trajectories[0], runs["random_actions"].trajectories[0]
    assert np.abs(t0 - t1).max() > 0.1


def test_random_neighbor_only_picks_neighbours():
    g = G.init_graph(6, (2, 2, 3))
    far = jnp.full((6,), jnp.inf)
    for _ in range(5):
        g, _ = G.add_node(g, jnp.zeros((2, 2, 3)), jnp.zeros(3), far, far, 20.0)
    for j, w in ((1, 3.0), (2, 10.0), (3, 30.0)):  # 3 is beyond delta2 = 15
        g = G.set_edge(g, 0, j, w)
    picks = {int(E._random_neighbor(g, 0, 15.0, jax.random.key(k))) for k in range(40)}
    assert picks == {1, 2}
    assert int(E._random_neighbor(g, 4, 15.0, jax.random.key(0))) == 4  # no neighbours: itself


def test_fit_joint_prior_matches_numpy(setup):
    _, agents, _ = setup
    env = DepthToyEnv(2)
    rng = np.random.default_rng(0)
    poses = rng.uniform(-4, 4, (10, 3)).astype(np.float32)
    imgs = np.asarray(env.render(jnp.asarray(poses)))
    mean, std = fit_joint_prior(agents[False], imgs[:5], imgs[5:])
    z = np.zeros((5, 64))
    z[:, :2] = poses[5:, :2] / 10.0  # the oracle's goal latent
    np.testing.assert_allclose(np.asarray(mean), z.mean(0), atol=2e-4)
    np.testing.assert_allclose(np.asarray(std), np.maximum(z.std(0), 1e-3), atol=2e-4)


def test_wavefront_and_depth_mapping():
    blocked = np.zeros((5, 7), bool)
    blocked[0:4, 3] = True  # a wall with a gap in the bottom row
    src = np.zeros((5, 7), bool)
    src[0, 0] = True
    f = np.asarray(ans.wavefront(jnp.asarray(blocked), jnp.asarray(src), 20))
    assert np.isinf(f[blocked]).all()
    # Around the wall: down 4 (diagonal steps), through the gap, up to (0, 6).
    assert f[4, 3] == pytest.approx(1 + 3 * math.sqrt(2))  # octile: 4 rows, 3 columns
    assert f[0, 4] > f[4, 3] and np.isfinite(f[0, 6])
    # A wall 3 m ahead (depth 3 on every column of a 90 deg pinhole-like camera).
    acfg = ans.ANSConfig(resolution=0.5, max_range=6.0, ray_stride=1)
    env = DepthToyEnv(1, half_size=3.0)
    b, c = env.depth_bearings()
    pose = jnp.array([0.0, 0.0, 0.0])
    depth = env._depth(pose[None])[0]
    grid = ans.integrate_depth(jnp.zeros((16, 16), jnp.int8), pose, depth, jnp.asarray(b),
                               jnp.asarray(c), jnp.array([-4.0, -4.0]), acfg)  # fmt: skip
    grid = np.asarray(grid)  # cell (row, col) spans y, x in -4 + 0.5 * [row, col + 1)
    assert grid[8, 14] == ans.OCC  # x = 3: the wall
    assert (grid[8, 8:14] == ans.FREE).all()  # in front of the robot, up to the wall
    assert (grid[:, :8] == ans.UNKNOWN).all()  # behind the robot: never seen
    assert (grid == ans.OCC).sum() >= 8  # the wall seen across the 90 deg field of view


def test_step_progress_counts_whole_cycles_up_to_the_limit():
    from recon_jax.baselines.common import step_progress

    seen = []
    opts = {"progress": lambda phase, c, s, out: seen.append((phase, c, s.done.tolist(), out))}
    report = step_progress(opts, "explore", CFG)  # H = 4 steps, 4 cycles in 4 s
    for steps in (3, 4, 10, 16, 20):  # 20: a last chunk past the limit reads as the limit
        report(steps, np.array([steps >= 10, False]))
    assert [c for _, c, _, _ in seen] == [0, 1, 2, 4, 4]
    assert seen[2] == ("explore", 2, [True, False], None)
    nav = step_progress(opts, "navigate", CFG)  # 3 s: 3 cycles
    nav(40, np.zeros(2, bool))
    assert seen[-1][:2] == ("navigate", CFG.nav_max_cycles) and CFG.nav_max_cycles == 3
    step_progress({}, "explore", CFG)(4, np.zeros(2, bool))  # no log: nothing to call


def test_ppo_update_learns_to_drive_at_the_goal():
    # A one-dimensional task without a simulator: each world is d steps of distance away, the
    # linear command moves it 0.25 a_v closer (clipped to +-1, as the limits do), and the
    # reward is the progress term alone. PPO (GAE, clipped ratio, Adam) must learn to push a_v
    # up from the initial ~0; a_w earns nothing either way.
    pcfg = ppo.PPOConfig(rollout_steps=8, hidden=16, learning_rate=3e-3, bonus_coef=0.0,
                         ent_coef=0.0)  # fmt: skip
    n = 32
    ps = ppo.init_ppo(jax.random.key(0), 3, 3, pcfg, residual=False)
    update = jax.jit(ppo.make_update(pcfg))

    @jax.jit
    def rollout(ps, key):
        def features(d):
            return jnp.stack([d / 10.0, jnp.ones_like(d), jnp.zeros_like(d)], -1)

        def step(d, k):
            x = features(d)
            mean = ppo._mlp(ps.params["pi"], x)
            std = jnp.exp(ps.params["log_std"])
            a = mean + std * jax.random.normal(k, mean.shape)
            logp = jnp.sum(-0.5 * ((a - mean) / std) ** 2 - jnp.log(std), -1)
            out = {
                "x": x, "feats": x, "base": jnp.zeros_like(a), "a": a, "logp": logp,
                "v": ppo._mlp(ps.params["v"], x)[:, 0], "d": d, "arrived": jnp.zeros(n, bool),
                "alive": jnp.ones(n, bool), "bonus": jnp.zeros(n),
                "collision": jnp.zeros(n, bool), "mean": mean,
            }  # fmt: skip
            return d - 0.25 * jnp.clip(a[:, 0], -1.0, 1.0), out

        d, traj = jax.lax.scan(step, jnp.full(n, 10.0), jax.random.split(key, pcfg.rollout_steps))
        last = {"v": ppo._mlp(ps.params["v"], features(d))[:, 0], "d": d,
                "arrived": jnp.zeros(n, bool), "bonus": jnp.zeros(n)}  # fmt: skip
        return traj, last

    mean_action, rewards = [], []
    for i in range(20):
        traj, last = rollout(ps, jax.random.key(100 + i))
        mean_action.append(np.asarray(traj.pop("mean")).mean(axis=(0, 1)))
        ps, metrics = update(ps, traj, last, jax.random.key(i))
        rewards.append(float(metrics["reward"]))
    print("a_v", [round(float(a[0]), 2) for a in mean_action[::4]], "reward", rewards[::4])
    first, late = mean_action[0], np.mean(mean_action[-3:], 0)
    assert abs(first[0]) < 0.1 and late[0] > 0.8
    assert abs(late[1]) < 0.5 * late[0]
    # Reward per step = 0.1 * 0.25 * clip(a_v): near 0 at first, near its 0.025 ceiling late.
    assert rewards[0] < 0.005 and np.mean(rewards[-3:]) > 0.02


def test_trajectories_end_where_a_stopped_robot_came_to_rest():
    # World 0 drives 2 steps of the first chunk, stops and coasts 0.1 m on; world 1 drives all
    # 6 steps. Like RECON's record_poses, world 0's trajectory ends at its rest pose.
    from recon_jax.baselines.common import trajectories_from

    x = np.arange(1, 7, dtype=np.float32)
    poses = np.zeros((2, 6, 3), np.float32)
    poses[:, :, 0] = x
    poses[0, 2:, 0] = 2.1  # coasting after the stop
    moving = np.ones((2, 6), bool)
    moving[0, 2:] = False
    starts = np.zeros((2, 3), np.float32)
    tr = trajectories_from(starts, [poses[:, :3], poses[:, 3:]], [moving[:, :3], moving[:, 3:]])
    np.testing.assert_allclose(tr[0][:, 0], [0.0, 1.0, 2.0, 2.1])  # start, 2 driven, rest
    np.testing.assert_allclose(tr[1][:, 0], [0.0, *x])
