"""Shared pieces of the experiment scripts (table1.py, table2.py, coverage.py, nonstationary.py).

- Flags shared by every script (`add_run_args`) and their checks.
- Resumable chunked results (`ChunkStore`): the work is split into chunks (a batch of worlds,
  for one method and goal distance where that applies); a finished chunk is one JSON file under
  OUT/chunks/, written atomically with the settings it ran with. A rerun skips chunks whose
  file exists, refuses (UserError) when their settings differ from the current flags, and
  rebuilds the final outputs from all chunk files.
- Episodes: `chunk_episodes` wraps recon_jax.episodes.build_episodes (worlds + batched env +
  true maps) and keeps the last one, so that several methods of one chunk (and, in the tests,
  several scripts on the same worlds) share one env and its compiled functions.
- Statistics: percentile bootstrap confidence intervals (`bootstrap_ci`), mm:ss formatting.
- The per-environment chart of the tables; their driver is tables.py.
"""

from __future__ import annotations

import json
import math
import os
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # run as `python experiments/x.py` from anywhere
    sys.path.insert(0, str(REPO))

from recon_jax import jsonsafe  # noqa: E402
from recon_jax.errors import UserError  # noqa: E402
from recon_jax.metrics import bootstrap_ci  # noqa: E402  (also imported from here by the scripts)

# Maps handed to the methods for T* and coverage: 0.5 m cells (T* on the whole 100 m map costs
# ~0.35 s per world instead of ~1.9 s at 0.25 m; the lattice planner's T* differs by < 1%).
MAP_RESOLUTION_M = 0.5
# *_goal_time_s: the time to reach the goal, a failure counting as the time limit (the paper's
# time columns; metrics.episode_metrics); *_time_s: how long each run took, false stops included
METRICS = ("exploration_time_s", "navigation_time_s", "explore_goal_time_s", "nav_goal_time_s",
           "sct", "success", "explore_success", "found_within_20min")  # fmt: skip
# Issue 4's target: goals found while exploring within 20 simulated minutes.
TARGET_S = 20 * 60.0


def with_target(row: dict) -> dict:
    """The row plus found_within_20min (exploration reached the goal by TARGET_S)."""
    t = row.get("exploration_time_s")
    found = bool(row.get("explore_success")) and t is not None and t <= TARGET_S
    return {**row, "found_within_20min": found}


# -- flags ------------------------------------------------------------------------------------
def add_run_args(p, *, worlds: int, explore: bool = True, minutes: float = 30.0) -> None:
    p.add_argument("--checkpoint", required=True, help="model checkpoint (workdir or step dir)")
    p.add_argument("--out", required=True, help="output directory (chunks/ keeps the progress)")
    p.add_argument(
        "--worlds", type=int, default=worlds,
        help=f"worlds per chunk, run together in one batched env (default {worlds})",
    )  # fmt: skip
    p.add_argument("--split", default="heldout", help="scene split (default heldout)")
    p.add_argument("--family", default=None, help="scene family (default: cycle the split's)")
    p.add_argument("--seed", type=int, default=0, help="world and policy seed")
    p.add_argument("--size-m", type=float, default=None, help="map side in m (default 100)")
    p.add_argument("--horizon-s", type=float, default=5.0, help="subgoal horizon H (s)")
    if explore:
        p.add_argument(
            "--max-minutes", type=float, default=minutes,
            help=f"exploration time limit in simulated minutes (default {minutes:g})",
        )  # fmt: skip
        p.add_argument("--nav-max-minutes", type=float, default=5.0, help="navigation limit")
        p.add_argument("--no-finetune", action="store_true", help="no fine-tuning (Eq. 2)")
        p.add_argument(
            "--feasible-max-steps", type=float, default=math.inf,
            help="goal also infeasible when predicted >= this many steps away "
            "(ExploreConfig.feasible_max_steps; default inf: off, the paper's test alone)",
        )  # fmt: skip
        p.add_argument(
            "--stop-confirm-steps", type=float, default=1.0,
            help="exploration stops once the stop test passed this many control steps in a "
            "row (ExploreConfig.stop_confirm_steps; default 1: the paper)",
        )  # fmt: skip


