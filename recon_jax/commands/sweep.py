"""`recon sweep`: a grid of exploration settings x methods over batched sim worlds.

Vectorisation: delta1, delta2, eps, feasible_max_steps, stop_confirm_steps and
look_trigger_steps are TRACED
(ExploreParams): every grid point of them gets its own copy of the worlds in ONE batched env
(per-world [N] params), so a whole (method, beta, H) group runs as one compiled program. beta
is traced too but fine-tuning shares one model across the batch, so each beta is its own run
(no recompile).
H (horizon_s) sets array shapes (static): each value recompiles. Grid points batched together
also share the fine-tuned weights, as worlds already do.

Output: OUT/sweep.json ({"points": {key: {...settings, "results": [...], "mean": {...}}}}) and
OUT/sweep.png (goals found while exploring, navigation success, SCT and exploration time
against each swept parameter, with 95% bootstrap intervals) and OUT/sweep.md (a row per point:
how its explorations ended, navigation success, SCT, exploration time). Resumable: a group
whose points are all in sweep.json is skipped; the file is rewritten atomically after every
group.
"""

from __future__ import annotations

import itertools
import json
import math
import os
from pathlib import Path

from recon_jax import jsonsafe


def add_parser(subparsers):
    p = subparsers.add_parser("sweep", help="sweep exploration settings and methods in sim")
    p.add_argument("--checkpoint", required=True, help="model checkpoint (workdir or step dir)")
    p.add_argument("--vanilla-checkpoint", help="no-bottleneck model for vanilla_sampling")
    p.add_argument("--out", required=True)
    p.add_argument("--worlds", type=int, default=4)
    p.add_argument("--family", default=None)
    p.add_argument("--split", default="heldout")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--goal-distance", type=float, default=None, help="metres (default: random)")
    p.add_argument("--size-m", type=float, default=100.0)
    p.add_argument("--delta1", default="4")
    p.add_argument("--delta2", default="15")
    p.add_argument("--eps", default="0.01")
    p.add_argument(
        "--feasible-max-steps", default="inf",
        help="goal also infeasible when predicted >= this many steps away (inf: off, the paper)",
    )  # fmt: skip
    p.add_argument(
        "--stop-confirm-steps", default="1",
        help="control steps in a row the stop test must pass before exploration stops "
        "(ExploreConfig.stop_confirm_steps; 1: the paper)",
    )  # fmt: skip
    p.add_argument(
        "--look-trigger-steps", default="0",
        help="turn in place when the goal seems nearer than this many steps "
        "(ExploreConfig.look_trigger_steps; 0: off, the paper)",
    )  # fmt: skip
    p.add_argument("--beta", default="0.01", help="fine-tuning KL weight (ExploreConfig.beta)")
    p.add_argument("--horizon-s", default="5")
    p.add_argument("--methods", default="recon")
    p.add_argument("--time-limit-s", type=float, default=1200.0)
    p.add_argument("--nav-time-limit-s", type=float, default=300.0)
    p.add_argument("--no-finetune", action="store_true")
    p.set_defaults(func=run)
    return p


TRACED = (
    "delta1",
    "delta2",
    "eps",
    "feasible_max_steps",
    "stop_confirm_steps",
    "look_trigger_steps",
)
# Settings that appear in a point's key only away from their default, so sweep.json files
# written before they existed resume with the same keys.
KEY_DEFAULTS = {
    "feasible_max_steps": math.inf,
    "stop_confirm_steps": 1.0,
    "look_trigger_steps": 0.0,
}
OUTER = ("beta", "horizon_s")
METRICS = (
    "success",
    "sct",
    "exploration_time_s",
    "navigation_time_s",
    "explore_goal_time_s",
    "nav_goal_time_s",
    "explore_success",
    "closest_approach_m",
)


