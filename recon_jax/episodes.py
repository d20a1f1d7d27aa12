"""Episodes on the simulator: worlds + env + goal photos + true maps -> runs -> per-world results.

The one place that turns "N procedural worlds of family F, split S, seed K" into everything an
exploration run needs and scores it afterwards. Used by `recon explore` / `recon navigate`, the
demo and the baselines (which bring their own agent but reuse the worlds, env, maps and scoring).

- `build_episodes(spec, image_size)` generates the worlds (deterministic per world index, so
  world i of a batch is the same world in a one-world batch), the batched MJX env with the
  camera at the model's resolution, and the ground-truth occupancy maps (metrics only).
- `run_recon` runs Alg. 1 then Alg. 2 (navigate.run_episodes) and scores both.
- `run_navigation_only` runs Alg. 2 with saved graphs.
- `json_ready` splits a result into JSON-safe scalars and the arrays that go to files.

T*: the planner runs on a window of the true map around start and goal (`T_STAR_MARGIN_M`
beyond their bounding box) instead of the whole 100 m map: 16x fewer lattice states on a
typical episode. A path that must leave the window makes T* only an upper bound; if the window
has no path at all we plan on the full map.
"""

from __future__ import annotations

import dataclasses
import math
import time

import jax
import numpy as np

from recon_jax import explore as E
from recon_jax import explore_run as ER
from recon_jax import metrics
from recon_jax import navigate as N
from recon_jax.errors import UserError

MAP_RESOLUTION_M = 0.25
T_STAR_MARGIN_M = 10.0
ARRAY_KEYS = ("trajectory", "nav_trajectory", "graph")


def min_map_size_m(goal_distance_m: float) -> int:
    """The smallest whole map side (m) that fits a goal this far away: EpisodeSpec.validate
    wants goal <= 0.8 * size - 8 (start and goal keep clear of the map's edge)."""
    return math.ceil((goal_distance_m + 8.0) / 0.8)


@dataclasses.dataclass(frozen=True)
class EpisodeSpec:
    """Which worlds (recon_jax.sim.scenes.generate_worlds arguments). family None cycles
    through the split's families; goal_distance_m None draws U(10, 0.4 * size_m), a tuple
    cycles over the worlds (world i gets goal_distance_m[i % len])."""

    num_worlds: int
    family: str | None = None
    split: str = "heldout"
    seed: int = 0
    goal_distance_m: float | tuple[float, ...] | None = None
    size_m: float = 100.0

    def world_goal_distance(self, i: int) -> float | None:
        """The goal distance argument of world i (None: drawn at random)."""
        d = self.goal_distance_m
        return d[i % len(d)] if isinstance(d, tuple) else d

    def validate(self) -> None:
        from recon_jax.sim.scenes import FAMILIES, SPLITS, TRAIN_FAMILIES

        if self.split not in SPLITS:
            raise UserError(
                f"--split: unknown split {self.split!r} (choose from {', '.join(SPLITS)})"
            )
        if self.family is not None and self.family not in FAMILIES:
            raise UserError(
                f"--family: unknown family {self.family!r} (choose from {', '.join(FAMILIES)})"
            )
        if self.split == "train" and self.family not in (None, *TRAIN_FAMILIES):
            raise UserError(f"--family: {self.family!r} is reserved for split 'heldout'")
        if self.size_m < 30 or not math.isfinite(self.size_m):
            raise UserError(f"--size-m: must be >= 30 m, got {self.size_m}")
        if self.num_worlds < 1:
            raise UserError(f"--worlds: need at least 1 world, got {self.num_worlds}")
        if self.seed < 0:
            raise UserError(f"--seed: must be >= 0, got {self.seed}")
        d = self.goal_distance_m
        if isinstance(d, tuple) and not d:
            raise UserError("--goal-distance: no goal distance given")
        for dist in d if isinstance(d, tuple) else () if d is None else (d,):
            if not (math.isfinite(dist) and dist > 0):
                raise UserError(f"--goal-distance: must be > 0 m, got {dist}")
            if dist > 0.8 * self.size_m - 8:
                raise UserError(
                    f"--goal-distance: {dist} m does not fit a {self.size_m} m map "
                    f"(goal <= 0.8 x map - 8 m: pass --size-m {min_map_size_m(dist)} or more)"
                )


