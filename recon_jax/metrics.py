"""Episode metrics: success, exploration / navigation time, SCT and area covered (host side).

Definitions (paper Sec. 5 and reference/recon-family.md section 4):
- Times are simulated seconds: steps * control period. Exploration time runs until the agent
  believes it is at the goal (or the time limit); navigation time likewise for Alg. 2.
- Success is judged from ground truth, never from the agent's belief: the robot's final position
  lies within `SUCCESS_RADIUS_M` of the goal position. 1.5 m: RECON stops when the predicted
  distance drops below delta1 = 4 steps, ~1 m at the release's ~0.25 m per step (reference
  section 1.1) and 1.5 m at the simulator's full speed (1.5 m/s at 4 Hz: 0.375 m per step), so
  the radius is what delta1 allows a robot driving at full speed; a slower approach gets slack
  for the model's distance error.
- SCT_i = S_i * T*_i / max(C_i, T*_i), with T* from planner.plan_time on the true map, C_i the
  completion time (capped at the time limit on failure; a failure scores 0 anyway). In [0, 1].
- Closest approach: the least ground-truth distance to the goal over a run, and when it first
  came within the success radius: tells a goal passed unrecognised from one never approached.
- Area covered: the area of grid cells whose centre lies within `radius` of the trajectory
  polyline (the segments between recorded poses, not only the poses themselves).
"""

from __future__ import annotations

import math

import numpy as np

from recon_jax import planner

SUCCESS_RADIUS_M = 1.5


def is_success(final_xy, goal_xy, radius=SUCCESS_RADIUS_M) -> bool:
    """Ground-truth success: |final - goal| < radius (metres)."""
    d = math.hypot(float(final_xy[0]) - float(goal_xy[0]), float(final_xy[1]) - float(goal_xy[1]))
    return d < radius


def first_reach_step(positions, goal_xy, radius=SUCCESS_RADIUS_M):
    """Index of the first pose within `radius` of the goal, or -1. positions: [T, >=2]."""
    p = np.asarray(positions, np.float64)[:, :2]
    hit = np.hypot(p[:, 0] - goal_xy[0], p[:, 1] - goal_xy[1]) < radius
    return int(np.argmax(hit)) if hit.any() else -1


def closest_approach(positions, goal_xy, dt, radius=SUCCESS_RADIUS_M) -> dict:
    """How near a run came to the goal, whatever the agent believed: the least distance (m) of
    any pose to the goal, the simulated time (s) of the first pose within `radius` (None if
    none) and the last pose's distance. A run that passed within the radius without stopping
    failed at recognising the goal, not at reaching it. positions: [T, >=2], pose k at time k * dt.
    """
    p = np.asarray(positions, np.float64)[:, :2]
    d = np.hypot(p[:, 0] - goal_xy[0], p[:, 1] - goal_xy[1])
    hit = d < radius  # first_reach_step's test, on the distances already at hand
    return {
        "closest_approach_m": float(d.min()),
        "first_within_radius_s": int(np.argmax(hit)) * float(dt) if hit.any() else None,
        # Where the run ended: for a false stop, how far from the goal the agent believed it
        # was there (just outside the radius, or somewhere else altogether).
        "end_distance_m": float(d[-1]),
    }


EPISODE_ENDS = ("found", "false stop", "passed", "near", "far")
NEAR_M = 3.0


def episode_end(row: dict, radius=SUCCESS_RADIUS_M) -> str:
    """How an exploration ended, one of EPISODE_ENDS (exclusive, in that order): found (stopped
    inside the radius); false stop (believed it was at the goal anywhere else: the run ends a
    failure); passed (came within the radius, drove on); near (closest approach under NEAR_M);
    far. row: a results.json object (explore_success, believed_at_goal, closest_approach_m)."""
    close = row.get("closest_approach_m")
    if row["explore_success"]:
        return "found"
    if row.get("believed_at_goal"):
        return "false stop"
    if close is not None and close < radius:
        return "passed"
    if close is not None and close < NEAR_M:
        return "near"
    return "far"


def sct(success, completion_time, t_star) -> float:
    """Success weighted by completion time: S * T* / max(C, T*). 0 on failure or infinite T*."""
    if not success or not math.isfinite(t_star):
        return 0.0
    c, t = float(completion_time), float(t_star)
    if t <= 0.0:
        return 1.0  # started at the goal: any successful stop is optimal
    return t / max(c, t)


def t_star(
    occupancy,
    origin,
    resolution,
    start_pose,
    goal_xy,
    *,
    v_max,
    w_max,
    goal_radius=SUCCESS_RADIUS_M,
    robot_radius=0.0,
    return_border=False,
):
    """T* for SCT: the planner's fastest time into the success region around the goal.

    The success region is used as the planner's goal set so that T* is the fastest time to a
    pose that counts as success, matching how the agent is judged. return_border: also whether
    the path touches the grid's edge (planner.plan_time).
    """
    return planner.plan_time(
        occupancy,
        origin,
        resolution,
        start_pose,
        goal_xy,
        v_max=v_max,
        w_max=w_max,
        goal_radius=goal_radius,
        robot_radius=robot_radius,
        return_border=return_border,
    )


