"""Non-stationary environments (paper Sec. 5.2): explore a junkyard once, then reach the goal
again with the SAME graph and fine-tuned model, without more exploration, under unseen lighting
(sunny, overcast, twilight), an appearance change (recolor) and unseen obstacles (3 cones, 2
bins and a parked car near the start-goal line).

    python experiments/nonstationary.py --checkpoint CKPT --out runs/nonstationary       # GPU
    python experiments/nonstationary.py --checkpoint /tmp/tiny --out /tmp/ns --num-worlds 2 \
        --worlds 2 --max-minutes 0.5 --nav-max-minutes 0.25                        # CPU

Per chunk of --worlds junkyard worlds (--family, default junkyard): RECON explores (Alg. 1,
episodes.run_recon) and navigates back once in the unchanged world ("unchanged"). Then each
condition of recon_jax.sim.conditions is swapped in as new batched WorldFields
(env.reset(key, fields=env.world_fields(apply_condition(worlds, name)))): same env, same
compiled Alg. 2 cycle, no rebuild. The goal image stays the photo taken before the change (what
the user gave the robot); the graph's node images are from exploration. Success is judged on
the ground truth; T* (for SCT) is planned on the changed world's map (new obstacles block).
A control row, "unchanged_again", navigates the unchanged worlds a second time with other
random draws through the same path as the conditions: the noise between two navigations, which
a condition's effect must exceed (added after the session-22 GPU run, whose chunks lack it).

Produces OUT/chunks/c<k>.json (resumable), OUT/chunks/views_c000.npy (goal image and start
views under each condition, world 0), OUT/results.json (success rate per condition over all
worlds and over the worlds whose exploration reached the goal, with 95% bootstrap CIs; every
row), OUT/nonstationary.md and OUT/nonstationary.png.

Runtime: GPU (one H100, session 22, via experiments/gpu_sec5.sh): the shipped model, 100
junkyard worlds in 2 chunks of 50 (--num-worlds 100 --worlds 50 --max-minutes 30
--nav-max-minutes 5 --no-finetune, all 5 conditions), 421 s wall (chunks 218 s and 195 s);
docs/RESULTS.md section 3. CPU (2 cores shared with other jobs, load ~9; the small command
above, untrained 64x48 width-0.25 checkpoint, all 5 conditions): 72 s wall.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from common import (
    ChunkStore,
    add_run_args,
    bootstrap_ci,
    check_run_args,
    checkpoint_setting,
    chunk_episodes,
    chunk_ranges,
    device_line,
    entry,
    explore_config,
    explore_settings,
    load_agent,
    mmss,
    pyplot,
    say,
    write_json,
)

from recon_jax.errors import UserError

UNCHANGED = "unchanged"
# The control: the unchanged worlds navigated a second time, with other random draws, through
# the same path as the conditions. How far it falls from "unchanged" is the noise between two
# navigations; a condition is a change only beyond that.
AGAIN = "unchanged_again"
AGAIN_KEY = 10_000  # fold_in index of the control's key (the conditions use 0, 1, ...)


def run_chunk(ep, agent, cfg, args, key, conditions, save_partial=None):
    """Rows (one per world and condition) and world 0's goal image + start views unchanged and
    under each condition, uint8 [2 + C, H, W, 3]. save_partial(rows), if given, is called with
    the rows so far after the unchanged navigation and after each condition, so that a run cut
    mid-chunk (a GPU call's time limit) keeps the conditions that finished."""
    import jax

    from recon_jax import episodes
    from recon_jax import explore_run as ER
    from recon_jax import navigate as N
    from recon_jax.sim.conditions import apply_condition
    from recon_jax.sim.scenes import occupancy_grid

    k_run, k_cond = jax.random.split(key)
    line = lambda text: say("nonstationary", f"  {text}")
    log = episodes.progress_log(cfg, ep.num_worlds, line, 30.0)
    results, ex, _ = episodes.run_recon(ep, agent, cfg, k_run, log=log)
    base = {
        i: {"world": r["world"], "family": r["family"], "goal_distance_m": r["goal_distance_m"],
            "explore_success": r["explore_success"], "exploration_time_s": r["exploration_time_s"],
            "graph_nodes": r["graph_nodes"]}
        for i, r in enumerate(results)
    }  # fmt: skip
    keep = ("success", "navigation_time_s", "sct", "t_star_s")
    rows = [{**base[i], "condition": UNCHANGED, **{k: r[k] for k in keep}}
            for i, r in enumerate(results)]  # fmt: skip
    found = np.mean([r["explore_success"] for r in rows])
    ok = np.mean([r["success"] for r in rows])
    say(
        "nonstationary",
        f"  found while exploring {found:.2f}; {UNCHANGED}: navigation success {ok:.2f}",
    )
    if save_partial is not None:
        save_partial(rows)
    # What the robot sees at the start, unchanged and under each condition (world 0).
    _, obs0, goal0 = ER.start_episode(ep.env, k_cond, ep.starts, ep.goals)
    views = [np.asarray(goal0[0]), np.asarray(obs0[0])]
    for ci, name in [*enumerate(conditions), (AGAIN_KEY, AGAIN)]:
        new = ep.worlds if name == AGAIN else apply_condition(ep.worlds, name, args.condition_seed)
        fields = None if name == AGAIN else ep.env.world_fields(new)
        # The same Alg. 2 run as the unchanged one (N.run_navigation), in the changed worlds.
        nav = N.run_navigation(ep.env, ex.agent, ex.state.graph, cfg,
                               jax.random.fold_in(k_cond, ci), ep.starts, ep.goals,
                               fields=fields)  # fmt: skip
        if name != AGAIN:
            _, obs, _ = ER.start_episode(ep.env, k_cond, ep.starts, ep.goals, fields)
            views.append(np.asarray(obs[0]))
        occ, origin, res = occupancy_grid(new, 0.25)
        for i in range(ep.num_worlds):
            t_star = episodes.t_star_windowed(cfg, (occ[i], origin, res), ep.starts[i],
                                              ep.goals[i])  # fmt: skip
            r = N.navigation_result(cfg, nav, i, ep.starts[i], ep.goals[i], t_star)
            rows.append({**base[i], "condition": name, **r, "t_star_s": float(t_star)})
        ok = np.mean([r["success"] for r in rows[-ep.num_worlds :]])
        say("nonstationary", f"  {name}: navigation success {ok:.2f}")
        if save_partial is not None:
            save_partial(rows)
    return rows, np.stack(views)


def summarize(rows, conditions) -> dict:
    out = {}
    for c in (UNCHANGED, AGAIN, *conditions):
        mine = [r for r in rows if r["condition"] == c]
        found = [r for r in mine if r["explore_success"]]

        def ci(rs, k):
            return dict(zip(("mean", "lo", "hi"), bootstrap_ci([float(r[k]) for r in rs]),
                            strict=True))  # fmt: skip

        out[c] = {"n": len(mine), "success": ci(mine, "success"), "sct": ci(mine, "sct"),
                  "navigation_time_s": ci(mine, "navigation_time_s"), "n_explored": len(found),
                  "success_if_explored": ci(found, "success")}  # fmt: skip
    return out


def plot(summary, views, path) -> None:
    plt = pyplot()
    conds = list(summary)
    top = views is not None
    fig = plt.figure(figsize=(max(8, 2.0 * len(conds)), 6.5 if top else 4))
    if top:
        names = ["goal image", *(c for c in conds if c != AGAIN)]  # the control: no view
        for j, (img, nm) in enumerate(zip(views, names, strict=False)):
            ax = fig.add_subplot(2, len(views), j + 1)
            ax.imshow(img)
            ax.set_title(nm if j == 0 else f"start view: {nm}", fontsize=8)
            ax.axis("off")
    ax = fig.add_subplot(2 if top else 1, 1, 2 if top else 1)
    x = np.arange(len(conds))
    bars = ((-0.2, "success", "all worlds", "tab:blue"),
            (0.2, "success_if_explored", "worlds where exploration found the goal",
             "tab:green"))  # fmt: skip
    for off, key, lab, color in bars:
        m = np.array([summary[c][key]["mean"] for c in conds])
        lo = np.array([summary[c][key]["lo"] for c in conds])
        hi = np.array([summary[c][key]["hi"] for c in conds])
        ok = np.isfinite(m)
        ax.bar(x[ok] + off, m[ok], 0.4, yerr=[m[ok] - lo[ok], hi[ok] - m[ok]], capsize=3,
               label=lab, color=color)  # fmt: skip
    ax.set_xticks(x, conds)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("navigation success")
    ax.legend(fontsize=8)
    ax.set_title("Reaching the goal again after the world changed (same graph and model)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    from recon_jax.sim.conditions import CONDITIONS

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_run_args(p, worlds=8)
    p.set_defaults(family="junkyard")
    p.add_argument("--num-worlds", type=int, default=8, help="worlds in all (default 8)")
    p.add_argument("--goal-distance", type=float, default=None, help="m (default: random)")
    p.add_argument("--conditions", default=",".join(CONDITIONS), help="comma-separated")
    p.add_argument("--condition-seed", type=int, default=0, help="seed of the changes")
    p.add_argument("--summarize-partial", action="store_true",
                   help="run nothing: summarise the finished chunks and, of chunks cut mid-way, "
                        "the conditions they finished (chunks/c<k>.partial.json)")  # fmt: skip
    args = p.parse_args(argv)
    check_run_args(args)
    if args.num_worlds < 1:
        raise UserError(f"--num-worlds: need at least 1 world, got {args.num_worlds}")
    conditions = [c.strip() for c in args.conditions.split(",") if c.strip()]
    bad = [c for c in conditions if c not in CONDITIONS]
    if bad or not conditions:
        raise UserError(f"--conditions: unknown {bad or 'none given'} (choose from "
                        f"{', '.join(CONDITIONS)})")  # fmt: skip

    import jax

    from recon_jax.episodes import EpisodeSpec

    say("nonstationary", f"device {device_line()}")
    agent, mcfg = load_agent(args.checkpoint)
    size_m = float(args.size_m or 100.0)
    settings = {"checkpoint": checkpoint_setting(args.checkpoint), "split": args.split,
                "family": args.family, "seed": args.seed, "size_m": size_m,
                "goal_distance": args.goal_distance, "horizon_s": args.horizon_s,
                "max_minutes": args.max_minutes, "nav_max_minutes": args.nav_max_minutes,
                "finetune": not args.no_finetune, "worlds_per_chunk": args.worlds,
                "conditions": conditions, "condition_seed": args.condition_seed,
                **explore_settings(args)}  # fmt: skip
    store = ChunkStore(args.out, settings)
    chunks = chunk_ranges(args.num_worlds, args.worlds)
    t_start = time.monotonic()
    # --summarize-partial runs no chunk: only the summary below, over what the store holds.
    for c, idx in [] if args.summarize_partial else enumerate(chunks):
        tag = f"chunk {c + 1}/{len(chunks)} (worlds {idx.start}-{idx.stop - 1})"
        if store.load(f"c{c:03d}") is not None:
            say("nonstationary", f"{tag}: done, skipped")
            continue
        say("nonstationary", f"{tag}: building worlds and env, exploring ...")
        spec = EpisodeSpec(num_worlds=idx.stop, family=args.family, split=args.split,
                           seed=args.seed, goal_distance_m=args.goal_distance,
                           size_m=size_m)  # fmt: skip
        ep = chunk_episodes(spec, idx, (mcfg.image_width, mcfg.image_height))
        cfg = explore_config(ep, args)
        t0 = time.monotonic()
        key = jax.random.fold_in(jax.random.key(args.seed), c)
        partial = f"c{c:03d}.partial"

        def save_partial(rows_so_far, partial=partial, t0=t0):
            store.save(partial, {"rows": rows_so_far, "wall_s": time.monotonic() - t0,
                                 "device": device_line()})  # fmt: skip

        rows, views = run_chunk(ep, agent, cfg, args, key, conditions, save_partial)
        if c == 0 and views is not None:
            np.save(store.dir / "views_c000.npy", views)
        store.save(f"c{c:03d}", {"rows": rows, "wall_s": time.monotonic() - t0,
                                 "device": device_line()})  # fmt: skip
        store.path(partial).unlink(missing_ok=True)
        say("nonstationary", f"{tag}: done in {time.monotonic() - t0:.0f} s")
    rows, partial_chunks, ran_on = [], [], set()
    for c in range(len(chunks)):
        done = store.load(f"c{c:03d}")
        if done is None:  # only with --summarize-partial: the loop above ran every other chunk
            done = store.load(f"c{c:03d}.partial")
            if done is None:
                continue
            partial_chunks.append(c)
        rows += done["rows"]
        ran_on.add(done.get("device", "not recorded"))
    if not rows:
        raise UserError(f"{store.dir}: no finished or partial chunk to summarise")
    if partial_chunks:
        say("nonstationary", f"chunks {partial_chunks} cut mid-way: only the conditions they "
                             "finished are in the summary")  # fmt: skip
    summary = summarize(rows, conditions)
    out = store.dir.parent
    # The chunks' own device, not this process's: --summarize-partial often runs elsewhere.
    device = ", ".join(sorted(ran_on))
    write_json(out / "results.json", {"device": device, "settings": settings,
                                      "summary": summary, "rows": rows,
                                      "partial_chunks": partial_chunks})  # fmt: skip

    def f(e):
        return "-" if np.isnan(e["mean"]) else f"{e['mean']:.2f} [{e['lo']:.2f}, {e['hi']:.2f}]"

    lines = [
        f"# Non-stationary {args.family} worlds: same graph and model, changed world", "",
        f"{len({r['world'] for r in rows})} worlds, RECON explored each once, then navigated"
        f" again per condition; 95% bootstrap CIs. Device: {device}."
        + (f" Chunks {partial_chunks} were cut mid-way: a condition's n counts only the worlds"
           " it finished in." if partial_chunks else ""), "",
        "| Condition | Success | Success (explored) | SCT | Nav. time |", "|---|---|---|---|---|",
        *(f"| {c} | {f(s['success'])} | {f(s['success_if_explored'])} (n={s['n_explored']}) | "
          f"{f(s['sct'])} | {mmss(s['navigation_time_s']['mean'])} |" for c, s in summary.items()),
    ]  # fmt: skip
    (out / "nonstationary.md").write_text("\n".join(lines) + "\n")
    vpath = store.dir / "views_c000.npy"
    plot(summary, np.load(vpath) if vpath.exists() else None, out / "nonstationary.png")
    say("nonstationary", f"wrote {out}/results.json, nonstationary.md, nonstationary.png "
                         f"({time.monotonic() - t_start:.0f} s)")  # fmt: skip
    return 0


if __name__ == "__main__":
    entry(main)
