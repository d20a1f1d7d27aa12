"""The Table 1 / Table 2 driver shared by table1.py and table2.py (`run_table`): methods x goal
distances x chunks of worlds -> OUT/chunks/*.json (resumable, common.ChunkStore),
OUT/results.json, OUT/<name>.md (ours beside the paper, with bootstrap intervals) and
OUT/<name>_per_env.png.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from common import (
    ChunkStore,
    add_run_args,
    auto_size_m,
    check_run_args,
    checkpoint_setting,
    checkpoint_step,
    chunk_episodes,
    chunk_ranges,
    device_line,
    explore_config,
    explore_settings,
    floats,
    fmt_ci,
    load_agent,
    method_maps,
    mmss,
    per_env_chart,
    say,
    summarize,
    with_target,
    write_json,
)

from recon_jax.errors import UserError

PROGRESS_EVERY_S = 30.0


def add_table_args(p, *, methods_default: str) -> None:
    add_run_args(p, worlds=25)
    p.add_argument("--methods", default=methods_default, help="comma-separated METHODS names")
    p.add_argument(
        "--vanilla-checkpoint", default=None,
        help="model trained with bottleneck=False, for vanilla_sampling (skipped without it)",
    )  # fmt: skip
    p.add_argument(
        "--goal-distances", default="10,20,40,80", help="start-goal distances in m (default "
        "10,20,40,80; the map grows to fit the longest)",
    )  # fmt: skip
    p.add_argument(
        "--goals", type=int, default=25,
        help="goals (worlds) per distance (default 25: 100 goals per method over 4 distances)",
    )  # fmt: skip
    p.add_argument(
        "--mix-distances", action="store_true",
        help="put every goal distance in the same chunks (world i gets distance i %% count; "
        "chunks of --worlds over goals x distances worlds): one env, so one compile per method "
        "instead of one per distance and chunk; the worlds differ from the unmixed run's",
    )  # fmt: skip


def table_agents(args, methods):
    """({bottleneck: AgentModel}, methods kept, {skipped method: reason}, ModelConfig)."""
    from recon_jax import checkpoint as ckpt

    agent, mcfg = load_agent(args.checkpoint)
    if not mcfg.bottleneck:
        raise UserError(f"{args.checkpoint}: --checkpoint must be a bottleneck model")
    agents, kept, skipped = {True: agent}, [], {}
    for m in methods:
        if not m.bottleneck and False not in agents:
            if not args.vanilla_checkpoint:
                skipped[m.name] = (
                    "needs a no-bottleneck model (ModelConfig(bottleneck=False)): pass "
                    "--vanilla-checkpoint DIR"
                )
                continue
            vcfg = ckpt.read_configs(args.vanilla_checkpoint)[0]
            if vcfg.bottleneck or vcfg.image_shape != mcfg.image_shape:
                raise UserError(
                    f"{args.vanilla_checkpoint}: --vanilla-checkpoint must be a bottleneck=False "
                    f"model at {mcfg.image_width}x{mcfg.image_height}"
                )
            agents[False] = load_agent(args.vanilla_checkpoint)[0]
        kept.append(m)
    return agents, kept, skipped


def run_table(args, *, name: str, title: str, paper: dict) -> int:
    """Every method of --methods over --goals worlds per goal distance, in chunks of --worlds;
    writes OUT/chunks/*.json, OUT/results.json, OUT/<name>.md, OUT/<name>_per_env.png.

    paper: method -> (exploration s, navigation s, SCT) printed beside ours.
    """
    import jax

    from recon_jax import baselines as B
    from recon_jax.episodes import EpisodeSpec, json_ready, progress_log

    check_run_args(args)
    if args.goals < 1:
        raise UserError(f"--goals: need at least 1 goal per distance, got {args.goals}")
    distances = floats(args.goal_distances, "--goal-distances")
    methods = B.parse_methods(args.methods)
    if not methods:
        raise UserError("--methods: no method given")
    say(name, f"device {device_line()}")
    agents, methods, skipped = table_agents(args, methods)
    for m, why in skipped.items():
        say(name, f"SKIP {m}: {why}")
    mcfg = agents[True].acting().cfg
    size_m = auto_size_m(args, distances)
    settings = {
        "checkpoint": checkpoint_setting(args.checkpoint),
        # recorded since 2026-12-24 (ChunkStore compares them only where a chunk has them):
        # the model's step (a workdir trained further is another model), the vanilla model and
        # the distance list (a distance's worlds are seeded by its place in the list)
        "checkpoint_step": checkpoint_step(args.checkpoint),
        "vanilla_checkpoint": (checkpoint_step(args.vanilla_checkpoint)
                               if getattr(args, "vanilla_checkpoint", None) else None),
        "goal_distances": distances,
        "split": args.split, "family": args.family, "seed": args.seed, "size_m": size_m,
        "horizon_s": args.horizon_s, "max_minutes": args.max_minutes,
        "nav_max_minutes": args.nav_max_minutes, "finetune": not args.no_finetune,
        "worlds_per_chunk": args.worlds, **explore_settings(args),
    }  # fmt: skip
    if args.mix_distances:  # (only then: runs made before the flag existed still resume)
        settings["mix_distances"] = True
    store = ChunkStore(args.out, settings)
    # Groups of chunks: one per distance, or one holding them all (world i at distance i % n).
    if args.mix_distances:
        groups = [("mix", tuple(distances))]
        chunks = chunk_ranges(args.goals * len(distances), args.worlds)
    else:
        groups = [(f"d{d:g}", d) for d in distances]
        chunks = chunk_ranges(args.goals, args.worlds)
    t_start = time.monotonic()
    for k, (group, d) in enumerate(groups):
        for c, idx in enumerate(chunks):
            what = "mixed distances" if args.mix_distances else f"d={d:g} m"
            tag = f"{what} chunk {c + 1}/{len(chunks)} (worlds {idx.start}-{idx.stop - 1})"
            names = {m.name: f"{m.name}_{group}_c{c:03d}" for m in methods}
            pending = [m for m in methods if store.load(names[m.name]) is None]
            if not pending:
                say(name, f"{tag}: done, skipped")
                continue
            spec = EpisodeSpec(
                num_worlds=idx.stop, family=args.family, split=args.split,
                seed=args.seed + k, goal_distance_m=d, size_m=size_m,
            )  # fmt: skip
            say(name, f"{tag}: building worlds and env ...")
            ep = chunk_episodes(spec, idx, (mcfg.image_width, mcfg.image_height),
                                render_depth=any(m.name == "ans" for m in pending))  # fmt: skip
            cfg = explore_config(ep, args)
            maps = method_maps(ep)
            key = jax.random.fold_in(jax.random.key(args.seed), k * 100_003 + c)
            for m in pending:
                t0 = time.monotonic()
                say(name, f"{tag}: {m.name} ...")
                # A line every PROGRESS_EVERY_S wall seconds: a method at the paper's scale
                # runs for minutes on a GPU and much longer on a CPU.
                line = lambda text, head=f"{tag}: {m.name}": say(name, f"{head}: {text}")
                progress = progress_log(cfg, len(idx), line, PROGRESS_EVERY_S)
                opts = {"worlds": list(idx), "families": list(ep.worlds.family),
                        "progress": progress}  # fmt: skip
                res = m.run(ep.env, agents[m.bottleneck], cfg, key, ep.starts, ep.goals, maps,
                            options=opts)  # fmt: skip
                rows = [{**json_ready(r)[0], "goal_distance_arg": spec.world_goal_distance(i)}
                        for i, r in zip(idx, res, strict=True)]  # fmt: skip
                wall = time.monotonic() - t0
                ckpt = args.checkpoint if m.bottleneck else args.vanilla_checkpoint
                store.save(names[m.name], {"method": m.name, "goal_distance_arg": d, "chunk": c,
                                           "model": str(Path(ckpt).resolve()), "rows": rows,
                                           "wall_s": wall, "device": device_line()})  # fmt: skip
                ok = np.mean([r["success"] for r in rows])
                say(name, f"{tag}: {m.name} done in {wall:.0f} s, nav success {ok:.2f}")
    saved = {
        (m.name, group, c): store.load(f"{m.name}_{group}_c{c:03d}")
        for group, _ in groups
        for c in range(len(chunks))
        for m in methods
    }
    rows = [r for chunk in saved.values() for r in chunk["rows"]]
    # Chunks of one table may come from different machines (a run resumed elsewhere): each
    # method's devices, from its chunks (chunks saved before they recorded one read "unknown").
    devices = {m.name: sorted({ch.get("device", "unknown") for (mn, _, _), ch in saved.items()
                               if mn == m.name}) for m in methods}  # fmt: skip
    write_table_outputs(args.out, name, title, rows, [m.name for m in methods], distances,
                        paper, skipped, settings, devices)  # fmt: skip
    say(name, f"wrote {args.out}/results.json, {name}.md, {name}_per_env.png "
              f"({time.monotonic() - t_start:.0f} s)")  # fmt: skip
    return 0


def device_note(devices: dict[str, list[str]]) -> str:
    """'Device: X.' when every method ran on X, else 'Devices: m1: X; m2: X, Y.'"""
    every = sorted({d for ds in devices.values() for d in ds})
    if len(every) == 1:
        return f"Device: {every[0]}."
    return "Devices: " + "; ".join(f"{m}: {', '.join(ds)}" for m, ds in devices.items()) + "."


def write_table_outputs(
    out, name, title, rows, methods, distances, paper, skipped, settings, devices
):
    out = Path(out)
    rows = [with_target(r) for r in rows]
    summary = {m: summarize([r for r in rows if r["method"] == m]) for m in methods}
    by_dist = {
        m: {f"{d:g}": summarize([r for r in rows if r["method"] == m
                                 and r["goal_distance_arg"] == d]) for d in distances}
        for m in methods
    }  # fmt: skip
    from recon_jax.baselines import METHODS

    write_json(out / "results.json", {
        "device": device_line(), "devices": devices, "settings": settings, "methods": methods,
        "goal_distances_m": distances, "summary": summary, "by_distance": by_dist,
        "paper": {m: paper.get(m) for m in methods}, "skipped": skipped, "rows": rows,
        "descriptions": {m: METHODS[m].description for m in methods},
    })  # fmt: skip
    lines = [f"# {title}", "",
             f"{len(distances)} goal distances ({', '.join(f'{d:g}' for d in distances)} m), "
             f"95% bootstrap CIs in brackets, paper numbers from the RECON paper. "
             f"{device_note(devices)}", "",
             "Found: exploration reached the goal; Success: navigation reached it again. "
             "Times: to reach the goal, a failure counting as the time limit.", "",
             "| Method | n | Found | Success | Expl. time | Expl. (paper) | Nav. time "
             "| Nav. (paper) | SCT | SCT (paper) |",
             "|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for m in methods:
        s, p = summary[m], paper.get(m)
        pe, pn, ps = (mmss(p[0]), mmss(p[1], 1 if p[1] % 1 else 0), f"{p[2]:.2f}") if p else "---"
        lines.append(
            f"| {m} | {s['n']} | {fmt_ci(s['explore_success'], 'frac')} | "
            f"{fmt_ci(s['success'], 'frac')} | "
            f"{fmt_ci(s['explore_goal_time_s'], 'time')} | {pe} | "
            f"{fmt_ci(s['nav_goal_time_s'], 'time')} | {pn} | {fmt_ci(s['sct'], 'frac')} | {ps} |"
        )
    lines += ["", "Per goal distance: found while exploring / found within 20 simulated minutes "
              "/ navigation success / mean time to find the goal (mm:ss, a failure at the "
              "limit):", "",
              "| Method | " + " | ".join(f"{d:g} m" for d in distances) + " |",
              "|---|" + "---|" * len(distances)]  # fmt: skip
    for m in methods:
        cells = [" / ".join([*(f"{by_dist[m][f'{d:g}'][k]['mean']:.2f}" for k in
                                ("explore_success", "found_within_20min", "success")),
                              mmss(by_dist[m][f"{d:g}"]["explore_goal_time_s"]["mean"])])
                 for d in distances]  # fmt: skip
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    for m, why in skipped.items():
        lines += ["", f"Skipped {m}: {why}."]
    (out / f"{name}.md").write_text("\n".join(lines) + "\n")
    per_env_chart(rows, methods, out / f"{name}_per_env.png", title)