def area_covered(positions, grid_shape, origin, resolution, radius) -> float:
    """m^2 of cells (grid convention of planner.py) whose centre lies within `radius` of the
    trajectory polyline, exactly (each cell centre's distance to each nearby segment).

    positions: [T, >=2] metres. The lattice is the map's (origin, resolution), extended past
    grid_shape to wherever the robot went: open worlds have no walls at the map's edge, and
    ground covered beyond it is still explored ground. (Until session 40 the points were
    rounded to their cells and the marks dilated from cell centres, which overstated the area:
    +5% at radius 1 m and +12-15% at 0.5 m on random walks with 0.25 m cells.)
    """
    p = np.asarray(positions, np.float64)[:, :2]
    if len(p) == 0:
        return 0.0
    if len(p) == 1:
        p = np.concatenate([p, p])
    # Segments cut to at most two cells, so that each one's box of candidate cells is small.
    step = 2 * resolution
    pieces = [p[:1]]
    for a, b in zip(p[:-1], p[1:], strict=True):
        n = max(1, math.ceil(np.hypot(*(b - a)) / step))
        pieces.append(a + (b - a) * (np.arange(1, n + 1)[:, None] / n))
    pts = np.concatenate(pieces)
    a_all, b_all = pts[:-1], pts[1:]
    org = np.asarray(origin, np.float64)[:2]
    k = int(math.ceil((2 * radius + step) / resolution)) + 2  # box side in cells
    offs = np.arange(k)
    covered = []
    for s in range(0, len(a_all), 4096):  # bounded memory: [chunk, k, k]
        a, b = a_all[s : s + 4096], b_all[s : s + 4096]
        lo = np.floor((np.minimum(a, b) - radius - org) / resolution).astype(np.int64)
        ix = lo[:, 0, None, None] + offs[None, None, :]
        iy = lo[:, 1, None, None] + offs[None, :, None]
        qx = org[0] + (ix + 0.5) * resolution - a[:, 0, None, None]
        qy = org[1] + (iy + 0.5) * resolution - a[:, 1, None, None]
        ab = b - a
        length2 = (ab**2).sum(-1)[:, None, None]
        t = (qx * ab[:, 0, None, None] + qy * ab[:, 1, None, None]) / np.maximum(length2, 1e-300)
        t = np.clip(np.where(length2 > 0, t, 0.0), 0.0, 1.0)
        d2 = (qx - t * ab[:, 0, None, None]) ** 2 + (qy - t * ab[:, 1, None, None]) ** 2
        hit = d2 <= radius * radius * (1 + 1e-12)  # a centre exactly at the radius counts
        ixh, iyh = np.broadcast_arrays(ix, iy)
        covered.append(np.stack([ixh[hit], iyh[hit]], 1))
    return float(len(np.unique(np.concatenate(covered), axis=0))) * resolution * resolution


def episode_metrics(
    *,
    positions,
    goal_xy,
    steps,
    dt,
    time_limit_steps,
    t_star_s,
    stopped=None,
    success_radius=SUCCESS_RADIUS_M,
):
    """Success, completion time and SCT of one run from its ground-truth trajectory.

    positions: [T, >=2] poses of the run (T >= 1, the last one is where it ended); steps:
    control steps the run took; dt: control period in seconds; stopped: whether the agent
    stopped because it believed it was at the goal (default: it ended before the time limit).
    Success is a stop inside the radius: a run the time limit ends is a failure wherever it
    is (the issue: "the agent stops when it believes it is at the goal ... a time limit ends
    failures"), so driving through the goal's radius as time runs out does not count.
    time_s: how long the run took (to its stop or the limit); goal_time_s: the time to reach
    the goal, i.e. time_s on success and the time limit on failure (a run that stopped early
    somewhere else did not reach the goal sooner): what the paper's time columns average.
    """
    if stopped is None:
        stopped = int(steps) < int(time_limit_steps)
    ok = bool(stopped) and is_success(np.asarray(positions)[-1], goal_xy, success_radius)
    c = min(int(steps), int(time_limit_steps)) * float(dt)
    goal_time = c if ok else int(time_limit_steps) * float(dt)
    return {"success": ok, "time_s": c, "goal_time_s": goal_time, "sct": sct(ok, c, t_star_s)}


def bootstrap_ci(values, *, stat=None, n_boot: int = 10_000, level: float = 0.95, seed: int = 0):
    """(point estimate, lower, upper): percentile bootstrap over the first axis of `values`.

    stat maps resamples [B, n, ...] to [B] (default: the mean over axis 1); the point estimate
    is stat of the data itself. Empty input gives NaNs; one value gives a zero-width interval.
    """
    x = np.asarray(values, np.float64)
    stat = stat or (lambda s: s.mean(axis=1))
    n = len(x)
    if n == 0:
        return (math.nan, math.nan, math.nan)
    point = float(stat(x[None])[0])
    idx = np.random.default_rng(seed).integers(0, n, (n_boot, n))
    boots = np.asarray(stat(x[idx]), np.float64)
    lo, hi = np.percentile(boots, [50.0 * (1 - level), 50.0 * (1 + level)])
    return (point, float(lo), float(hi))
