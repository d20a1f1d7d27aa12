"""`recon explore`: RECON exploration (Alg. 1) then navigation (Alg. 2) in N simulated worlds.

Writes OUT/results.json (one object per world), OUT/config.json, OUT/world_<i>/ (episode.json,
graph.npz, trajectory.npy, nav_trajectory.npy, map.png, camera_strip.png) and prints a table.
`--devices D` runs the same sweep as D child processes, one per GPU (`--shard k/D`), and merges
their outputs into the same layout (recon_jax/sharded.py).
"""

from __future__ import annotations

import argparse
import contextlib
import math
import signal
from pathlib import Path


def add_world_args(p, *, split_default="heldout") -> None:
    """World-selection flags shared with `recon navigate`."""
    p.add_argument("--family", default=None, help="scene family (default: cycle the split's)")
    p.add_argument("--split", default=split_default, help="heldout | train")
    p.add_argument("--seed", type=int, default=None, help="world seed (default 0)")
    p.add_argument(
        "--goal-distance", type=float, default=None,
        help="start-goal distance in m (default: drawn from U(10, 0.4 * size))",
    )  # fmt: skip
    p.add_argument("--size-m", type=float, default=None, help="map side in m (default 100)")
    p.add_argument(
        "--horizon-s", type=float, default=None, help="subgoal horizon H in s (default 5)"
    )


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "explore",
        help="explore N simulated worlds with RECON, then navigate to the goal again",
        description="Alg. 1 (explore until the agent believes it reached the goal image) and "
        "Alg. 2 (reach it again from the start with the graph) on the batched MJX env.",
    )
    p.add_argument("--checkpoint", required=True, help="model checkpoint (workdir or step dir)")
    p.add_argument("--worlds", type=int, default=4, help="number of worlds (run together)")
    add_world_args(p)
    p.add_argument("--max-minutes", type=float, default=20.0, help="exploration time limit")
    p.add_argument("--nav-max-minutes", type=float, default=5.0, help="navigation time limit")
    p.add_argument("--no-finetune", action="store_true", help="no fine-tuning while exploring")
    p.add_argument(
        "--finetune-beta", type=float, default=None,
        help="KL weight of fine-tuning (default 0.01, the shipped models' pretraining beta; "
        "the paper: 1)",
    )  # fmt: skip
    p.add_argument(
        "--finetune-negatives", type=float, default=None,
        help="share of fine-tuning samples whose goal is another segment of the same world, "
        "labelled far (default 0.25; 0 = the paper's rule)",
    )  # fmt: skip
    p.add_argument(
        "--feasible-max-steps", type=float, default=None,
        help="goal also infeasible when predicted >= this many steps away (default: off, paper)",
    )  # fmt: skip
    p.add_argument(
        "--stop-confirm-steps", type=float, default=None,
        help="stop exploring only after the stop test passed this many control steps in a row "
        "(default 1: at the first pass, the paper)",
    )  # fmt: skip
    p.add_argument(
        "--look-trigger-steps", type=float, default=None,
        help="turn in place once, stop test on, when the goal is predicted under this many "
        "steps away but the stop test fails (default 0: off, the paper; RESULTS.md 3d)",
    )  # fmt: skip
    p.add_argument(
        "--goal-servo", action="store_true",
        help="re-encode an image subgoal's latent at every step (default: fixed, paper)",
    )  # fmt: skip
    p.add_argument(
        "--final-spin", action="store_true",
        help="navigation: turn in place once at the end of the plan, stop test on (default: off)",
    )  # fmt: skip
    p.add_argument(
        "--frontier-includes-current", action="store_true",
        help="LeastExploredNeighbor may pick the robot's own node (the paper's V_n; default: "
        "its neighbours only, ExploreConfig.frontier_includes_current)",
    )  # fmt: skip
    p.add_argument(
        "--nav-edges", choices=("all", "driven"), default="all",
        help="navigation plans over all edges (paper) or only those driven while exploring",
    )  # fmt: skip
    p.add_argument(
        "--delta1", type=float, default=None,
        help="stop / subgoal-reached threshold, predicted steps (default 4, paper)",
    )  # fmt: skip
    p.add_argument(
        "--edge-threshold", type=float, default=None,
        help="graph edges for predicted distances under this many steps (default 20)",
    )  # fmt: skip
    p.add_argument(
        "--capacity", type=int, default=None,
        help="graph slots per world (default: one per cycle in the time limit, + 1)",
    )  # fmt: skip
    p.add_argument(
        "--association-dtype", choices=("float32", "bfloat16"), default=None,
        help="compute dtype of the graph association (default float32; bfloat16: 1.32x the "
        "160x120 loop at half fill on an H100, within a tested tolerance, BENCHMARKS.md run 14)",
    )  # fmt: skip
    p.add_argument(
        "--association-shortlist", type=int, default=None, metavar="K",
        help="score each frame against K graph nodes only: the --association-recent added "
        "last, then the nearest by --association-descriptor (default: every node, the paper; "
        "ExploreConfig.association_shortlist, docs/BENCHMARKS.md)",
    )  # fmt: skip
    p.add_argument(
        "--association-descriptor", choices=("pixels", "decoder"), default=None,
        help="what the shortlist compares: 8 x 6 thumbnails (default) or the decoder's features",
    )  # fmt: skip
    p.add_argument(
        "--association-recent", type=int, default=None, metavar="R",
        help="of the shortlist's K, the nodes added last (default 0)",
    )  # fmt: skip
    p.add_argument("--frames", type=int, default=8, help="frames per route in camera_strip.png")
    p.add_argument(
        "--max-pictures", type=int, default=None, help="draw PNGs for the first N worlds only"
    )
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument(
        "--devices", type=int, default=None,
        help="split the worlds over D GPUs of this host: one child process per GPU "
        "(OUT/shards/k), results merged into OUT (see recon_jax/sharded.py)",
    )  # fmt: skip
    p.add_argument(
        "--shard", default=None, metavar="K/D",
        help="run only worlds i with i %% D == K (what each --devices child runs)",
    )  # fmt: skip
    p.set_defaults(func=run)