@dataclasses.dataclass
class Episodes:
    """N worlds ready to run. occupancy: bool [N, G, G] true maps (scenes.occupancy_grid
    convention: row = y, column = x), origin (x, y), resolution (m per cell)."""

    spec: EpisodeSpec
    worlds: object  # scenes.WorldBatch
    env: object  # sim.env.BatchedEnv
    occupancy: np.ndarray
    origin: np.ndarray
    resolution: float

    @property
    def num_worlds(self) -> int:
        return self.worlds.num_worlds

    @property
    def starts(self) -> np.ndarray:
        return np.asarray(self.worlds.start, np.float32)

    @property
    def goals(self) -> np.ndarray:
        return np.asarray(self.worlds.goal, np.float32)

    def true_map(self, i: int):
        return self.occupancy[i], self.origin, self.resolution

    def explore_config(self, **overrides) -> E.ExploreConfig:
        """ExploreConfig with the control rate and speed limits of this env."""
        return E.ExploreConfig.from_env(self.env.cfg, **overrides)


def build_episodes(
    spec: EpisodeSpec, image_size: tuple[int, int], *, only=None, env_overrides=None
) -> Episodes:
    """Worlds, env (camera at image_size = (width, height): the model's) and true maps.

    only: world indices to keep (e.g. [7] for world 7 alone); the worlds are the same ones a
    full batch of spec.num_worlds would hold. env_overrides: extra EnvConfig fields.
    """
    from recon_jax.sim.env import BatchedEnv, EnvConfig
    from recon_jax.sim.scenes import generate_worlds, occupancy_grid

    spec.validate()
    count = spec.num_worlds if only is None else int(max(only)) + 1
    worlds = generate_worlds(
        count,
        family=spec.family,
        split=spec.split,
        seed=spec.seed,
        size_m=spec.size_m,
        goal_distance_m=spec.goal_distance_m,
    )
    if only is not None:
        worlds = worlds.take(list(only))
    w, h = image_size
    env_cfg = EnvConfig(
        num_worlds=worlds.num_worlds, image_width=w, image_height=h, **(env_overrides or {})
    )
    env = BatchedEnv(env_cfg, worlds)
    occ, origin, res = occupancy_grid(worlds, MAP_RESOLUTION_M)
    return Episodes(spec, worlds, env, occ, np.asarray(origin, np.float64), res)


