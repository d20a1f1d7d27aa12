"""Coverage of undirected exploration without a graph (paper Sec. 5.3, Fig. "Exploration via
sampling"): rollouts to latent goals sampled from the prior vs random action sequences.

    python experiments/coverage.py --checkpoint CKPT --out runs/coverage            # GPU
    python experiments/coverage.py --checkpoint /tmp/tiny --out /tmp/cov --num-worlds 2 \
        --worlds 2 --minutes 0.5

For each held-out world, two runs of --minutes (default 5) simulated minutes from its start:
- "latent": every H seconds draw z ~ N(0, I) (the bottleneck's prior) and follow the decoder
  q(a | z, o_t) closed-loop for H steps (SubgoalNavigate with a sampled goal, Alg. 1 line 7);
- "random": the time-correlated random walk of the data collection (sim/collect.py).
Both use the data collection's back-up manoeuvre after a collision / getting stuck (otherwise a
run that hits a wall stays there for the rest of the 5 minutes), no graph, no goal, no
fine-tuning. One compiled program runs both (the mode is a traced per-world flag).

Area covered: recon_jax.metrics.area_covered of the ground-truth trajectory on the true map
(cells within --radius m of the path). The paper reports ~5x more coverage for the latent
rollouts. Produces OUT/chunks/c<k>.json (resumable), OUT/results.json (per-mode mean area with
95% bootstrap CIs, mean area at 10 times along the run, the latent / random ratio with a
paired bootstrap CI, every row), OUT/coverage.md and OUT/coverage.png (trajectories of both
modes in a few worlds + mean area covered against time).

Runtime: GPU (one H100, session 22, via experiments/gpu_sec5.sh): the shipped model, 100
held-out worlds in 2 chunks of 50 (--num-worlds 100 --worlds 50 --minutes 5), 80 s wall (chunks
40 s and 29 s); docs/RESULTS.md section 2. CPU (2 cores shared with other jobs, load ~9; the
small command above, untrained 64x48 width-0.25 checkpoint, 2 x 120 steps): 77 s wall.
"""

from __future__ import annotations

import argparse
import math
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
    load_agent,
    pyplot,
    say,
    write_json,
)

from recon_jax.errors import UserError

MODES = ("latent", "random")


def segment_fn(env, horizon: int, max_linear: float, max_angular: float):
    """jitted (agent, carry, key, use_latent [N] bool) -> (carry, poses [N, H, 3], collisions
    [N]): H commands of either policy, the back-up manoeuvre overriding both after a contact.
    carry = (env_state, obs, WalkState, BackupState, collision [N], stuck [N])."""
    import jax
    import jax.numpy as jnp

    from recon_jax import agent_model as am
    from recon_jax.explore_run import env_jit
    from recon_jax.sim import robot
    from recon_jax.sim.collect import walk_step

    def make():
        def seg(agent, carry, key, use_latent):
            m = agent.acting()
            n = use_latent.shape[0]
            k_z, k_t = jax.random.split(key)
            z = jax.random.normal(k_z, (n, m.cfg.latent_dim))  # one latent goal per segment

            def body(c, k):
                state, obs, ws, bs, phys, stuck = c
                kb, kw = jax.random.split(k, (2, n))
                bs = robot.backup_trigger(bs, phys | stuck, kb)
                a_bk, backing, bs_next = robot.backup_action(bs)
                a_walk, ws_next = walk_step(ws, kw, max_linear, max_angular)
                # as in collection: the walk restarts from its target after a back-up
                ws_next = jax.tree.map(
                    lambda x, t: jnp.where(backing[:, None], t, x), ws_next,
                    ws.replace(command=ws.target),
                )  # fmt: skip
                a_pol = am.policy_action(m, z, m.obs_features(obs), max_linear, max_angular)
                a = jnp.where(use_latent[:, None], a_pol, a_walk)
                a = env.clip_action(jnp.where(backing[:, None], a_bk, a))
                state, obs, info = env.step(state, a)
                hit = info["collision"].astype(bool)
                carry = (state, obs, ws_next, bs_next, hit, info["stuck"])
                return carry, (info["pose"].astype(jnp.float32), hit)

            carry, (poses, hits) = jax.lax.scan(body, carry, jax.random.split(k_t, horizon))
            return carry, jnp.moveaxis(poses, 0, 1), hits.sum(0)

        return jax.jit(seg)

    return env_jit(env, ("coverage_segment", horizon, max_linear, max_angular), make)


def run_mode(ep, agent, cfg, key, segments: int, use_latent: bool):
    """(trajectories: per world [T + 1, 3] from the start, collision steps [N])."""
    import jax
    import jax.numpy as jnp

    from recon_jax import explore_run as ER
    from recon_jax.sim import robot
    from recon_jax.sim.collect import walk_init

    n = ep.num_worlds
    k0, k_walk, k_run = jax.random.split(key, 3)
    state, obs, _ = ER.start_episode(ep.env, k0, ep.starts, ep.goals)
    ws = walk_init(jax.random.split(k_walk, n), cfg.max_linear, cfg.max_angular)
    z = jnp.zeros(n, bool)
    carry = (state, obs, ws, robot.backup_init(n), z, z)
    seg = segment_fn(ep.env, cfg.horizon, cfg.max_linear, cfg.max_angular)
    flag = jnp.full((n,), use_latent)
    poses, hits = [ep.starts[:, None]], np.zeros(n, int)
    for s in range(segments):
        carry, p, h = seg(agent, carry, jax.random.fold_in(k_run, s), flag)
        poses.append(np.asarray(p))
        hits += np.asarray(h)
    traj = np.concatenate(poses, axis=1)
    return [traj[i] for i in range(n)], hits


