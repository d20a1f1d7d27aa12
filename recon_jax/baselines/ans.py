"""Active Neural SLAM-style baseline: a metric occupancy map from depth, frontier exploration.

What it does (per world, batched and jitted, one `ans_cycle` = replan + `replan_every` steps):
- Mapping: the centre rows of the camera's planar depth (env info["depth"], EnvConfig(
  render_depth=True); range = depth / cos of the column's angle to the optical axis, columns'
  bearings from env.depth_bearings()) are ray-cast into a grid [G, G] of unknown / free /
  occupied cells, with the robot pose KNOWN (odometry = the sim's pose). ANS estimates its pose
  with a learned pose estimator; we give it odometry, which only helps it.
- Global policy: the nearest frontier (a known-free cell next to an unknown one) by geodesic
  distance on the map (ANS learns this choice with RL; the nearest frontier is the classical
  rule it is compared against in its paper). Local policy: a wavefront distance field to the
  target on the map with occupied cells inflated by the robot radius (unknown = traversable, as
  ANS's planner does), steered toward the lowest cell within `lookahead` cells.
- Goal detection (the paper's adaptation): RECON's distance model, the same belief test as
  RECON (feasible and d bar < delta1) stops the robot. The pose where it stopped is stored.
- Navigation: from the start with the explored map, planning to the stored goal cell (or, if the
  goal was never detected, exploring further); stops on the same detection test or on reaching
  the stored cell.
Not reproduced: the learned (RL) global policy, the neural mapper from RGB, the pose estimator.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from recon_jax import explore as E
from recon_jax import explore_run as ER
from recon_jax.baselines.common import (
    explore_limit_steps,
    nav_limit_steps,
    score_episodes,
    step_progress,
    trajectories_from,
)
from recon_jax.errors import UserError

UNKNOWN, FREE, OCC = 0, 1, 2
INF = jnp.inf


@dataclasses.dataclass(frozen=True)
class ANSConfig:
    resolution: float = 0.5  # m per map cell
    max_range: float = 8.0  # depth beyond this is "no hit"
    replan_every: int = 4  # control steps between global re-plans
    robot_radius: float = 0.35
    lookahead: int = 2  # cells
    ray_stride: int = 2  # use every k-th image column
    wave_iters: int = 0  # 0 -> 2 * G (enough to cross the map)


@struct.dataclass
class ANSState:
    """grid int8 [N, G, G] (row = y); goal_known bool [N]; goal_xy [N, 2]; done bool [N];
    steps int32 [N]; env, obs, goal (image), pose [N, 3]; key."""

    env: object
    obs: jax.Array
    goal: jax.Array
    pose: jax.Array
    grid: jax.Array
    goal_known: jax.Array
    goal_xy: jax.Array
    done: jax.Array
    steps: jax.Array
    key: jax.Array


def _cell(xy, origin, res, g):
    c = jnp.floor((xy - origin) / res).astype(jnp.int32)
    return jnp.clip(c, 0, g - 1)  # (col, row)


def integrate_depth(grid, pose, depth, bearings, cosines, origin, acfg: ANSConfig):
    """Ray-casts the centre rows of one world's depth [H, W] into grid [G, G] at pose [3]."""
    g = grid.shape[0]
    h = depth.shape[0]
    rows = depth[h // 2 - 1 : h // 2 + 1]
    planar = jnp.where(rows > 0, rows, INF).min(0)[:: acfg.ray_stride]
    rng = planar / cosines[:: acfg.ray_stride]
    ang = pose[2] + bearings[:: acfg.ray_stride]
    n_pts = int(math.ceil(acfg.max_range / (acfg.resolution / 2)))
    t = (jnp.arange(n_pts) + 0.5) * (acfg.resolution / 2)  # [K]
    dirs = jnp.stack([jnp.cos(ang), jnp.sin(ang)], -1)  # [R, 2]
    pts = pose[None, None, :2] + t[None, :, None] * dirs[:, None]  # [R, K, 2]
    free = t[None] < jnp.minimum(rng, acfg.max_range)[:, None] - acfg.resolution / 2
    c = jnp.floor((pts - origin) / acfg.resolution).astype(jnp.int32)
    inside = jnp.all((c >= 0) & (c < g), -1)
    idx = jnp.where((free & inside)[..., None], c, g)  # g -> dropped
    marks = jnp.zeros_like(grid).at[idx[..., 1], idx[..., 0]].set(1, mode="drop")
    grid = jnp.where((marks == 1) & (grid == UNKNOWN), FREE, grid)
    hit = pose[:2] + rng[:, None] * dirs
    hc = jnp.floor((hit - origin) / acfg.resolution).astype(jnp.int32)
    ok = (rng < acfg.max_range) & jnp.all((hc >= 0) & (hc < g), -1)
    hc = jnp.where(ok[:, None], hc, g)
    return grid.at[hc[:, 1], hc[:, 0]].set(OCC, mode="drop")


def _shift(a, dy, dx, fill):
    p = jnp.pad(a, 1, constant_values=fill)
    g0, g1 = a.shape
    return p[1 + dy : 1 + dy + g0, 1 + dx : 1 + dx + g1]


def wavefront(blocked, src_mask, iters: int):
    """Geodesic distance (cells, 8-connected) from src_mask over ~blocked: [G, G] float32."""
    f0 = jnp.where(src_mask, 0.0, INF)
    nbs = [(dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if (dy, dx) != (0, 0)]

    def body(_, f):
        best = f
        for dy, dx in nbs:
            best = jnp.minimum(best, _shift(f, dy, dx, INF) + math.hypot(dy, dx))
        return jnp.where(blocked, INF, best)

    return jax.lax.fori_loop(0, iters, body, jnp.where(blocked & ~src_mask, INF, f0))


def _blocked(grid, acfg):
    r = max(1, int(math.ceil(acfg.robot_radius / acfg.resolution)))
    occ = grid == OCC
    out = occ
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            out = out | _shift(occ, dy, dx, False)
    return out


def _plan_one(grid, pose, goal_known, goal_xy, origin, acfg, iters, key):
    """Target field [G, G]: to the goal cell if known, else to the nearest frontier."""
    g = grid.shape[0]
    blocked = _blocked(grid, acfg)
    here = _cell(pose[:2], origin, acfg.resolution, g)
    here_mask = jnp.zeros((g, g), bool).at[here[1], here[0]].set(True)
    unk = grid == UNKNOWN
    near_unk = unk
    for dy, dx in ((-1, 0), (1, 0), (0, -1), (0, 1)):
        near_unk = near_unk | _shift(unk, dy, dx, False)
    frontier = (grid == FREE) & near_unk & ~here_mask
    from_here = wavefront(blocked & ~here_mask, here_mask, iters)
    score = jnp.where(frontier, from_here, INF)
    # No reachable frontier: any unknown cell at random (keeps the robot moving).
    noise = jax.random.uniform(key, (g, g))
    fallback = jnp.argmax(jnp.where(unk, noise, -1.0).reshape(-1))
    flat = jnp.where(jnp.isfinite(score.min()), jnp.argmin(score.reshape(-1)), fallback)
    tgt = jnp.stack([flat % g, flat // g])
    tgt = jnp.where(goal_known, _cell(goal_xy, origin, acfg.resolution, g), tgt)
    tmask = jnp.zeros((g, g), bool).at[tgt[1], tgt[0]].set(True)
    return wavefront(blocked & ~tmask & ~here_mask, tmask, iters), tgt


def _steer(field, pose, origin, acfg, max_linear, max_angular):
    g = field.shape[0]
    here = _cell(pose[:2], origin, acfg.resolution, g)
    k = acfg.lookahead
    offs = jnp.array([(dx, dy) for dy in range(-k, k + 1) for dx in range(-k, k + 1)])
    cells = jnp.clip(here[None] + offs, 0, g - 1)
    vals = field[cells[:, 1], cells[:, 0]]
    best = cells[jnp.argmin(vals)]
    centre = origin + (best + 0.5) * acfg.resolution
    err = jnp.arctan2(centre[1] - pose[1], centre[0] - pose[0]) - pose[2]
    err = (err + jnp.pi) % (2 * jnp.pi) - jnp.pi
    v = max_linear * jnp.clip(jnp.cos(err), 0.0, 1.0)
    return jnp.stack([v, jnp.clip(2.0 * err, -max_angular, max_angular)])


def ans_cycle(env, acfg, bearings, cosines, origin, agent, p, s: ANSState, stop_at_goal_cell):
    m = agent.acting()
    g = s.grid.shape[1]
    iters = acfg.wave_iters or 2 * g
    key, k_plan, k_run = jax.random.split(s.key, 3)
    n = s.obs.shape[0]
    field, _ = jax.vmap(_plan_one, in_axes=(0, 0, 0, 0, None, None, None, 0))(
        s.grid, s.pose, s.goal_known, s.goal_xy, origin, acfg, iters, jax.random.split(k_plan, n)
    )
    ml = jnp.broadcast_to(p.max_linear, (n,))
    ma = jnp.broadcast_to(p.max_angular, (n,))

    def step(c, k):
        env_state, obs, pose, grid, alive, steps = c
        feats = m.obs_features(obs)
        _, _, _, arrived = E.goal_check(m, obs, s.goal, feats, k, p)
        if stop_at_goal_cell:
            gc = jax.vmap(lambda xy: _cell(xy, origin, acfg.resolution, g))(s.goal_xy)
            hc = jax.vmap(lambda xy: _cell(xy, origin, acfg.resolution, g))(pose[:, :2])
            arrived = arrived | (s.goal_known & jnp.all(jnp.abs(gc - hc) <= 1, -1))
        alive = alive & ~arrived
        act = jax.vmap(lambda f, ps, a, b: _steer(f, ps, origin, acfg, a, b))(field, pose, ml, ma)
        act = jnp.where(alive[:, None], act, 0.0)
        env_state, obs, info = env.step(env_state, act)
        pose = jnp.where(alive[:, None], info["pose"].astype(jnp.float32), pose)
        grid = jax.vmap(integrate_depth, in_axes=(0, 0, 0, None, None, None, None))(
            grid, pose, info["depth"], bearings, cosines, origin, acfg
        )
        return (env_state, obs, pose, grid, alive, steps + alive.astype(jnp.int32)), (pose, alive)

    init = (s.env, s.obs, s.pose, s.grid, ~s.done, s.steps)
    (env_state, obs, pose, grid, alive, steps), (poses, moving) = jax.lax.scan(
        step, init, jax.random.split(k_run, acfg.replan_every)
    )
    newly = s.done != ~alive
    goal_known = s.goal_known | (~alive & ~s.done)
    goal_xy = jnp.where((newly & ~s.goal_known)[:, None], pose[:, :2], s.goal_xy)
    new = s.replace(env=env_state, obs=obs, pose=pose, grid=grid, goal_known=goal_known,
                    goal_xy=goal_xy, done=~alive, steps=steps, key=key)  # fmt: skip
    return new, (jnp.moveaxis(poses, 0, 1), jnp.moveaxis(moving, 0, 1))


def _bearings(env):
    if not hasattr(env, "depth_bearings"):
        raise UserError("ans: the env exposes no depth (needs depth_bearings and info['depth'])")
    b, c = env.depth_bearings()
    return jnp.asarray(b, jnp.float32), jnp.asarray(c, jnp.float32)


def _phase(env, acfg, agent, p, key, starts, goals, s0, origin, limit, nav, report):
    bearings, cosines = _bearings(env)
    origin_t = tuple(float(v) for v in np.asarray(origin))
    cyc = ER.env_jit(
        env,
        ("ans_cycle", acfg, origin_t, nav),
        lambda: jax.jit(
            lambda a, p, s: ans_cycle(env, acfg, bearings, cosines, origin, a, p, s, nav)
        ),
    )
    k_reset, key = jax.random.split(key)
    env_state, obs, goal = ER.start_episode(env, k_reset, starts, goals)
    n = len(starts)
    s = s0.replace(env=env_state, obs=obs, goal=goal, pose=jnp.asarray(starts, jnp.float32),
                   done=jnp.zeros(n, bool), steps=jnp.zeros(n, jnp.int32), key=key)  # fmt: skip
    poses, moving = [], []
    for i in range(math.ceil(limit / acfg.replan_every)):
        s, (ps, mv) = cyc(agent, p, s)
        poses.append(ps)
        moving.append(mv)
        report((i + 1) * acfg.replan_every, s.done)
        if bool(jnp.all(s.done)):
            break
    return s, trajectories_from(starts, poses, moving), np.minimum(np.asarray(s.steps), limit)


def run_ans(env, agent, cfg, key, starts, goals, maps, *, params=None, options=None):
    options = options or {}
    acfg = options.get("ans", ANSConfig())
    p = cfg.params() if params is None else params
    occ, origin, res = maps[0]
    extent = float(np.asarray(occ).shape[0]) * float(res)
    g = int(math.ceil(extent / acfg.resolution))
    origin = jnp.asarray(origin, jnp.float32)
    n = len(starts)
    none = dict.fromkeys(("env", "obs", "goal", "pose", "done", "steps", "key"))
    s0 = ANSState(grid=jnp.zeros((n, g, g), jnp.int8), goal_known=jnp.zeros(n, bool),
                  goal_xy=jnp.zeros((n, 2), jnp.float32), **none)  # fmt: skip
    k_ex, k_nav = jax.random.split(key)
    ex, ex_traj, ex_steps = _phase(
        env, acfg, agent, p, k_ex, starts, goals, s0, origin, explore_limit_steps(cfg), False,
        step_progress(options, "explore", cfg),
    )  # fmt: skip
    _, nav_traj, nav_steps = _phase(
        env, acfg, agent, p, k_nav, starts, goals, ex, origin, nav_limit_steps(cfg), True,
        step_progress(options, "navigate", cfg),
    )  # fmt: skip
    if "maps_out" in options:
        options["maps_out"].append(np.asarray(ex.grid))
    return score_episodes(
        cfg, "ans", starts, goals, maps, ex_traj, ex_steps, nav_traj, nav_steps,
        worlds=options.get("worlds"), families=options.get("families"),
    )  # fmt: skip