def floats(text: str, flag: str) -> list[float]:
    from recon_jax.errors import UserError

    try:
        vals = [float(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise UserError(f"--{flag}: expected comma-separated numbers, got {text!r}") from None
    if not vals:
        raise UserError(f"--{flag}: no values")
    return vals


def check_values(args, grid) -> None:
    """UserError for settings no exploration can run with, before anything is loaded (the
    rules of `recon explore`'s flags)."""
    from recon_jax.errors import UserError

    def bad(flag, values, ok, rule):
        if not all(math.isfinite(v) and ok(v) for v in values):
            raise UserError(
                f"--{flag}: must be {rule}, got {getattr(args, flag.replace('-', '_'))}"
            )

    if args.worlds < 1:
        raise UserError(f"--worlds: need at least 1 world, got {args.worlds}")
    bad("horizon-s", grid["horizon_s"], lambda v: 0 < v <= 60, "in (0, 60] s")
    horizon = max(grid["horizon_s"])
    bad(
        "time-limit-s",
        [args.time_limit_s],
        lambda v: v >= horizon,
        f"at least --horizon-s ({horizon:g} s)",
    )
    bad("nav-time-limit-s", [args.nav_time_limit_s], lambda v: v >= horizon,
        f"at least --horizon-s ({horizon:g} s)")  # fmt: skip
    for flag in ("delta1", "delta2"):
        bad(flag, grid[flag], lambda v: v > 0, "finite numbers > 0 steps")
    bad("eps", grid["eps"], lambda v: 0 <= v <= 1, "probabilities in [0, 1]")
    bad("beta", grid["beta"], lambda v: v >= 0, "finite numbers >= 0")
    bad("size-m", [args.size_m], lambda v: v >= 30, ">= 30 m")


def point_key(method: str, setting: dict) -> str:
    parts = [f"{k}={_setting(setting, k):g}" for k in TRACED + OUTER
             if not (k in KEY_DEFAULTS and _setting(setting, k) == KEY_DEFAULTS[k])]  # fmt: skip
    return ",".join([f"method={method}", *parts])


def _value(v) -> float:
    """A setting as a float: sweep.json stores an infinite setting (feasible_max_steps off) as
    null, since JSON has no infinity."""
    return math.inf if v is None else float(v)


def _setting(point: dict, k: str) -> float:
    """A stored point's setting k; a point written before k existed ran with its default."""
    return _value(point[k]) if k in point else KEY_DEFAULTS[k]


def _stored(v: float):
    return v if math.isfinite(v) else None


def groups(methods, grid: dict[str, list[float]]):
    """[(method, outer setting, [traced settings])]: one batched run per entry. A traced
    setting of KEY_DEFAULTS missing from grid takes its default."""
    grid = {**{k: [v] for k, v in KEY_DEFAULTS.items()}, **grid}
    traced = [
        dict(zip(TRACED, v, strict=True)) for v in itertools.product(*(grid[k] for k in TRACED))
    ]
    out = []
    for m in methods:
        for ov in itertools.product(*(grid[k] for k in OUTER)):
            outer = dict(zip(OUTER, ov, strict=True))
            out.append((m, outer, [{**t, **outer} for t in traced]))
    return out


def load(path: Path) -> dict:
    if not path.exists():
        return {"points": {}}
    from recon_jax.errors import UserError

    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise UserError(f"{path}: unreadable sweep results ({e})") from None
    if not isinstance(data, dict) or not isinstance(data.get("points"), dict):
        raise UserError(f"{path}: not a sweep.json (no 'points' object)")
    return data


# What a point's key leaves out: the run's worlds, model and limits. A resumed sweep with
# other values would skip its points as done and show the old results as the new ones.
RUN_FLAGS = ("worlds", "family", "split", "seed", "goal_distance", "size_m", "time_limit_s",
             "nav_time_limit_s", "no_finetune")  # fmt: skip


def run_settings(args) -> dict:
    """The settings every point of a sweep.json shares (flags, and the checkpoints' resolved
    step directories: a workdir trained further is another model)."""
    from recon_jax import checkpoint as ckpt

    models = {"checkpoint": str(ckpt.resolve_step_dir(args.checkpoint))}
    if args.vanilla_checkpoint:
        models["vanilla_checkpoint"] = str(ckpt.resolve_step_dir(args.vanilla_checkpoint))
    return jsonsafe.plain({**{k: getattr(args, k) for k in RUN_FLAGS}, **models})


def check_run(path: Path, data: dict, run: dict) -> None:
    """Records run in data; UserError when data's points were made with other run settings.
    A vanilla checkpoint may be added later (a sweep of more methods into the same OUT)."""
    from recon_jax.errors import UserError

    old = data.get("run")
    if old is None:
        if data["points"]:  # written before the record existed: nothing to compare
            print(f"{path}: no run settings recorded; taking this run's", flush=True)
        data["run"] = run
        return
    changed = [f"{k} {old.get(k)!r} -> {v!r}" for k, v in run.items()
               if old.get(k) != v and not (k == "vanilla_checkpoint" and k not in old)]  # fmt: skip
    if changed:
        raise UserError(f"{path}: its points were run with other settings ({', '.join(changed)}); "
                        "use a new --out")  # fmt: skip
    data["run"] = {**old, **run}


def save(path: Path, data: dict) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(jsonsafe.dumps(data, indent=1, sort_keys=True))
    os.replace(tmp, path)


def mean_row(rows: list[dict]) -> dict:
    import numpy as np

    return {k: float(np.mean([float(r[k]) for r in rows])) for k in METRICS if k in rows[0]}


def swept_keys(grid: dict) -> list[str]:
    return [k for k in TRACED + OUTER if len(grid.get(k, ())) > 1] or ["delta1"]


def table(data: dict, grid: dict) -> str:
    """sweep.md: one row per point of this grid (method and the swept settings), with how its
    explorations ended (metrics.episode_end: found / false stop / passed / near / far, counts
    of n worlds), navigation success, mean SCT and mean exploration time."""
    from recon_jax.metrics import EPISODE_ENDS, episode_end

    swept = swept_keys(grid)
    # expl. time: the mean time to find the goal, a failure counting as the time limit (a
    # false stop does not find the goal sooner)
    head = ["method", *swept, "n", *EPISODE_ENDS, "nav. success", "SCT", "expl. time (s)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for p in sorted(data["points"].values(),
                    key=lambda p: (p["method"], *(_setting(p, k) for k in swept))):  # fmt: skip
        if any(_setting(p, k) not in grid[k] for k in swept if k in grid):
            continue  # a point of an earlier sweep into the same OUT
        rows = p.get("results") or []
        ends = [episode_end(r) for r in rows]
        cells = [p["method"], *(f"{_setting(p, k):g}" for k in swept), str(len(rows)),
                 *(str(ends.count(e)) for e in EPISODE_ENDS),
                 f"{sum(bool(r['success']) for r in rows)}/{len(rows)}",
                 f"{p['mean']['sct']:.3f}", f"{_goal_time(p['mean']):.1f}"]  # fmt: skip
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _goal_time(mean: dict) -> float:
    """A point's mean time to find the goal while exploring (failures at the time limit:
    metrics.episode_metrics' goal_time_s); NaN for points saved before it was recorded."""
    return float(mean.get("explore_goal_time_s", float("nan")))


def _ci95(values: list[float]) -> tuple[float, float]:
    """95% percentile bootstrap interval of the mean (metrics.bootstrap_ci, fixed seed: the
    same file gives the same picture)."""
    from recon_jax.metrics import bootstrap_ci

    return bootstrap_ci(values)[1:]


def plot(data: dict, grid: dict, path: Path) -> None:
    """Each metric against each swept setting, pooled over the other settings (the worlds of
    every point with that value), with 95% bootstrap intervals where the points keep their
    per-world results. A setting spanning 20x or more is drawn on a log axis."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    swept = swept_keys(grid)
    pts = list(data["points"].values())
    # the time to find the goal (failures at the limit); points of a sweep.json written before
    # it was recorded have only each run's own length
    timed = all("explore_goal_time_s" in p["mean"] for p in pts)
    shown = ("explore_success", "success", "sct",
             "explore_goal_time_s" if timed else "exploration_time_s")  # fmt: skip
    fig, axes = plt.subplots(len(shown), len(swept), figsize=(4 * len(swept), 11), squeeze=False)
    for j, k in enumerate(swept):
        for method in sorted({p["method"] for p in pts}):
            mine = sorted((p for p in pts if p["method"] == method), key=lambda p: _setting(p, k))
            xs = sorted({_setting(p, k) for p in mine})
            # An infinite setting (a test switched off) has no place on a number line: then
            # the values are evenly spaced and labelled.
            at = xs if all(map(math.isfinite, xs)) else list(range(len(xs)))
            for i, metric in enumerate(shown):
                ys = [sum(p["mean"][metric] for p in mine if _setting(p, k) == x)
                      / sum(1 for p in mine if _setting(p, k) == x) for x in xs]  # fmt: skip
                pooled = [[float(r[metric]) for p in mine if _setting(p, k) == x
                           for r in p.get("results") or []] for x in xs]  # fmt: skip
                if all(pooled):
                    lo, hi = zip(*(_ci95(v) for v in pooled), strict=True)
                    err = [[y - a for y, a in zip(ys, lo, strict=True)],
                           [b - y for y, b in zip(ys, hi, strict=True)]]  # fmt: skip
                    axes[i, j].errorbar(at, ys, yerr=err, fmt="o-", capsize=3, label=method)
                else:
                    axes[i, j].plot(at, ys, "o-", label=method)
                if at is not xs:
                    axes[i, j].set_xticks(at, [f"{x:g}" for x in xs])
                elif min(xs) > 0 and max(xs) >= 20 * min(xs):
                    axes[i, j].set_xscale("log")
                axes[i, j].set_xlabel(k)
                axes[i, j].set_ylabel(metric)
    axes[0, 0].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def run(args) -> int:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from recon_jax import agent_model as am
    from recon_jax import baselines as B
    from recon_jax import checkpoint as ckpt
    from recon_jax import episodes
    from recon_jax.errors import UserError
    from recon_jax.explore import ExploreConfig
    from recon_jax.sim import scenes
    from recon_jax.sim.env import BatchedEnv, EnvConfig

    methods = B.parse_methods(args.methods)
    grid = {k: floats(getattr(args, k), k.replace("_", "-")) for k in TRACED + OUTER}
    if any(not v > 0 for v in grid["feasible_max_steps"]):
        raise UserError(f"--feasible-max-steps: must be > 0 steps, got {args.feasible_max_steps}")
    if any(not (v >= 1 and math.isfinite(v)) for v in grid["stop_confirm_steps"]):
        raise UserError(f"--stop-confirm-steps: must be >= 1 step, got {args.stop_confirm_steps}")
    if any(not (v >= 0 and math.isfinite(v)) for v in grid["look_trigger_steps"]):
        raise UserError(f"--look-trigger-steps: must be >= 0 steps, got {args.look_trigger_steps}")
    check_values(args, grid)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "sweep.json"
    data = load(path)
    check_run(path, data, run_settings(args))
    model, mcfg = ckpt.load_model(args.checkpoint)[:2]
    agents = {True: am.split_model(model)}
    if any(not m.bottleneck for m in methods):
        if not args.vanilla_checkpoint:
            raise UserError("--methods vanilla_sampling needs --vanilla-checkpoint")
        agents[False] = am.split_model(ckpt.load_model(args.vanilla_checkpoint)[0])
    worlds = scenes.generate_worlds(args.worlds, family=args.family, split=args.split,
                                    seed=args.seed, size_m=args.size_m,
                                    goal_distance_m=args.goal_distance)  # fmt: skip
    n_pts = len(groups(methods[:1], {**grid, **{k: grid[k][:1] for k in OUTER}})[0][2])
    rep = worlds.take(list(range(args.worlds)) * n_pts)
    occ, origin, res = scenes.occupancy_grid(rep, resolution_m=0.5)
    maps = [(occ[i], origin, res) for i in range(rep.num_worlds)]
    env_cfg = EnvConfig(num_worlds=rep.num_worlds, image_width=mcfg.image_width,
                        image_height=mcfg.image_height,
                        render_depth=any(m.name == "ans" for m in methods))  # fmt: skip
    env = BatchedEnv(env_cfg, rep)
    for method, outer, pts in groups(methods, grid):
        keys = [point_key(method.name, s) for s in pts]
        if all(k in data["points"] for k in keys):
            print(f"skip {method.name} {outer} (done)")
            continue
        cfg = ExploreConfig.from_env(env_cfg, horizon_s=outer["horizon_s"], beta=outer["beta"],
                                     time_limit_s=args.time_limit_s,
                                     nav_time_limit_s=args.nav_time_limit_s,
                                     finetune=not args.no_finetune)  # fmt: skip
        vals = {k: jnp.asarray([s[k] for s in pts], jnp.float32) for k in TRACED}
        params = cfg.params().replace(**{k: jnp.repeat(v, args.worlds) for k, v in vals.items()})
        print(f"{method.name} {outer}: {len(pts)} settings x {args.worlds} worlds", flush=True)
        log = episodes.progress_log(cfg, rep.num_worlds, lambda line: print(line, flush=True), 10.0)
        opts = {"worlds": list(rep.index), "families": list(rep.family), "progress": log}
        res_all = method.run(env, agents[method.bottleneck], cfg, jax.random.key(args.seed),
                             rep.start, rep.goal, maps, params=params, options=opts)  # fmt: skip
        for j, (k, s) in enumerate(zip(keys, pts, strict=True)):
            rows = [B.summary_row(r) for r in res_all[j * args.worlds : (j + 1) * args.worlds]]
            rows = [{kk: (v.item() if isinstance(v, np.generic) else v) for kk, v in r.items()}
                    for r in rows]  # fmt: skip
            stored = {kk: _stored(v) for kk, v in s.items()}
            data["points"][k] = {"method": method.name, **stored, "results": rows,
                                 "mean": mean_row(rows)}  # fmt: skip
            print(k, data["points"][k]["mean"])
        save(path, data)
    plot(data, grid, out / "sweep.png")
    md = table(data, grid)
    (out / "sweep.md").write_text(md)
    print(md, end="")
    print(f"wrote {path}, {out / 'sweep.md'} and {out / 'sweep.png'}")
    return 0