def curve_minutes(minutes: float, points: int = 10) -> list[float]:
    """Times (min) at which the area-vs-time curve is sampled: `points` evenly to the end."""
    return [minutes * (k + 1) / points for k in range(points)]


def run_chunk(ep, agent, args, key) -> list[dict]:
    from recon_jax import metrics
    from recon_jax.explore import ExploreConfig
    from recon_jax.sim.scenes import occupancy_grid

    cfg = ExploreConfig.from_env(ep.env.cfg, horizon_s=args.horizon_s)
    steps = round(args.minutes * 60 * cfg.control_hz)
    segments = math.ceil(steps / cfg.horizon)
    occ, origin, res = occupancy_grid(ep.worlds, 0.25)
    per_min = cfg.control_hz * 60
    curve_t = curve_minutes(args.minutes)
    rows = []
    for mode in MODES:
        # Same key for both modes: the same z draws and walk noise per world and segment.
        trajs, hits = run_mode(ep, agent, cfg, key, segments, mode == "latent")
        for i, tr in enumerate(trajs):
            tr = tr[: steps + 1]

            def area(t, i=i):
                return metrics.area_covered(t, occ[i].shape, origin, res, args.radius)

            rows.append({
                "world": int(ep.worlds.index[i]), "family": ep.worlds.family[i], "mode": mode,
                "area_m2": area(tr),
                "area_curve": [area(tr[: round(t * per_min) + 1]) for t in curve_t],
                "path_length_m": float(np.sum(np.hypot(*np.diff(tr[:, :2], axis=0).T))),
                "collision_steps": int(hits[i]),
                # every 2nd pose, cm precision: enough to draw the route
                "trajectory": np.round(tr[::2, :2], 2),
            })  # fmt: skip
    return rows


def summarize(rows: list[dict]) -> dict:
    by = {m: sorted((r for r in rows if r["mode"] == m), key=lambda r: r["world"]) for m in MODES}
    out = {m: dict(zip(("mean", "lo", "hi"), bootstrap_ci([r["area_m2"] for r in by[m]]),
                       strict=True)) for m in MODES}  # fmt: skip
    for m in MODES:
        curves = np.array([r["area_curve"] for r in by[m]], float)
        out[m]["area_curve"] = curves.mean(0).tolist() if curves.size else []
        out[m]["collision_steps"] = float(np.mean([r["collision_steps"] for r in by[m]]))
    # Paired over worlds: the ratio of mean areas, resampling worlds.
    pairs = np.array([[a["area_m2"], b["area_m2"]] for a, b in zip(*by.values(), strict=True)])

    def ratio(s):
        return s[..., 0].mean(1) / np.maximum(s[..., 1].mean(1), 1e-9)

    r, lo, hi = bootstrap_ci(pairs, stat=ratio) if len(pairs) else (math.nan,) * 3
    out["ratio_latent_over_random"] = {"mean": r, "lo": lo, "hi": hi}
    out["n_worlds"] = len(pairs)
    return out