def world_spec(args, num_worlds, saved=None):
    """EpisodeSpec from the flags; unset flags fall back to `saved` (an episode.json), then
    to the defaults."""
    from recon_jax.episodes import EpisodeSpec

    saved = saved or {}

    def pick(flag, key, default):
        return flag if flag is not None else saved.get(key, default)

    spec = EpisodeSpec(
        num_worlds=num_worlds,
        family=pick(args.family, "family_arg", None),
        split=pick(args.split, "split", "heldout"),
        seed=pick(args.seed, "seed", 0),
        goal_distance_m=pick(args.goal_distance, "goal_distance_arg", None),
        size_m=pick(args.size_m, "size_m", 100.0),
    )
    spec.validate()
    return spec


@contextlib.contextmanager
def stop_on_interrupt(say):
    """Yields should_stop() for ER.run_exploration: the first Ctrl-C (SIGINT) asks the run to
    stop after the cycle in progress, so what was explored is written; a second one aborts at
    once. Outside the main thread (no signals there), or where SIGINT is ignored, should_stop
    is always False."""
    asked = []

    def handler(signum, frame):
        if asked:
            raise KeyboardInterrupt
        asked.append(True)
        say(
            "interrupt: stopping after this cycle to write what was explored "
            "(Ctrl-C again to abort)"
        )

    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:  # a script's background job
        yield lambda: False
        return
    try:
        previous = signal.signal(signal.SIGINT, handler)
    except ValueError:  # not the main thread
        yield lambda: False
        return
    try:
        yield lambda: bool(asked)
    finally:
        signal.signal(signal.SIGINT, previous)


