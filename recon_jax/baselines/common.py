"""Shared pieces of the method harness: the method record, episode scoring, time limits.

Every method (RECON, its ablations and the baselines) is a function

    run(env, agent, cfg, key, start_poses, goal_poses, maps, *, params=None, options=None)
        -> list of per-world result dicts

over the same batched env (recon_jax.sim.env.BatchedEnv or a stand-in with its interface),
the same ExploreConfig time limits and control rate, and the same scoring (`score_episodes`),
so that Table 1 compares like with like. The result keys are exactly those of
navigate.run_episodes (plus "method"); methods without a topological graph report
graph_nodes = 0 and graph = None. options may hold "worlds" and "families" (labels for the
results), "progress" (episodes.progress_log: every method reports to it, in Alg. 1 cycles of
H control steps, step_progress) and method-specific entries (ppo: "log", a list that
collects its training updates).
"""

from __future__ import annotations

import dataclasses
import types
from collections.abc import Callable

import jax
import numpy as np

from recon_jax import metrics
from recon_jax.explore import ExploreConfig

RESULT_KEYS = (
    "world",
    "family",
    "goal_distance_m",
    "t_star_s",
    "success",
    "explore_success",
    "exploration_time_s",
    "navigation_time_s",
    "explore_goal_time_s",
    "nav_goal_time_s",
    "sct",
    "explore_sct",
    "believed_at_goal",
    "closest_approach_m",
    "first_within_radius_s",
    "end_distance_m",
    "graph_nodes",
    "overflow",
    "area_covered_m2",
    "trajectory",
    "nav_trajectory",
    "graph",
    "method",
)
# Keys that hold arrays / pytrees: kept in memory, left out of JSON summaries.
ARRAY_KEYS = ("trajectory", "nav_trajectory", "graph")


@dataclasses.dataclass(frozen=True)
class Method:
    """A named method. bottleneck: the model it needs (True: the IB model, False: the
    no-bottleneck model of "Vanilla Sampling"). paper: (expl. s, nav. s, SCT) from Tables 1-2."""

    name: str
    run: Callable
    description: str
    bottleneck: bool = True
    paper: tuple[float, float, float] | None = None


def explore_limit_steps(cfg: ExploreConfig) -> int:
    """Exploration time limit in control steps (whole cycles, as Alg. 1 counts them)."""
    return cfg.max_cycles * cfg.horizon


def nav_limit_steps(cfg: ExploreConfig) -> int:
    return cfg.nav_max_cycles * cfg.horizon


def step_progress(options, phase: str, cfg: ExploreConfig):
    """options["progress"] (episodes.progress_log) for a method that steps in chunks of control
    steps rather than Alg. 1 cycles (ANS's replanning interval, PPO's rollouts): returns
    report(steps_done, done [N]) that hands the progress log the whole cycles those steps amount
    to (at most the phase's limit), so every method's lines read alike. A no-op without one."""
    log = (options or {}).get("progress")
    if log is None:
        return lambda steps_done, done: None
    limit = cfg.max_cycles if phase == "explore" else cfg.nav_max_cycles

    def report(steps_done, done):
        cycles = min(int(steps_done) // cfg.horizon, limit)
        log(phase, cycles, types.SimpleNamespace(done=done), None)

    return report


def score_episodes(
    cfg: ExploreConfig,
    method: str,
    start_poses,
    goal_poses,
    maps,
    explore_traj,
    explore_steps,
    nav_traj,
    nav_steps,
    *,
    graphs=None,
    believed=None,
    worlds=None,
    families=None,
    coverage_radius: float = 1.0,
) -> list[dict]:
    """Per-world result dicts, scored as navigate.run_episodes scores RECON.

    explore_traj / nav_traj: per world [T_i + 1, 3] ground-truth poses from the start;
    explore_steps / nav_steps: [N] control steps until the agent stopped (or the limit);
    graphs: batched GraphState [N, ...] or None; maps: per world (occ, origin, resolution);
    believed: [N] bool, exploration ended because the agent believed it was at the goal
    (default: it stopped before the limit).
    """
    from recon_jax import episodes  # episodes -> navigate -> explore: imported when used

    start_poses = np.asarray(start_poses, np.float32)
    goal_poses = np.asarray(goal_poses, np.float32)
    limit_ex, limit_nav = explore_limit_steps(cfg), nav_limit_steps(cfg)
    if believed is None:
        believed = np.asarray(explore_steps) < limit_ex
    out = []
    for i in range(len(start_poses)):
        occ, origin, res = maps[i]
        occ = np.asarray(occ)
        # The same T* as RECON's episodes (exact, planned on a window of the map: cheaper)
        t_star = episodes.t_star_windowed(cfg, (occ, origin, res), start_poses[i], goal_poses[i])
        common = {"goal_xy": goal_poses[i, :2], "dt": cfg.dt, "t_star_s": t_star}
        me = metrics.episode_metrics(
            positions=explore_traj[i],
            steps=explore_steps[i],
            time_limit_steps=limit_ex,
            stopped=bool(believed[i]),
            **common,
        )
        mn = metrics.episode_metrics(
            positions=nav_traj[i], steps=nav_steps[i], time_limit_steps=limit_nav, **common
        )
        g_i = None if graphs is None else jax.tree.map(lambda x, i=i: np.asarray(x[i]), graphs)
        out.append(
            {
                "world": int(worlds[i]) if worlds is not None else i,
                "family": families[i] if families is not None else "",
                "goal_distance_m": float(np.hypot(*(goal_poses[i, :2] - start_poses[i, :2]))),
                "t_star_s": t_star,
                "success": bool(mn["success"]),
                "explore_success": bool(me["success"]),
                "exploration_time_s": me["time_s"],
                "navigation_time_s": mn["time_s"],
                "explore_goal_time_s": me["goal_time_s"],
                "nav_goal_time_s": mn["goal_time_s"],
                "sct": mn["sct"],
                "explore_sct": me["sct"],
                "believed_at_goal": bool(believed[i]),
                **metrics.closest_approach(explore_traj[i], goal_poses[i, :2], cfg.dt),
                "graph_nodes": 0 if g_i is None else int(g_i.num_nodes),
                "overflow": False if g_i is None else bool(g_i.overflow),
                "area_covered_m2": metrics.area_covered(
                    explore_traj[i], occ.shape, origin, res, coverage_radius
                ),
                "trajectory": np.asarray(explore_traj[i]),
                "nav_trajectory": np.asarray(nav_traj[i]),
                "graph": g_i,
                "method": method,
            }
        )
    return out


def summary_row(r: dict) -> dict:
    """A result dict without its arrays (JSON-ready)."""
    return {k: v for k, v in r.items() if k not in ARRAY_KEYS}


def trajectories_from(start_poses, poses_chunks, moving_chunks) -> list[np.ndarray]:
    """Per-world trajectories from per-call (poses [N, T, 3], moving [N, T]): the start, the
    driven poses, and for a world that stopped the pose it came to rest at, as RECON's
    (explore_run.record_poses): success is judged where the robot stands, not at its last
    pose while still driving."""
    from recon_jax.explore_run import record_poses

    start_poses = np.asarray(start_poses, np.float32)
    pieces = [[start_poses[i][None]] for i in range(len(start_poses))]
    alive = np.ones(len(pieces), bool)
    for poses, moving in zip(poses_chunks, moving_chunks, strict=True):
        poses, moving = np.asarray(poses), np.asarray(moving, bool)
        record_poses(pieces, poses, moving, alive & ~moving[:, -1])
        alive &= moving[:, -1]
    return [np.concatenate(p) for p in pieces]