def plot(rows, worlds, summary, path, minutes, shown: int = 3) -> None:
    from recon_jax.sim.render_tools import plot_world_map

    plt = pyplot()
    ids = sorted({r["world"] for r in rows})[:shown]
    fig, axes = plt.subplots(1, len(ids) + 1, figsize=(4.2 * (len(ids) + 1), 4.4), squeeze=False)
    colors = {"latent": "tab:blue", "random": "tab:orange"}
    for ax, w in zip(axes[0], ids, strict=False):
        plot_world_map(ax, worlds, w, legend=False)
        pts, lines = [], []
        for r in (r for r in rows if r["world"] == w):
            t = np.asarray(r["trajectory"], float)
            lines += ax.plot(t[:, 0], t[:, 1], "-", lw=1.2, color=colors[r["mode"]],
                             label=f"{r['mode']} ({r['area_m2']:.0f} m$^2$)")  # fmt: skip
            pts.append(t)
        pts = np.concatenate(pts)
        c, half = (pts.min(0) + pts.max(0)) / 2, max(8.0, (pts.max(0) - pts.min(0)).max() / 2 + 3)
        ax.set_xlim(c[0] - half, c[0] + half)
        ax.set_ylim(c[1] - half, c[1] + half)
        ax.legend(handles=lines, fontsize=7, loc="upper left")
    ax = axes[0, -1]
    for m in MODES:
        ys = summary[m]["area_curve"]
        ax.plot([0.0, *curve_minutes(minutes, len(ys))], [0.0, *ys], "o-", color=colors[m],
                label=m)  # fmt: skip
    ax.set_xlabel("minutes")
    ax.set_ylabel("mean area covered (m$^2$)")
    r = summary["ratio_latent_over_random"]
    ax.set_title(f"latent / random = {r['mean']:.2f} [{r['lo']:.2f}, {r['hi']:.2f}]")
    ax.legend()
    fig.suptitle(f"Undirected exploration, {minutes:g} min, no graph")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_run_args(p, worlds=16, explore=False)
    p.add_argument("--num-worlds", type=int, default=16, help="worlds in all (default 16)")
    p.add_argument("--minutes", type=float, default=5.0, help="simulated minutes per run")
    p.add_argument("--radius", type=float, default=1.0, help="coverage radius around the path")
    args = p.parse_args(argv)
    check_run_args(args)
    if args.num_worlds < 1:
        raise UserError(f"--num-worlds: need at least 1 world, got {args.num_worlds}")
    if not (math.isfinite(args.minutes) and args.minutes * 60 >= args.horizon_s):
        raise UserError(f"--minutes: must cover one horizon ({args.horizon_s} s)")
    if not (math.isfinite(args.radius) and args.radius > 0):
        raise UserError(f"--radius: must be > 0 m, got {args.radius}")

    import jax

    from recon_jax.episodes import EpisodeSpec
    from recon_jax.sim.scenes import generate_worlds

    say("coverage", f"device {device_line()}")
    agent, mcfg = load_agent(args.checkpoint)
    if not mcfg.bottleneck:
        raise UserError(f"{args.checkpoint}: needs a bottleneck model (z ~ N(0, I) prior)")
    size_m = float(args.size_m or 100.0)
    settings = {"checkpoint": checkpoint_setting(args.checkpoint), "split": args.split,
                "family": args.family, "seed": args.seed, "size_m": size_m,
                "horizon_s": args.horizon_s, "minutes": args.minutes, "radius": args.radius,
                "worlds_per_chunk": args.worlds}  # fmt: skip
    store = ChunkStore(args.out, settings)
    chunks = chunk_ranges(args.num_worlds, args.worlds)
    t_start = time.monotonic()
    for c, idx in enumerate(chunks):
        tag = f"chunk {c + 1}/{len(chunks)} (worlds {idx.start}-{idx.stop - 1})"
        if store.load(f"c{c:03d}") is not None:
            say("coverage", f"{tag}: done, skipped")
            continue
        say("coverage", f"{tag}: building worlds and env ...")
        spec = EpisodeSpec(num_worlds=idx.stop, family=args.family, split=args.split,
                           seed=args.seed, size_m=size_m)  # fmt: skip
        ep = chunk_episodes(spec, idx, (mcfg.image_width, mcfg.image_height))
        t0 = time.monotonic()
        rows = run_chunk(ep, agent, args, jax.random.fold_in(jax.random.key(args.seed), c))
        store.save(f"c{c:03d}", {"rows": rows, "wall_s": time.monotonic() - t0,
                                 "device": device_line()})  # fmt: skip
        a = {m: np.mean([r["area_m2"] for r in rows if r["mode"] == m]) for m in MODES}
        say("coverage", f"{tag}: done in {time.monotonic() - t0:.0f} s, area latent "
                        f"{a['latent']:.0f} m^2, random {a['random']:.0f} m^2")  # fmt: skip
    rows = [r for c in range(len(chunks)) for r in store.load(f"c{c:03d}")["rows"]]
    summary = summarize(rows)
    out = store.dir.parent
    write_json(out / "results.json", {"device": device_line(), "settings": settings,
                                      "summary": summary, "rows": rows})  # fmt: skip
    r = summary["ratio_latent_over_random"]
    lines = [
        f"# Coverage: {args.minutes:g} min of undirected exploration, no graph", "",
        f"{summary['n_worlds']} {args.split} worlds, area within {args.radius:g} m of the path, "
        f"95% bootstrap CIs. Device: {device_line()}.", "",
        "| Policy | Area (m^2) | Collision steps |", "|---|---|---|",
        *(f"| {m} | {summary[m]['mean']:.0f} [{summary[m]['lo']:.0f}, {summary[m]['hi']:.0f}] "
          f"| {summary[m]['collision_steps']:.1f} |" for m in MODES),
        "", f"Ratio latent / random: {r['mean']:.2f} [{r['lo']:.2f}, {r['hi']:.2f}] "
        "(paper: ~5x).",
    ]  # fmt: skip
    (out / "coverage.md").write_text("\n".join(lines) + "\n")
    worlds = generate_worlds(args.num_worlds, family=args.family, split=args.split,
                             seed=args.seed, size_m=size_m)  # fmt: skip
    plot(rows, worlds, summary, out / "coverage.png", args.minutes)
    say("coverage", f"ratio latent / random {r['mean']:.2f} [{r['lo']:.2f}, {r['hi']:.2f}]; "
                    f"wrote {out}/results.json, coverage.md, coverage.png "
                    f"({time.monotonic() - t_start:.0f} s)")  # fmt: skip
    return 0


if __name__ == "__main__":
    entry(main)