def prepare_out(out) -> None:
    """Checks, before any work, that the output directory can be made and written: a run
    whose results could not be written would be lost at its end. Creates nothing (a run
    refused later for other input leaves no empty directory)."""
    import os

    from recon_jax.errors import UserError

    out = Path(out)
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out}: exists and is not a directory")
    base = out.absolute()
    while not base.exists():
        base = base.parent
    if not base.is_dir():
        raise UserError(f"--out {out}: {base} is not a directory")
    if not os.access(base, os.W_OK | os.X_OK):
        raise UserError(f"--out {out}: cannot write there ({base} is not writable)")


def check_common(args) -> float:
    """Validates flags shared by explore and navigate; returns the horizon in s."""
    from recon_jax.errors import UserError

    horizon = 5.0 if args.horizon_s is None else args.horizon_s
    if not (math.isfinite(horizon) and 0 < horizon <= 60):
        raise UserError(f"--horizon-s: must be in (0, 60] s, got {horizon}")
    if args.size_m is not None and not (math.isfinite(args.size_m) and args.size_m >= 30):
        raise UserError(f"--size-m: must be >= 30 m, got {args.size_m}")
    nav = args.nav_max_minutes
    if not (math.isfinite(nav) and nav * 60 >= horizon):
        raise UserError(f"--nav-max-minutes: must cover one horizon ({horizon} s), got {nav}")
    if not 1 <= args.frames <= 32:
        raise UserError(f"--frames: must be in 1..32, got {args.frames}")
    return horizon


def load_agent(checkpoint):
    """(AgentModel, ModelConfig) of a checkpoint; a bad directory is a UserError."""
    from recon_jax import agent_model as am
    from recon_jax.checkpoint import load_model

    model, mcfg = load_model(checkpoint)
    return am.split_model(model), mcfg


def refuse_late_fusion_shortlist(agent, shortlist, checkpoint, where) -> None:
    """UserError where association would shortlist (`where` asked for it) with a late-fusion
    model, whose cached node features the shortlist does not use (explore.node_cache)."""
    from recon_jax import agent_model as am
    from recon_jax.errors import UserError

    if shortlist and am.is_late_fusion(agent.acting()):
        raise UserError(
            f"{where}: the association shortlist is for early-fusion models, and {checkpoint} "
            "is late fusion (its cached node features already make association cheap)"
        )


def console():
    from rich.console import Console

    return Console(stderr=True, highlight=False)


def print_table(rows, title, *, explore=True, limit=64) -> None:
    """Per-world rows (results.json objects) and a mean row, as a rich table on stdout."""
    import numpy as np
    from rich.console import Console
    from rich.table import Table

    from recon_jax import metrics

    cols = [("world", "world", "{}"), ("family", "family", "{}"),
            ("goal_distance_m", "goal (m)", "{:.1f}"), ("success", "success", "{}")]  # fmt: skip
    if explore:
        # found: stopped at the goal while exploring; closest: how near exploration came to it
        cols += [("explore_success", "found", "{}"),
                 ("explore_goal_time_s", "explore (s)", "{:.1f}"),
                 ("closest_approach_m", "closest (m)", "{:.1f}"),
                 ("graph_nodes", "nodes", "{}")]  # fmt: skip
    # Times to reach the goal: a failure shows (and averages as) the time limit, so a false stop
    # does not look fast; results.json keeps each run's own length in *_time_s.
    cols += [("nav_goal_time_s", "navigate (s)", "{:.1f}"), ("sct", "SCT", "{:.2f}"),
             ("t_star_s", "T* (s)", "{:.1f}")]  # fmt: skip
    if explore and all("explore_success" in r for r in rows):  # metrics.episode_end
        cols.insert(5, ("end", "ended", "{}"))
        rows = [{**r, "end": metrics.episode_end(r)} for r in rows]
    table = Table(title=title)
    for _, name, _ in cols:
        table.add_column(name, justify="right")
    fmt = lambda f, v: "-" if v is None else f.format(v)  # noqa: E731
    for r in rows[:limit]:
        table.add_row(*(fmt(f, r.get(k)) for k, _, f in cols))
    if len(rows) > limit:
        table.add_row(f"... {len(rows) - limit} more", *[""] * (len(cols) - 1))
    mean = {}
    for k, _, f in cols[2:]:
        if k == "end":  # the false stops: the endings the found column does not show
            mean[k] = f"{sum(r['end'] == 'false stop' for r in rows)} false"
            continue
        vals = [float(r[k]) for r in rows if r.get(k) is not None]
        # a success rate, not a bool; a mean node count, not an int
        f = "{:.2f}" if k in ("success", "explore_success") else ("{:.1f}" if f == "{}" else f)
        mean[k] = fmt(f, float(np.mean(vals))) if vals else "-"
    table.add_section()
    table.add_row(f"mean ({len(rows)})", "", *(mean[k] for k, _, _ in cols[2:]), style="bold")
    import sys

    Console(width=None if sys.stdout.isatty() else 140).print(table)