def _map_window(occ_map, start, goal, margin_m):
    """(window map, whether it is cut from the map): the true map's cells spanning start and
    goal with margin_m around them."""
    occ, origin, res = occ_map
    occ = np.asarray(occ)
    lo = np.minimum(start[:2], goal[:2]) - margin_m
    hi = np.maximum(start[:2], goal[:2]) + margin_m
    j0, i0 = (max(0, int((lo[k] - origin[k]) // res)) for k in (0, 1))
    j1 = min(occ.shape[1], int(math.ceil((hi[0] - origin[0]) / res)))
    i1 = min(occ.shape[0], int(math.ceil((hi[1] - origin[1]) / res)))
    window = (occ[i0:i1, j0:j1], (origin[0] + j0 * res, origin[1] + i0 * res), res)
    return window, (j0 > 0 or i0 > 0 or j1 < occ.shape[1] or i1 < occ.shape[0])


def t_star_windowed(cfg: E.ExploreConfig, occ_map, start, goal, margin_m=T_STAR_MARGIN_M):
    """T* (s) of the true map, planned on the window spanning start, goal and a margin.

    Exact, not a heuristic: every point outside the window is at least margin_m from the
    segment start-goal (d long), so a path that leaves it and then ends in the success disk
    (radius r: T* is the time into it, metrics.t_star) is at least 2 * hypot(d / 2, margin_m)
    - r long and takes at least that over max_linear seconds. A window plan no slower than that
    is the map's T*. Otherwise the window's time t is still an upper bound on T*, and one more
    plan on a window whose margin makes the bound t holds every faster path. No path inside the
    window (a wall with its gap outside): the whole map.
    """
    v, r = float(cfg.max_linear), metrics.SUCCESS_RADIUS_M
    d = float(np.hypot(*(np.asarray(goal[:2], float) - np.asarray(start[:2], float))))
    window, cut_short = _map_window(occ_map, start, goal, margin_m)
    t = N.world_t_star(cfg, window, start, goal)
    if not math.isfinite(t):
        return N.world_t_star(cfg, occ_map, start, goal)
    if not cut_short or t * v <= 2.0 * math.hypot(d / 2.0, margin_m) - r:
        return t
    wide = math.sqrt(max(((t * v + r) / 2.0) ** 2 - (d / 2.0) ** 2, 0.0)) + occ_map[2]
    return N.world_t_star(
        cfg, _map_window(occ_map, start, goal, max(wide, margin_m))[0], start, goal
    )


def t_stars(ep: Episodes, cfg: E.ExploreConfig) -> list[float]:
    return [
        t_star_windowed(cfg, ep.true_map(i), ep.starts[i], ep.goals[i])
        for i in range(ep.num_worlds)
    ]


def run_recon(ep: Episodes, agent, cfg: E.ExploreConfig, key, *, log=None, should_stop=None):
    """RECON in every world: explore to the goal (Alg. 1), then navigate to it again from the
    start with the graph (Alg. 2). Returns (results, ExploreRun, NavRun); each result holds
    the scores and the host arrays of ARRAY_KEYS. should_stop: N.run_episodes's."""
    return N.run_episodes(
        ep.env,
        agent,
        cfg,
        key,
        ep.starts,
        ep.goals,
        [ep.true_map(i) for i in range(ep.num_worlds)],
        worlds=[int(x) for x in ep.worlds.index],
        families=list(ep.worlds.family),
        t_stars=t_stars(ep, cfg),
        log=log,
        should_stop=should_stop,
    )


def run_navigation_only(ep: Episodes, agent, graphs, cfg: E.ExploreConfig, key, *, log=None):
    """Alg. 2 from the start to the goal with given graphs [N, ...] (e.g. loaded from files).

    Returns (results, NavRun); results hold world, family, goal_distance_m, t_star_s, success,
    navigation_time_s, sct, graph_nodes and the nav_trajectory array.
    """
    nav = N.run_navigation(
        ep.env,
        agent,
        graphs,
        cfg,
        key,
        ep.starts,
        ep.goals,
        log=None if log is None else (lambda *a: log("navigate", *a)),
    )
    results = []
    for i, ts in enumerate(t_stars(ep, cfg)):
        start, goal = ep.starts[i], ep.goals[i]
        results.append(
            {
                "world": int(ep.worlds.index[i]),
                "family": ep.worlds.family[i],
                "goal_distance_m": float(np.hypot(*(goal[:2] - start[:2]))),
                "t_star_s": float(ts),
                **N.navigation_result(cfg, nav, i, start, goal, ts),
                "believed_at_goal": bool(nav.stopped[i]),
                "replans": int(nav.replans[i]),
                "graph_nodes": int(np.asarray(graphs.num_nodes)[i]),
                "nav_trajectory": nav.trajectories[i],
                "graph": jax.tree.map(lambda x, i=i: np.asarray(x[i]), graphs),
            }
        )
    return results, nav


def json_ready(result: dict) -> tuple[dict, dict]:
    """(JSON-safe scalars: Python bool / int / float / str, non-finite floats as None; the
    arrays of ARRAY_KEYS) of one result."""

    from recon_jax import jsonsafe

    def plain(v):
        # None: a measure with no value (first_within_radius_s of a far run)
        if v is None or isinstance(v, bool | int | float | str | np.bool_ | np.number):
            return jsonsafe.plain(v)
        raise TypeError(f"result field of type {type(v).__name__} is not a JSON scalar")

    scalars = {k: plain(v) for k, v in result.items() if k not in ARRAY_KEYS}
    arrays = {k: v for k, v in result.items() if k in ARRAY_KEYS}
    return scalars, arrays


def route_frames(env, trajectories, count: int) -> np.ndarray:
    """uint8 [N, count, h, w, 3]: camera frames at `count` poses evenly spaced along each
    world's trajectory [T_i, 3] (re-rendered by teleporting the camera; one jitted render of all
    N worlds per frame index)."""
    idx = [np.linspace(0, len(t) - 1, count).round().astype(int) for t in trajectories]
    poses = lambda k: np.stack([t[ix[k]] for t, ix in zip(trajectories, idx, strict=True)])
    frames = []
    for k in range(0, count, 2):  # two frame indices per call
        if k + 1 < count:
            frames.extend(render_at(env, poses(k), poses(k + 1)))
        else:
            frames.append(render_at(env, poses(k)))
    return np.stack(frames, axis=1)


def progress_log(cfg: E.ExploreConfig, n_worlds: int, emit, every_s: float = 2.0):
    """A log(phase, cycle, state, outputs) callback for run_recon that calls emit(line) at most
    every `every_s` wall seconds (and on the last cycle) with cycles done, worlds finished and
    simulated minutes."""
    last = {"t": -math.inf, "phase": None}
    limits = {"explore": cfg.max_cycles, "navigate": cfg.nav_max_cycles}

    def log(phase, c, s, out):
        del out
        now = time.monotonic()
        finished = int(np.sum(np.asarray(s.done)))
        final = c == limits[phase] or finished == n_worlds
        if now - last["t"] < every_s and not final and phase == last["phase"]:
            return
        last["t"], last["phase"] = now, phase
        sim_min = c * cfg.horizon_s / 60.0
        emit(
            f"{phase}: cycle {c}/{limits[phase]}, {finished}/{n_worlds} worlds finished, "
            f"{sim_min:.1f} simulated min"
        )

    return log


def render_at(env, poses, more_poses=None):
    """uint8 [N, h, w, 3]: what each world's camera sees from poses [N, 3]; with more_poses
    also the frames from those: (frames, more_frames).

    Goes through explore_run.start_episode (robots placed at `poses`, "goal photos" at
    `more_poses`), whose compiled function the run already has: no extra compile.
    """
    other = poses if more_poses is None else more_poses
    _, obs, obs2 = ER.start_episode(env, jax.random.key(0), poses, other)
    if more_poses is None:
        return np.asarray(obs)
    return np.asarray(obs), np.asarray(obs2)


def world_record(ep: Episodes, i: int) -> dict:
    """episode.json of world i: where it comes from (regenerate it with these) and its poses."""
    s = ep.spec
    return {
        "world": int(ep.worlds.index[i]),
        "family": ep.worlds.family[i],
        "split": s.split,
        "seed": s.seed,
        "family_arg": s.family,
        # One world's own distance, so the record regenerates it alone (worlds are seeded per
        # index: the same world whether its batch cycled distances or not).
        "goal_distance_arg": s.world_goal_distance(int(ep.worlds.index[i])),
        "size_m": s.size_m,
        "start": [float(v) for v in ep.starts[i]],
        "goal": [float(v) for v in ep.goals[i]],
    }


def write_results(out_dir, ep: Episodes, results, *, frames=8, max_pictures=None, extra=None):
    """Writes out_dir/results.json (JSON-safe scalars, one object per world, in order; written
    last) and per world out_dir/world_<index>/: episode.json, graph.npz (graph.save_graph),
    trajectory.npy (exploration, [T, 3]), nav_trajectory.npy, and for the first max_pictures
    worlds (None: all) map.png (viz.save_episode_map) and camera_strip.png (`frames` frames per
    route).

    extra: optional dict written as out_dir/config.json. Returns the list of JSON objects.
    """
    import json
    from pathlib import Path

    from recon_jax import graph as G
    from recon_jax import jsonsafe, viz

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows, arrays = zip(*(json_ready(r) for r in results), strict=True)
    if extra is not None:
        (out / "config.json").write_text(jsonsafe.dumps(extra, indent=1))
    n_pic = len(rows) if max_pictures is None else min(len(rows), max(0, max_pictures))
    goal_imgs = render_at(ep.env, ep.goals) if n_pic else None
    strips = {}
    for name in ("trajectory", "nav_trajectory"):
        if n_pic and name in arrays[0]:
            strips[name] = route_frames(ep.env, [a[name] for a in arrays], frames)
    for i, (row, arr) in enumerate(zip(rows, arrays, strict=True)):
        d = out / f"world_{row['world']}"
        d.mkdir(exist_ok=True)
        (d / "episode.json").write_text(json.dumps(world_record(ep, i), indent=1))
        if "graph" in arr:
            G.save_graph(d / "graph.npz", arr["graph"])
        for name in ("trajectory", "nav_trajectory"):
            if name in arr:
                np.save(d / f"{name}.npy", np.asarray(arr[name], np.float32))
        if i >= n_pic:
            continue
        viz.save_episode_map(
            d / "map.png", ep.worlds, i, goal_image=goal_imgs[i],
            explore_traj=arr.get("trajectory"), nav_traj=arr.get("nav_trajectory"),
            graph=arr.get("graph"), result=row,
        )  # fmt: skip
        labels = {"trajectory": "exploration route", "nav_trajectory": "navigation route"}
        viz.save_camera_strip(
            d / "camera_strip.png",
            [(labels[k], v[i]) for k, v in strips.items()],
            goal_image=goal_imgs[i],
        )
    # Last, so that its presence means the run finished (`recon explore --devices` resumes on it).
    (out / "results.json").write_text(json.dumps(list(rows), indent=1))
    return list(rows)
