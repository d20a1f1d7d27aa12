"""Closed loop through the robot shim on the worlds of `recon explore`: MJX frames in, the shim's
(linear, angular) commands back, scored like the JAX agent (issue 6 part 3).

    python experiments/shim_closed_loop.py --export DIR [--worlds 4] [--split heldout]
        [--seed 0] [--goal-distance M] [--family F] [--size-m 100] [--horizon-s 5]
        [--max-minutes 20] [--nav-max-minutes 5] [--nav-only-found]
        [--compare RESULTS_JSON] [--out JSON] [--maps DIR] [--feasible-max-steps S]
        [--stop-confirm-steps N] [--look-trigger-steps S] [--look-cooldown-s T]

The worlds, start poses, goal photos, control rate, speed limits, subgoal horizon and time
limits are those `recon explore` uses for the same flags (same defaults): episodes.build_episodes
with the same EpisodeSpec, explore_run.start_episode for the frames, ExploreConfig.from_env for the
limits. Per world, as episodes.run_recon does for the JAX agent:

1. Alg. 1 (Navigator mode="explore", no fine-tuning): the goal photo is set, the robot drives on
   the shim's commands until the shim says "reached" or the exploration time limit.
2. Alg. 2 (mode="navigate"): the robot is put back at the start pose and drives to the same goal
   photo with the map phase 1 built (saved and reloaded in the shim's topomap.npz format) until
   "reached" or the navigation time limit. Like run_recon this runs in EVERY world, whether
   exploration found the goal or not; --nav-only-found runs it only where it did.

Success is ground truth (metrics.episode_metrics: the pose the robot came to rest at within
metrics.SUCCESS_RADIUS_M of the goal), never the shim's belief; times are simulated seconds of
driving, as in results.json. The harness (not the shim) runs the same back-up manoeuvre after
a collision that the JAX episodes run (sim/robot.py), reset at every H-step cycle as there.
The shim sees only uint8 frames; it never touches JAX (the simulator does).

The stop test's and look-around's settings are the export's unless --feasible-max-steps,
--stop-confirm-steps, --look-trigger-steps or --look-cooldown-s set them (as `recon explore`'s
flags of the same names do for the JAX agent); where the export's differ from the JAX agent's,
a note says so.

--compare RESULTS_JSON (the results.json of `recon explore` with the same checkpoint and world
flags) prints the JAX agent and the shim side by side per world; --out writes both as JSON.
Without --export a random-weight model is exported at 64x48: that checks the plumbing (frames
in, bounded commands out, maps grow, scores within the limits), not navigation quality.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def explore_config(ep, *, horizon_s, max_minutes, nav_max_minutes):
    """The ExploreConfig `recon explore` builds for these flags (fine-tuning off: the shim has
    none; capacity one node per cycle + 1)."""
    cfg = ep.explore_config(
        horizon_s=horizon_s,
        time_limit_s=60.0 * max_minutes,
        nav_time_limit_s=60.0 * nav_max_minutes,
        finetune=False,
    )
    return dataclasses.replace(cfg, capacity=cfg.max_cycles + 1)


class Backup:
    """The JAX episodes' back-up manoeuvre (explore.backup_override / sim.robot) in numpy:
    after a collision or getting stuck, reverse then turn in place in a random direction."""

    def __init__(self, n, rng):
        from recon_jax.sim.robot import BackupConfig

        self.c, self.rng = BackupConfig(), rng
        self.remaining = np.zeros(n, int)
        self.sign = np.ones(n)

    def reset(self):
        self.remaining[:] = 0

    def override(self, actions, hit):
        start = hit & (self.remaining == 0)
        self.remaining[start] = self.c.total_steps
        self.sign[start] = np.where(self.rng.random(int(start.sum())) < 0.5, 1.0, -1.0)
        active = self.remaining > 0
        reversing = self.remaining > self.c.turn_steps
        out = actions.copy()
        out[active & reversing] = (-self.c.reverse_speed, 0.0)
        turn = active & ~reversing
        out[turn, 0], out[turn, 1] = 0.0, self.c.turn_rate * self.sign[turn]
        self.remaining = np.maximum(self.remaining - 1, 0)
        return out


def drive(ep, cfg, navs, limit_steps, active, *, backup=True, seed=0, phase="", log=print):
    """Resets every robot to its start pose and drives the worlds with active[i] on navs[i]'s
    commands, cycle by cycle (H steps), until all of them stopped or limit_steps.

    As explore_run.run_exploration / navigate.run_navigation: a step counts when the world had not
    stopped before it; a stopped robot gets (0, 0) and the pose it came to rest at, at the end
    of the cycle it stopped in, ends its trajectory. Returns per-world steps, stopped (the shim
    said "reached"), trajectories [T_i, 3], collisions and the shim's mean ms per frame.
    """
    import jax

    from recon_jax import explore_run as ER

    n = ep.num_worlds
    env = ep.env
    state, obs, _ = ER.start_episode(env, jax.random.key(seed), ep.starts, ep.goals)
    obs = np.asarray(obs)
    step_fn = ER.env_jit(env, "shim_closed_loop_step", lambda: jax.jit(env.step))
    alive = np.asarray(active, bool).copy()
    stopped = np.zeros(n, bool)
    rest_pending = np.zeros(n, bool)
    steps = np.zeros(n, int)
    collisions = np.zeros(n, int)
    traj = [[np.asarray(s, np.float64)] for s in ep.starts]
    bk = Backup(n, np.random.default_rng(seed + 0x0BAC))
    hit = np.zeros(n, bool)
    shim_s, frames, last_log = 0.0, 0, time.monotonic()
    for t in range(limit_steps):
        if t % cfg.horizon == 0:  # a new cycle: the JAX scan starts its back-up state afresh
            bk.reset()
            hit[:] = False
        actions = np.zeros((n, 2), np.float32)
        t0 = time.perf_counter()
        for i in np.flatnonzero(alive):
            cmd = navs[i].step(obs[i], now=t * cfg.dt)
            frames += 1
            if navs[i].status == "reached":
                alive[i], stopped[i], rest_pending[i] = False, True, True
            else:
                actions[i] = cmd
        shim_s += time.perf_counter() - t0
        if backup:
            actions = np.where(alive[:, None], bk.override(actions, hit), 0.0).astype(np.float32)
        steps += alive
        state, obs_j, info = step_fn(state, actions)
        obs = np.asarray(obs_j)
        pose = np.asarray(info["pose"], np.float64)
        hit = np.asarray(info["collision"]).astype(bool) | np.asarray(info["stuck"]).astype(bool)
        collisions += hit & alive
        for i in np.flatnonzero(alive):
            traj[i].append(pose[i])
        if (t + 1) % cfg.horizon == 0:  # end of a cycle: stopped robots have come to rest
            for i in np.flatnonzero(rest_pending):
                if np.max(np.abs(pose[i] - traj[i][-1])) > 1e-4:
                    traj[i].append(pose[i])
            rest_pending[:] = False
            if time.monotonic() - last_log > 30:
                last_log = time.monotonic()
                done = f"{int((~alive & active).sum())}/{int(active.sum())}"
                log(f"  {phase}: {(t + 1) * cfg.dt:.0f} simulated s, {done} worlds finished")
            if not alive.any():
                break
    for i in np.flatnonzero(rest_pending):  # stopped in the last step of the limit
        traj[i].append(pose[i])
    return {
        "steps": steps,
        "stopped": stopped,
        "trajectories": [np.stack(p) for p in traj],
        "collisions": collisions,
        "shim_ms_per_frame": 1e3 * shim_s / max(1, frames),
    }


def run(
    export_dir,
    spec,
    *,
    horizon_s=5.0,
    max_minutes=20.0,
    nav_max_minutes=5.0,
    nav_only_found=False,
    backup=True,
    t_stars=None,
    maps_dir=None,
    threads=None,
    options=None,
    log=print,
) -> dict:
    """Alg. 1 then Alg. 2 through the shim in the worlds of `spec` (an episodes.EpisodeSpec).

    t_stars: T* per world (s) for SCT, e.g. from the JAX results.json; None computes them
    (episodes.t_stars), False skips SCT. options: the stop test's and look-around's settings
    (names of runtime.OPTIONAL_EXPLORATION_FIELDS; feasible_max_steps inf = off) for every
    Navigator instead of the export's, as `recon explore`'s flags of the same names set them
    for the JAX agent. Returns {"rows": one dict per world, "config": ...}.
    """
    from recon_jax import episodes, metrics
    from recon_jax.robot import ExportedModel, Navigator, TopoMap
    from recon_jax.robot.runtime import OPTIONAL_EXPLORATION_FIELDS

    model = ExportedModel(export_dir, threads=threads)
    ep = episodes.build_episodes(spec, (model.width, model.height))
    cfg = explore_config(
        ep, horizon_s=horizon_s, max_minutes=max_minutes, nav_max_minutes=nav_max_minutes
    )
    options = {k: float(v) for k, v in (options or {}).items() if v is not None}
    unknown = sorted(set(options) - set(OPTIONAL_EXPLORATION_FIELDS))
    if unknown:
        raise ValueError(f"options: unknown {unknown}; known {sorted(OPTIONAL_EXPLORATION_FIELDS)}")
    # The JAX agent these runs are compared with is `recon explore` with the same flags.
    cfg = dataclasses.replace(cfg, **options)
    hp = model.hparams
    # and the stop test's and look-around's options (missing in older exports: the Navigator's
    # defaults; feasible_max_steps null: off, ExploreConfig's inf), unless set by options
    optional = {k: default for k, (default, _) in OPTIONAL_EXPLORATION_FIELDS.items()}
    for k in ("delta1", "delta2", "eps", *optional):
        if k in options:
            continue
        v = hp.get(k, optional.get(k))
        v = math.inf if v is None else float(v)
        if not (v == getattr(cfg, k) or math.isclose(v, getattr(cfg, k))):
            log(f"note: export {k} = {v}, the JAX agent uses {getattr(cfg, k)}")
    if t_stars is None:
        t_stars = episodes.t_stars(ep, cfg)
    elif t_stars is False:
        t_stars = [math.inf] * ep.num_worlds
    n = ep.num_worlds

    def navigator(i, mode, topomap=None):
        nav = Navigator(
            model, mode, rate_hz=cfg.control_hz, max_linear=cfg.max_linear,
            max_angular=cfg.max_angular, seed=spec.seed * 1000 + i, topomap=topomap,
            capacity=cfg.capacity, **options,
        )  # fmt: skip
        nav.horizon_steps = cfg.horizon  # H as the JAX run's --horizon-s, whatever the export says
        return nav

    # The goal photos of the JAX episodes: explore_run.start_episode's, from the goal poses.
    import jax

    from recon_jax import explore_run as ER

    _, _, goal_imgs = ER.start_episode(ep.env, jax.random.key(0), ep.starts, ep.goals)
    goal_imgs = np.asarray(goal_imgs)
    log(f"phase 1: Alg. 1 through the shim in {n} worlds, limit {cfg.time_limit_s:g} s, "
        f"{cfg.control_hz:g} Hz, H = {cfg.horizon} steps")  # fmt: skip
    explorers = [navigator(i, "explore") for i in range(n)]
    for nav, g in zip(explorers, goal_imgs, strict=True):
        nav.set_goal(g)
    t0 = time.monotonic()
    ex = drive(ep, cfg, explorers, cfg.max_cycles * cfg.horizon, np.ones(n, bool),
               backup=backup, seed=spec.seed, phase="explore", log=log)  # fmt: skip
    ex_wall = time.monotonic() - t0
    rows = []
    for i in range(n):
        start, goal = ep.starts[i], ep.goals[i]
        me = metrics.episode_metrics(
            positions=ex["trajectories"][i], goal_xy=goal[:2], steps=ex["steps"][i],
            dt=cfg.dt, time_limit_steps=cfg.max_cycles * cfg.horizon, t_star_s=t_stars[i],
            stopped=bool(ex["stopped"][i]),
        )  # fmt: skip
        rows.append(
            {
                "world": int(ep.worlds.index[i]),
                "family": ep.worlds.family[i],
                "goal_distance_m": float(np.hypot(*(goal[:2] - start[:2]))),
                "t_star_s": float(t_stars[i]),
                "explore_success": bool(me["success"]),
                "exploration_time_s": float(me["time_s"]),
                "explore_goal_time_s": float(me["goal_time_s"]),
                "explore_sct": float(me["sct"]),
                "believed_at_goal_explore": bool(ex["stopped"][i]),
                "graph_nodes": int(explorers[i].map.size),
                "overflow": bool(explorers[i].map.overflow),
                "explore_collisions": int(ex["collisions"][i]),
                "explore_final_goal_dist_m": float(
                    np.hypot(*(ex["trajectories"][i][-1, :2] - goal[:2]))
                ),
            }
        )
    # Phase 2: the maps go through the shim's file format, as on a robot between runs.
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(maps_dir) if maps_dir is not None else Path(tmp)
        navigators, navigate = [], np.zeros(n, bool)
        for i, r in enumerate(rows):
            want = r["explore_success"] or not nav_only_found
            if want and explorers[i].map.size > 0:  # empty: "reached" at the very first frame
                explorers[i].map.save(root / f"world_{r['world']}")
                nav = navigator(i, "navigate", TopoMap.load(root / f"world_{r['world']}"))
                nav.set_goal(goal_imgs[i])
                navigate[i] = True
            else:
                nav = None
            navigators.append(nav)
        log(f"phase 2: Alg. 2 through the shim in {int(navigate.sum())} worlds from the start, "
            f"limit {cfg.nav_time_limit_s:g} s")  # fmt: skip
        t0 = time.monotonic()
        nv = drive(ep, cfg, navigators, cfg.nav_max_cycles * cfg.horizon, navigate,
                   backup=backup, seed=spec.seed + 1, phase="navigate", log=log)  # fmt: skip
        nav_wall = time.monotonic() - t0
    for i, r in enumerate(rows):
        if not navigate[i]:
            r.update(navigated=False, success=False, navigation_time_s=None, sct=0.0)
            continue
        mn = metrics.episode_metrics(
            positions=nv["trajectories"][i], goal_xy=ep.goals[i][:2], steps=nv["steps"][i],
            dt=cfg.dt, time_limit_steps=cfg.nav_max_cycles * cfg.horizon, t_star_s=t_stars[i],
            stopped=bool(nv["stopped"][i]),
        )  # fmt: skip
        r.update(
            navigated=True,
            success=bool(mn["success"]),
            navigation_time_s=float(mn["time_s"]),
            nav_goal_time_s=float(mn["goal_time_s"]),
            sct=float(mn["sct"]),
            believed_at_goal_nav=bool(nv["stopped"][i]),
            replans=int(navigators[i].replans),
            nav_collisions=int(nv["collisions"][i]),
            nav_final_goal_dist_m=float(
                np.hypot(*(nv["trajectories"][i][-1, :2] - ep.goals[i][:2]))
            ),
        )  # fmt: skip
    return {
        "rows": rows,
        "config": {
            "export": str(export_dir),
            "spec": dataclasses.asdict(spec),
            "control_hz": cfg.control_hz,
            "horizon_steps": cfg.horizon,
            "max_linear": cfg.max_linear,
            "max_angular": cfg.max_angular,
            "time_limit_s": cfg.max_cycles * cfg.horizon * cfg.dt,
            "nav_time_limit_s": cfg.nav_max_cycles * cfg.horizon * cfg.dt,
            "success_radius_m": metrics.SUCCESS_RADIUS_M,
            "backup": backup,
            "nav_only_found": nav_only_found,
            # what the shim ran with (the export's values unless options set them)
            "exploration_options": {
                k: getattr(explorers[0], k) if explorers else None
                for k in OPTIONAL_EXPLORATION_FIELDS
            },
            "shim_ms_per_frame": {
                "explore": ex["shim_ms_per_frame"],
                "navigate": nv["shim_ms_per_frame"],
            },  # fmt: skip
            "wall_s": {"explore": ex_wall, "navigate": nav_wall},
        },
    }


def random_export(out_dir: Path, size, exploration: dict | None = None) -> Path:
    """A random-weight export at the frame size, distance output biased to ~10 steps so the
    goal test does not fire at once."""
    from flax import nnx

    from recon_jax.config import ModelConfig
    from recon_jax.export import export_model
    from recon_jax.models.goal_model import LatentGoalModel

    cfg = ModelConfig(image_width=size[0], image_height=size[1], width=0.25)
    model = LatentGoalModel(cfg, rngs=nnx.Rngs(0))
    bias = model.decoder_head.bias
    bias.set_value(bias.get_value().at[0].set(0.5).at[2].set(1.0))  # drive forward at 0.5 m/s
    export_model(model, cfg, out_dir, exploration={"map_capacity": 64, **(exploration or {})})
    return out_dir


def _fmt(v, f="{:.1f}"):
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    return f.format(v) if isinstance(v, float) else str(v)


def shim_table(rows) -> str:
    head = ("world", "family", "goal m", "found", "explore s", "nodes", "reached again",
            "navigate s", "SCT")  # fmt: skip
    lines = ["  ".join(f"{h:>13s}" for h in head)]
    for r in rows:
        vals = (r["world"], r["family"], r["goal_distance_m"], r["explore_success"],
                r["exploration_time_s"], r["graph_nodes"], r["success"], r["navigation_time_s"],
                r["sct"])  # fmt: skip
        lines.append("  ".join(f"{_fmt(v):>13s}" for v in vals))
    return "\n".join(lines)


def compare_table(jax_rows, shim_rows) -> str:
    """Per world, JAX | shim: found goal, exploration time, nodes, reached again, nav time."""
    cols = (("found goal", "explore_success", "{}"), ("explore s", "exploration_time_s", "{:.1f}"),
            ("nodes", "graph_nodes", "{}"), ("reached again", "success", "{}"),
            ("navigate s", "navigation_time_s", "{:.1f}"))  # fmt: skip
    w = 17
    head = f"{'world':>5s}  {'family':>10s}  " + "  ".join(f"{c:>{w}s}" for c, _, _ in cols)
    sub = f"{'':>5s}  {'':>10s}  " + "  ".join(f"{'JAX | shim':>{w}s}" for _ in cols)
    lines = [head, sub]
    for j, s in zip(jax_rows, shim_rows, strict=True):
        cells = [f"{_fmt(j.get(k), f):>7s} | {_fmt(s.get(k), f):<7s}" for _, k, f in cols]
        lines.append(
            f"{s['world']:>5d}  {s['family']:>10s}  " + "  ".join(f"{c:>{w}s}" for c in cells)
        )
    mean = lambda rows, k: np.mean([float(r[k]) for r in rows if r.get(k) is not None] or [np.nan])
    cells = [f"{mean(j_, k):>7.2f} | {mean(s_, k):<7.2f}" for _, k, _ in cols
             for j_, s_ in [(jax_rows, shim_rows)]]  # fmt: skip
    lines.append(f"{'mean':>5s}  {'':>10s}  " + "  ".join(f"{c:>{w}s}" for c in cells))
    return "\n".join(lines)


def _finite(v):
    """JSON-safe: non-finite floats become None (as episodes.json_ready)."""
    if isinstance(v, dict):
        return {k: _finite(x) for k, x in v.items()}
    if isinstance(v, list):
        return [_finite(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--export", default=None, help="robot export (default: random weights)")
    p.add_argument("--worlds", type=int, default=4)
    p.add_argument("--family", default=None)
    p.add_argument("--split", default="heldout")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--goal-distance", type=float, default=None)
    p.add_argument("--size-m", type=float, default=100.0)
    p.add_argument("--horizon-s", type=float, default=5.0)
    p.add_argument("--max-minutes", type=float, default=20.0)
    p.add_argument("--nav-max-minutes", type=float, default=5.0)
    p.add_argument(
        "--nav-only-found", action="store_true",
        help="Alg. 2 only where exploration found the goal (run_recon: in every world)",
    )  # fmt: skip
    p.add_argument("--no-backup", action="store_true", help="no back-up manoeuvre")
    p.add_argument("--compare", default=None, help="results.json of `recon explore`")
    p.add_argument("--out", default=None, help="write rows (and the JAX rows) as JSON")
    p.add_argument("--maps", default=None, help="keep the shim's exploration maps here")
    p.add_argument("--threads", type=int, default=None, help="onnxruntime threads")
    # recon explore's flags of the same names (default: the export's values)
    p.add_argument("--feasible-max-steps", type=float, default=None, help="inf: off")
    p.add_argument("--stop-confirm-steps", type=float, default=None)
    p.add_argument("--look-trigger-steps", type=float, default=None, help="0: off")
    p.add_argument("--look-cooldown-s", type=float, default=None)
    args = p.parse_args(argv)
    from recon_jax.robot.runtime import exploration_option_problem

    options = {}
    for key in ("feasible_max_steps", "stop_confirm_steps", "look_trigger_steps",
                "look_cooldown_s"):  # fmt: skip
        value = getattr(args, key)
        if value is None:
            continue
        problem = exploration_option_problem(key, value)
        if problem:
            sys.exit(f"--{key.replace('_', '-')}: {problem}")
        options[key] = value
    from recon_jax.episodes import EpisodeSpec

    spec = EpisodeSpec(
        num_worlds=args.worlds, family=args.family, split=args.split, seed=args.seed,
        goal_distance_m=args.goal_distance, size_m=args.size_m,
    )  # fmt: skip
    jax_rows, t_stars = None, None
    if args.compare:
        jax_rows = json.loads(Path(args.compare).read_text())
        if len(jax_rows) != args.worlds:
            sys.exit(f"--compare: {len(jax_rows)} worlds in {args.compare}, --worlds {args.worlds}")
        t_stars = [math.inf if r.get("t_star_s") is None else r["t_star_s"] for r in jax_rows]
    log = lambda s: print(s, file=sys.stderr, flush=True)  # noqa: E731
    with tempfile.TemporaryDirectory() as tmp:
        export_dir = args.export or random_export(Path(tmp) / "export", (64, 48))
        res = run(
            export_dir, spec, horizon_s=args.horizon_s, max_minutes=args.max_minutes,
            nav_max_minutes=args.nav_max_minutes, nav_only_found=args.nav_only_found,
            backup=not args.no_backup, t_stars=t_stars, maps_dir=args.maps,
            threads=args.threads, options=options, log=log,
        )  # fmt: skip
    rows = res["rows"]
    if jax_rows is not None:
        for j, s in zip(jax_rows, rows, strict=True):
            if j["world"] != s["world"] or abs(j["goal_distance_m"] - s["goal_distance_m"]) > 1e-3:
                sys.exit(f"--compare: world {j['world']} of {args.compare} is not this run's "
                         f"world {s['world']} (different flags?)")  # fmt: skip
    print(f"shim closed loop, {args.split} worlds (seed {args.seed}), success radius "
          f"{res['config']['success_radius_m']} m (ground truth)")  # fmt: skip
    print(shim_table(rows))
    if jax_rows is not None:
        print()
        print("JAX agent vs shim, same worlds")
        print(compare_table(jax_rows, rows))
    c = res["config"]
    print(f"shim ms/frame: explore {c['shim_ms_per_frame']['explore']:.1f}, "
          f"navigate {c['shim_ms_per_frame']['navigate']:.1f}")  # fmt: skip
    if args.out:
        out = {"config": c, "shim": rows, "jax": jax_rows}
        Path(args.out).write_text(json.dumps(_finite(out), indent=1))
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