def check_run_args(args) -> None:
    if args.worlds < 1:
        raise UserError(f"--worlds: need at least 1 world per chunk, got {args.worlds}")
    if args.seed < 0:
        raise UserError(f"--seed: must be >= 0, got {args.seed}")
    h = args.horizon_s
    if not (math.isfinite(h) and 0 < h <= 60):
        raise UserError(f"--horizon-s: must be in (0, 60] s, got {h}")
    fmax = getattr(args, "feasible_max_steps", math.inf)
    if not fmax > 0:
        raise UserError(f"--feasible-max-steps: must be > 0 steps, got {fmax}")
    confirm = getattr(args, "stop_confirm_steps", 1.0)
    if not (math.isfinite(confirm) and confirm >= 1):
        raise UserError(f"--stop-confirm-steps: must be >= 1 step, got {confirm}")
    for flag in ("max_minutes", "nav_max_minutes"):
        v = getattr(args, flag, None)
        if v is not None and not (math.isfinite(v) and v * 60 >= h):
            raise UserError(f"--{flag.replace('_', '-')}: must cover one horizon ({h} s), got {v}")


def floats(text: str, flag: str) -> list[float]:
    try:
        vals = [float(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise UserError(f"{flag}: expected comma-separated numbers, got {text!r}") from None
    if not vals or not all(math.isfinite(v) and v > 0 for v in vals):
        raise UserError(f"{flag}: expected positive numbers, got {text!r}")
    return vals


def auto_size_m(args, goal_distances=()) -> float:
    """--size-m, else the smallest map >= 100 m that fits the longest goal distance
    (episodes.min_map_size_m)."""
    if args.size_m is not None:
        return float(args.size_m)
    longest = max(goal_distances, default=0.0)
    from recon_jax.episodes import min_map_size_m  # imports JAX: not at common's import

    return float(max(100.0, min_map_size_m(longest)))


def device_line() -> str:
    import jax

    d = jax.devices()[0]
    return f"{jax.default_backend()} ({d.device_kind}, {jax.device_count()} device(s))"


def say(tag: str, msg: str) -> None:
    print(f"[{tag}] {msg}", flush=True)


def entry(main) -> None:
    """`sys.exit(main())` with a UserError as one line on stderr and exit status 2."""
    try:
        sys.exit(main())
    except UserError as e:
        sys.stderr.write(f"{Path(sys.argv[0]).name}: error: {e}\n")
        sys.exit(2)


# -- resumable chunks --------------------------------------------------------------------------
# JSON-safe copy of nested results: numpy scalars/arrays to Python, non-finite to None
plain = jsonsafe.plain


def write_json(path: Path, data) -> None:
    """Atomic write (temp file + rename): a killed run never leaves half a file."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(plain(data), indent=1))
    os.replace(tmp, path)


# Settings recorded only since 2026-12-24: a chunk written before holds none of them, and is
# compared on the others (as then).
LATE_SETTINGS = ("checkpoint_step", "vanilla_checkpoint", "goal_distances")


class ChunkStore:
    """OUT/chunks/<name>.json per finished chunk, each holding the settings it ran with."""

    def __init__(self, out, settings: dict):
        self.dir = Path(out) / "chunks"
        self.dir.mkdir(parents=True, exist_ok=True)
        self.settings = plain(settings)

    def path(self, name: str) -> Path:
        return self.dir / f"{name}.json"

    def load(self, name: str) -> dict | None:
        """The chunk's payload, or None when it has not finished yet."""
        path = self.path(name)
        if not path.exists():
            return None
        try:
            data = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise UserError(f"{path}: unreadable chunk result ({e}); delete it to rerun") from None
        if not isinstance(data, dict) or "settings" not in data or "payload" not in data:
            raise UserError(f"{path}: not a chunk result (no settings/payload); delete it")
        diff = sorted(
            k for k in set(data["settings"]) | set(self.settings)
            if data["settings"].get(k) != self.settings.get(k)
            and not (k in LATE_SETTINGS and k not in data["settings"])
        )  # fmt: skip
        if diff:
            k = diff[0]
            raise UserError(
                f"{path}: ran with {k}={data['settings'].get(k)!r}, now {k}="
                f"{self.settings.get(k)!r}; use another --out or the same flags"
            )
        return data["payload"]

    def save(self, name: str, payload: dict) -> None:
        write_json(self.path(name), {"settings": self.settings, "payload": payload})


def checkpoint_step(path) -> str:
    """The step directory a checkpoint path resolves to, as checkpoint_setting writes paths."""
    from recon_jax.checkpoint import resolve_step_dir

    return checkpoint_setting(resolve_step_dir(path))


def checkpoint_setting(path) -> str:
    """The checkpoint as a chunk setting: relative to the working directory when inside it, so
    a run resumes from a copy of the repository elsewhere (a fresh GPU machine), else absolute."""
    p = Path(path).resolve()
    try:
        return str(p.relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(p)


def chunk_ranges(total: int, per_chunk: int) -> list[range]:
    """World index ranges of each chunk: [0, W), [W, 2W), ... (the last may be shorter)."""
    return [range(s, min(s + per_chunk, total)) for s in range(0, total, per_chunk)]


# -- episodes ----------------------------------------------------------------------------------
_LAST_EPISODES: dict = {}


def chunk_episodes(spec, idx, image_size, *, render_depth: bool = False):
    """episodes.build_episodes for the worlds `idx` of `spec` (the same worlds a full batch
    holds). The last result is kept: methods of one chunk share its env, so every jitted
    function compiles once per env (explore_run.env_jit caches them on the env object)."""
    from recon_jax import episodes

    key = (spec, tuple(idx), tuple(image_size), bool(render_depth))
    if key not in _LAST_EPISODES:
        _LAST_EPISODES.clear()  # one env at a time: each holds a render context
        overrides = {"render_depth": True} if render_depth else None
        _LAST_EPISODES[key] = episodes.build_episodes(
            spec, tuple(image_size), only=list(idx), env_overrides=overrides
        )
    return _LAST_EPISODES[key]


def method_maps(ep) -> list:
    """Per-world (occupancy, origin, resolution) true maps at MAP_RESOLUTION_M."""
    from recon_jax.sim.scenes import occupancy_grid

    occ, origin, res = occupancy_grid(ep.worlds, MAP_RESOLUTION_M)
    return [(occ[i], np.asarray(origin), res) for i in range(ep.num_worlds)]


def explore_config(ep, args, **overrides):
    """ExploreConfig of the flags, with the env's rate and limits, and one graph slot per
    exploration cycle (+ the start): the graph can never overflow within the time limit."""
    import dataclasses

    cfg = ep.explore_config(
        horizon_s=args.horizon_s,
        time_limit_s=60.0 * args.max_minutes,
        nav_time_limit_s=60.0 * args.nav_max_minutes,
        finetune=not args.no_finetune,
        feasible_max_steps=getattr(args, "feasible_max_steps", math.inf),
        stop_confirm_steps=getattr(args, "stop_confirm_steps", 1.0),
        **overrides,
    )
    return dataclasses.replace(cfg, capacity=cfg.max_cycles + 1)


def explore_settings(args) -> dict:
    """The exploration flags a chunk's results depend on beyond the common ones, for its
    settings record: feasible_max_steps and stop_confirm_steps only when set (JSON has no
    infinity, and chunks written before the flags existed ran with their defaults)."""
    fmax = getattr(args, "feasible_max_steps", math.inf)
    confirm = getattr(args, "stop_confirm_steps", 1.0)
    out = {"feasible_max_steps": fmax} if math.isfinite(fmax) else {}
    return {**out, "stop_confirm_steps": confirm} if confirm != 1.0 else out


def load_agent(checkpoint):
    """(AgentModel, ModelConfig) of a checkpoint directory."""
    from recon_jax import agent_model as am
    from recon_jax import checkpoint as ckpt

    model, mcfg = ckpt.load_model(checkpoint)
    return am.split_model(model), mcfg


# -- statistics --------------------------------------------------------------------------------
# bootstrap_ci lives in recon_jax.metrics (recon sweep uses it too) and is imported above.


def summarize(rows: list[dict], keys=METRICS) -> dict:
    """{"n": count, key: {"mean", "lo", "hi"}} with 95% bootstrap CIs (booleans as 0/1)."""
    out = {"n": len(rows)}
    for k in keys:
        vals = [float(r[k]) for r in rows if r.get(k) is not None]
        mean, lo, hi = bootstrap_ci(vals)
        out[k] = {"mean": mean, "lo": lo, "hi": hi}
    return out


def mmss(seconds, decimals: int = 0) -> str:
    """594 -> "09:54", (25.8, 1) -> "00:25.8" (the paper's tables)."""
    if seconds is None or not math.isfinite(seconds):
        return "-"
    m, s = divmod(round(float(seconds), decimals), 60)
    sec = f"{s:0{3 + decimals}.{decimals}f}" if decimals else f"{int(s):02d}"
    return f"{int(m):02d}:{sec}"


def fmt_ci(entry: dict, kind: str) -> str:
    """'mean [lo, hi]' of a summarize() entry; kind "time" (mm:ss) or "frac"."""
    f = (lambda v: mmss(v)) if kind == "time" else (lambda v: "-" if math.isnan(v) else f"{v:.2f}")
    return f"{f(entry['mean'])} [{f(entry['lo'])}, {f(entry['hi'])}]"


# -- plots -------------------------------------------------------------------------------------
def pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def per_env_chart(rows: list[dict], methods: list[str], path, title: str) -> None:
    """Per-family grouped bars (like the paper's appendix figure): mean exploration time
    (left) and navigation time (right) per method. Each bar stacks the share of successful
    episodes (solid) and of failed ones (hatched: exploration / navigation did not reach the
    goal, counted at the time they stopped or hit the limit)."""
    plt = pyplot()
    fams = sorted({r["family"] for r in rows})
    fig, axes = plt.subplots(1, 2, figsize=(max(8, 1.6 * len(fams) * 2), 4.5), squeeze=False)
    width = 0.8 / max(1, len(methods))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    panels = (("exploration_time_s", "explore_success", "exploration time (min)"),
              ("navigation_time_s", "success", "navigation time (s)"))  # fmt: skip
    for ax, (key, ok_key, label) in zip(axes[0], panels, strict=True):
        scale = 60.0 if key == "exploration_time_s" else 1.0
        for j, m in enumerate(methods):
            for f_i, fam in enumerate(fams):
                mine = [r for r in rows if r["method"] == m and r["family"] == fam]
                if not mine:
                    continue
                n = len(mine)
                good = sum(r[key] for r in mine if r[ok_key]) / n / scale
                bad = sum(r[key] for r in mine if not r[ok_key]) / n / scale
                x = f_i + (j - (len(methods) - 1) / 2) * width
                c = colors[j % len(colors)]
                ax.bar(x, good, width, color=c, label=m if f_i == 0 else None)
                ax.bar(x, bad, width, bottom=good, color="white", edgecolor=c, hatch="///")
        ax.set_xticks(range(len(fams)), fams, rotation=30, ha="right")
        ax.set_ylabel(label)
        ax.set_ylim(bottom=0)
    axes[0, 0].legend(fontsize=7)
    fig.suptitle(f"{title} (hatched: failed episodes)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