def run(args: argparse.Namespace) -> int:
    import dataclasses

    from recon_jax import sharded
    from recon_jax.errors import UserError

    horizon = check_common(args)
    if args.worlds < 1:
        raise UserError(f"--worlds: need at least 1 world, got {args.worlds}")
    if not (math.isfinite(args.max_minutes) and args.max_minutes * 60 >= horizon):
        raise UserError(
            f"--max-minutes: must cover one horizon ({horizon} s), got {args.max_minutes}"
        )
    if args.capacity is not None and args.capacity < 2:
        raise UserError(f"--capacity: need at least 2 graph slots, got {args.capacity}")
    if args.max_pictures is not None and args.max_pictures < 0:
        raise UserError(f"--max-pictures: must be >= 0, got {args.max_pictures}")
    prepare_out(args.out)
    if args.devices is not None:
        if args.shard is not None:
            raise UserError("--devices: starts its own --shard children; pass one of the two")
        if not 1 <= args.devices <= args.worlds:
            raise UserError(f"--devices: need 1 <= D <= --worlds {args.worlds}, got {args.devices}")
        if args.devices > 1:
            return sharded.launch(args)  # the parent does not import jax
    shard = None if args.shard is None else sharded.parse_shard(args.shard, args.worlds)
    only = None if shard is None else sharded.shard_worlds(*shard, args.worlds)
    spec = world_spec(args, args.worlds)
    agent, mcfg = load_agent(args.checkpoint)
    refuse_late_fusion_shortlist(
        agent, args.association_shortlist, args.checkpoint, "--association-shortlist"
    )

    import jax

    from recon_jax import episodes

    fmax = args.feasible_max_steps
    if fmax is not None and not fmax > 0:
        raise UserError(f"--feasible-max-steps: must be > 0 steps, got {fmax}")
    confirm = args.stop_confirm_steps
    if confirm is not None and not (math.isfinite(confirm) and confirm >= 1):
        raise UserError(f"--stop-confirm-steps: must be >= 1 step, got {confirm}")
    look = args.look_trigger_steps
    if look is not None and not (math.isfinite(look) and look >= 0):
        raise UserError(f"--look-trigger-steps: must be a finite number >= 0 steps, got {look}")
    thresholds = {"delta1": args.delta1, "edge_threshold": args.edge_threshold}
    for name, value in thresholds.items():
        if value is not None and not (math.isfinite(value) and value > 0):
            flag = "--" + name.replace("_", "-")
            raise UserError(f"{flag}: must be a finite number > 0 steps, got {value}")
    for flag, value in (("--finetune-beta", args.finetune_beta),
                        ("--finetune-negatives", args.finetune_negatives)):  # fmt: skip
        if value is not None and not (math.isfinite(value) and value >= 0):
            raise UserError(f"{flag}: must be a finite number >= 0, got {value}")
    if args.finetune_negatives is not None and args.finetune_negatives > 1:
        raise UserError(f"--finetune-negatives: a share in [0, 1], got {args.finetune_negatives}")
    finetune = {"beta": args.finetune_beta, "finetune_negative_fraction": args.finetune_negatives}
    short, recent = args.association_shortlist, args.association_recent
    if short is not None and short < 0:
        raise UserError(f"--association-shortlist: a number of nodes >= 0, got {short}")
    if recent is not None and not 0 <= recent <= (short or 0):
        raise UserError(
            f"--association-recent: must be in 0..--association-shortlist ({short or 0}), "
            f"got {recent}"
        )
    overrides = {
        k: v
        for k, v in {
            **thresholds,
            "feasible_max_steps": fmax,
            "stop_confirm_steps": confirm,
            "look_trigger_steps": look,
            "association_dtype": args.association_dtype,
            "association_shortlist": short,
            "association_recent": recent,
            "association_descriptor": args.association_descriptor,
            **finetune,
        }.items()  # fmt: skip
        if v is not None
    }
    con = console()
    con.print(f"building {spec.num_worlds} worlds ({spec.split}) and the env ...")
    ep = episodes.build_episodes(spec, (mcfg.image_width, mcfg.image_height), only=only)
    cfg = ep.explore_config(
        horizon_s=horizon,
        time_limit_s=60.0 * args.max_minutes,
        nav_time_limit_s=60.0 * args.nav_max_minutes,
        finetune=not args.no_finetune,
        goal_servo=args.goal_servo,
        final_spin=args.final_spin,
        nav_edges=args.nav_edges,
        frontier_includes_current=args.frontier_includes_current,
        **overrides,
    )
    cfg = dataclasses.replace(
        cfg, capacity=args.capacity if args.capacity is not None else cfg.max_cycles + 1
    )
    con.print(
        f"device {jax.devices()[0].device_kind}; {cfg.max_cycles} cycles of {cfg.horizon} steps "
        f"at {cfg.control_hz:g} Hz, graph capacity {cfg.capacity}"
    )
    log = episodes.progress_log(cfg, ep.num_worlds, con.print)
    key = jax.random.key(spec.seed)
    max_pictures = args.max_pictures
    if shard is not None:
        if shard[1] > 1:  # shards draw their own numbers (see recon_jax/sharded.py)
            key = jax.random.fold_in(key, shard[0])
        if max_pictures is not None:  # pictures of the run's first N worlds, as unsharded
            max_pictures = sum(i < max_pictures for i in only)
    with stop_on_interrupt(con.print) as should_stop:
        results, ex, _ = episodes.run_recon(ep, agent, cfg, key, log=log, should_stop=should_stop)
    extra = {
        "checkpoint": str(args.checkpoint),
        "spec": dataclasses.asdict(spec),
        "explore": dataclasses.asdict(cfg),
        "model": dataclasses.asdict(mcfg),
        "env": dataclasses.asdict(ep.env.cfg),
        "cycles": ex.cycles,
        "finetune_rounds": ex.finetune_rounds,
        "finetune_chunks": len(ex.finetune_losses),  # jitted calls of finetune_chunk steps
        "interrupted": ex.interrupted,
    }
    if ex.finetune_losses:  # the weights navigation used: keep them for `recon navigate`
        from recon_jax.checkpoint import save_agent

        extra["finetuned_checkpoint"] = str(
            save_agent(ex.agent, mcfg, Path(args.out) / "finetuned", overwrite=True)
        )
    title = f"RECON exploration, {spec.split} worlds (seed {spec.seed})"
    if shard is not None:
        extra.update(shard=args.shard, shard_worlds=only, shard_argv=sharded.strip_flags(args.argv))
        title += f", shard {args.shard}"
    rows = episodes.write_results(
        args.out, ep, results, frames=args.frames, max_pictures=max_pictures, extra=extra
    )
    print_table(rows, title)
    con.print(f"wrote {args.out}/results.json")
    if ex.interrupted:
        con.print(
            f"interrupted after cycle {ex.cycles}: the graphs and routes so far are in {args.out} "
            "(no navigation ran; `recon navigate --graph` reuses a graph)"
        )
        return 130
    return 0
