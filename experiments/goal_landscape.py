"""What the model sees around a goal: predicted distance and policy on a grid of poses.

    python experiments/goal_landscape.py --checkpoint data/pretrained --worlds 4 \
        [--split heldout] [--seed 0] [--goal-distance 6] [--radius 8] [--spacing 1] \
        [--delta1 4] --out runs/landscape

For each world (the ones `recon explore` builds with the same flags) the camera is placed on
every free cell of a grid around the goal, twice: facing the goal photo's own heading, and facing
the goal's position. Each frame is paired with the goal photo and scored by the model as the
agent uses it (encoder mean, decoder mean). Reported per world and pooled:
  - Spearman correlation of the predicted distance with the true distance to the goal, per
    heading mode; how often the stop test d < delta1 fires within the success radius and
    beyond 3 m (a stop test that works fires near and not far);
  - the policy's steering: with the goal latent, how often the predicted angular velocity
    turns towards the goal (sign of the bearing, for goals 20-90 degrees off the heading, as
    in training pairs, whose goals lie ahead), and the mean
    predicted linear velocity when facing the goal.
With --scan-headings K, every point is also seen at K evenly spaced headings: what a turn in
place there would see. Per ring of true distance (within the success radius, 1.5-3 m, 3-6 m) it
reports how often some heading passes the stop test (a turn there stops) and how often a single
heading has d < T for the --triggers thresholds (how often a passing robot would start a turn).
With --goal-shifts-deg A,B,... every frame is also scored against the goal photo shifted
horizontally by each yaw angle (a 170-degree equidistant fisheye turns into a near-horizontal
shift) and the nearest reading is kept: a virtual rotation of the goal at test time.
Pictures (OUT/world_<i>.png): both distance maps over the true occupancy, start and goal marked,
the goal photo beside them. OUT/landscape.json has the numbers. 2-core CPU: 23 s for 4 worlds.

This is the check that tells, before any exploration, whether the stop test and the goal policy
can work in these worlds: exploration can only find a goal whose neighbourhood has a basin.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import common  # noqa: F401  (puts the repo on sys.path)
import numpy as np
from common import device_line, entry, say

SUCCESS_RADIUS_M = 1.5
RING_EDGES_M = (0.0, 1.5, 3.0, 6.0, 10.0, 15.0, 20.0, 30.0, 1e9)  # mean_by_ring_m


def grid_poses(goal, occ, origin, res, radius, spacing):
    """Free grid points within `radius` of the goal: (xy [P, 2], yaw_goal [P], yaw_facing [P])."""
    offs = np.arange(-radius, radius + 1e-6, spacing)
    xx, yy = np.meshgrid(goal[0] + offs, goal[1] + offs)
    xy = np.stack([xx.ravel(), yy.ravel()], -1)
    xy = xy[np.linalg.norm(xy - goal[:2], axis=-1) <= radius]
    col = ((xy[:, 0] - origin[0]) / res).astype(int)
    row = ((xy[:, 1] - origin[1]) / res).astype(int)
    inside = (row >= 0) & (row < occ.shape[0]) & (col >= 0) & (col < occ.shape[1])
    xy, row, col = xy[inside], row[inside], col[inside]
    xy = xy[~occ[row, col]]
    to_goal = goal[:2] - xy
    facing = np.arctan2(to_goal[:, 1], to_goal[:, 0])
    return xy, np.full(len(xy), goal[2]), facing


def goal_shifted(goal, k):
    """goal [B, H, W, 3] shifted k pixels to the right (left for k < 0), the edge column
    repeated into the gap."""
    import jax.numpy as jnp

    if k == 0:
        return goal
    w = goal.shape[2]
    k = max(-w + 1, min(w - 1, k))
    widths = ((0, 0), (0, 0), (max(k, 0), max(-k, 0)), (0, 0))
    padded = jnp.pad(goal, widths, mode="edge")
    return padded[:, :, :w] if k > 0 else padded[:, :, -w:]


def wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--worlds", type=int, default=4)
    p.add_argument("--split", default="heldout")
    p.add_argument("--family", default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--goal-distance", type=float, default=6.0)
    p.add_argument("--radius", type=float, default=8.0, help="grid radius around the goal (m)")
    p.add_argument("--spacing", type=float, default=1.0, help="grid spacing (m)")
    p.add_argument("--delta1", type=float, default=4.0, help="stop threshold (steps)")
    p.add_argument("--eps", type=float, default=1e-2, help="feasibility threshold on r(z)")
    p.add_argument("--batch", type=int, default=64, help="frames rendered per call")
    p.add_argument(
        "--scan-headings",
        type=int,
        default=0,
        help="also score K evenly spaced headings per point (a turn in place)",
    )
    p.add_argument(
        "--triggers", default="6,8,10,12", help="thresholds T (steps) for the scan's trigger rates"
    )
    p.add_argument(
        "--goal-shifts-deg", default="0", help="score each frame against the goal photo turned "
        "by these yaw angles (a horizontal shift of the fisheye image, edge pixels repeated) "
        "and keep the nearest: a test-time virtual rotation of the goal",
    )  # fmt: skip
    args = p.parse_args()
    args.triggers = [float(t) for t in args.triggers.split(",")]
    args.goal_shifts_deg = [float(t) for t in args.goal_shifts_deg.split(",")]

    import jax
    import jax.numpy as jnp

    from recon_jax import agent_model as am
    from recon_jax.checkpoint import load_model
    from recon_jax.episodes import EpisodeSpec, build_episodes, render_at

    t0 = time.monotonic()
    say("landscape", f"device: {device_line()}")
    model, mcfg = load_model(args.checkpoint)
    agent = am.split_model(model)
    size = (mcfg.image_width, mcfg.image_height)
    spec = EpisodeSpec(args.worlds, args.family, args.split, args.seed, args.goal_distance)
    ep = build_episodes(spec, size)
    goals, starts = ep.goals, ep.starts
    goal_imgs = render_at(ep.env, goals)

    px_per_deg = size[0] / ep.env.cfg.fov_deg  # equidistant fisheye: x grows with the angle
    shifts = sorted({round(a * px_per_deg) for a in args.goal_shifts_deg}, key=abs)
    say("landscape", f"goal shifts (pixels): {shifts}")

    @jax.jit
    def score(obs, goal, key):
        m = agent.acting()
        feats = m.obs_features(obs)
        mean, log_std, d = am.encode_distance(m, obs, goal_shifted(goal, shifts[0]), feats)
        for k in shifts[1:]:  # the goal photo turned by k pixels; the nearest reading is kept
            mean_k, log_std_k, d_k = am.encode_distance(m, obs, goal_shifted(goal, k), feats)
            better = d_k < d
            mean = jnp.where(better[:, None], mean_k, mean)
            log_std = jnp.where(better[:, None], log_std_k, log_std)
            d = jnp.minimum(d, d_k)
        dec, _ = m.decode_features(mean, feats)
        # Alg. 1's feasibility r(z) > eps on a sampled latent, as the agent tests it
        z = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape)
        return d, dec[:, 0], dec[:, 1], am.prior_tail_prob(z)

    # One env holding `batch` copies of every world renders `batch` poses of each world per
    # call: one compile for the whole run (a start_episode function is compiled per env).
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    n, bsz = ep.num_worlds, args.batch
    copies = build_episodes(spec, size, only=[i for i in range(n) for _ in range(bsz)]).env
    grids = [
        grid_poses(goals[i], ep.occupancy[i], ep.origin, ep.resolution, args.radius, args.spacing)
        for i in range(n)
    ]
    # Headings scored at every grid point: the goal photo's, facing the goal, and with
    # --scan-headings K also K headings evenly spaced (what a turn in place there sees).
    scan_names = [f"scan{k}" for k in range(args.scan_headings)]
    heading_names = ["goal_heading", "facing_goal", *scan_names]

    def yaws(name, yaw_goal, yaw_face):
        if name == "goal_heading":
            return yaw_goal
        if name == "facing_goal":
            return yaw_face
        k = int(name[4:])
        return wrap(yaw_goal + 2 * np.pi * k / args.scan_headings)

    res = [{name: [] for name in heading_names} for _ in range(n)]
    key = jax.random.key(args.seed)
    pairs = [heading_names[j : j + 2] for j in range(0, len(heading_names), 2)]
    for a in range(0, max(len(xy) for xy, _, _ in grids), bsz):
        for names in pairs:  # two headings per render call
            chunk = []  # per world: (poses of the first heading, of the second, count)
            for xy, yaw_goal, yaw_face in grids:
                sl = slice(min(a, len(xy) - 1), a + bsz)  # a world with fewer poses repeats
                k = len(xy[a : a + bsz])
                pad = lambda v: np.concatenate([v, np.repeat(v[-1:], bsz - len(v), 0)])
                pz = [pad(np.c_[xy[sl], yaws(nm, yaw_goal, yaw_face)[sl]]) for nm in names]
                chunk.append((pz[0], pz[-1], k))
            fa, fb = render_at(copies, np.concatenate([c[0] for c in chunk]),
                               np.concatenate([c[1] for c in chunk]))  # fmt: skip
            for i, (_, _, k) in enumerate(chunk):
                if k == 0:
                    continue
                rows = slice(i * bsz, (i + 1) * bsz)
                gimg = np.repeat(goal_imgs[i : i + 1], bsz, 0)
                for name, frames in zip(names, (fa[rows], fb[rows])[: len(names)], strict=True):
                    key, sub = jax.random.split(key)
                    d, v, w, tail = (
                        np.asarray(x)[:k] for x in score(jnp.asarray(frames), gimg, sub)
                    )
                    res[i][name].append(np.stack([d, v, w, tail], -1))

    report, pooled = {"checkpoint": args.checkpoint, "worlds": []}, []
    for i, (xy, yaw_goal, yaw_face) in enumerate(grids):
        r = {name: np.concatenate(parts) for name, parts in res[i].items()}
        true = np.linalg.norm(xy - goals[i][:2], axis=-1)
        bearing = wrap(yaw_face - yaw_goal)  # where the goal lies seen from the goal heading
        rec = {"world": i, "family": ep.worlds.family[i], "points": len(xy)}
        for name in ("goal_heading", "facing_goal"):
            arr = r[name]
            rec[name] = distance_stats(
                arr[:, 0], true, args.delta1, per_world=True, tail=arr[:, 3], eps=args.eps
            )
        rec["turns_towards_goal"] = turns_towards(r["goal_heading"][:, 2], bearing)
        rec["v_facing_goal"] = float(np.mean(r["facing_goal"][:, 1]))
        report["worlds"].append(rec)
        pooled.append((true, bearing, r))
        plot_world(out_dir / f"world_{i}.png", rec, ep, i, xy, r, goal_imgs[i], starts[i], args)
        say("landscape", f"world {i} ({rec['family']}): {json.dumps(rec)}")

    true = np.concatenate([t for t, _, _ in pooled])
    bearing = np.concatenate([b for _, b, _ in pooled])
    summary = {
        name: distance_stats(
            np.concatenate([r[name][:, 0] for _, _, r in pooled]),
            true,
            args.delta1,
            tail=np.concatenate([r[name][:, 3] for _, _, r in pooled]),
            eps=args.eps,
        )  # fmt: skip
        for name in ("goal_heading", "facing_goal")
    }
    w = np.concatenate([r["goal_heading"][:, 2] for _, _, r in pooled])
    summary["turns_towards_goal"] = turns_towards(w, bearing)
    if scan_names:
        dists = np.stack([np.concatenate([r[nm][:, 0] for _, _, r in pooled]) for nm in scan_names])
        tails = np.stack([np.concatenate([r[nm][:, 3] for _, _, r in pooled]) for nm in scan_names])
        summary["scan"] = scan_stats(dists, tails, true, args.delta1, args.eps, args.triggers)
        say("landscape", f"scan ({args.scan_headings} headings): {json.dumps(summary['scan'])}")
    report["pooled"] = summary
    report["wall_s"] = round(time.monotonic() - t0, 1)
    (out_dir / "landscape.json").write_text(json.dumps(report, indent=1))
    say("landscape", f"pooled: {json.dumps(summary)}")
    say("landscape", f"wrote {out_dir}/landscape.json and world_*.png ({report['wall_s']} s)")
    return 0


def distance_stats(d, true, delta1, per_world=False, tail=None, eps=1e-2) -> dict:
    """Spearman of predicted d vs true distance (m) and how often d < delta1 fires within the
    success radius and beyond 3 m; per world also the mean predictions there. With `tail` (the
    prior tail probability of a sampled goal latent) also how often the latent is feasible
    (tail > eps) and how often the agent's whole stop test (feasible and d < delta1) fires."""
    from scipy.stats import spearmanr

    near, far = true <= SUCCESS_RADIUS_M, true > 3.0
    mean_or_none = lambda x: float(np.mean(x)) if x.size else None
    out = {
        "spearman": float(spearmanr(d, true).statistic),
        "stop_near": mean_or_none(d[near] < delta1),
        "stop_beyond_3m": float(np.mean(d[far] < delta1)),
    }
    if tail is not None:
        feasible, stop = tail > eps, (tail > eps) & (d < delta1)
        out.update(
            feasible_near=mean_or_none(feasible[near]),
            feasible_beyond_3m=float(np.mean(feasible[far])),
            agent_stop_near=mean_or_none(stop[near]),
            agent_stop_beyond_3m=float(np.mean(stop[far])),
        )
    if per_world:
        out.update(d_near=mean_or_none(d[near]), d_beyond_3m=float(np.mean(d[far])))
    else:
        # The mean prediction per ring of true distance: a basin that reaches farther out is what
        # lets the goal policy home in from farther away (a wide --radius shows it).
        # ring i holds edge[i] < true <= edge[i + 1] (the first also 0 m itself)
        ring = np.searchsorted(RING_EDGES_M[1:], true)
        out["mean_by_ring_m"] = {
            f"{RING_EDGES_M[i]:g}-{RING_EDGES_M[i + 1]:g}": float(np.mean(d[ring == i]))
            for i in np.unique(ring)
        }
    return out


def scan_stats(d, tail, true, delta1, eps, triggers) -> dict:
    """What a turn in place would do, from d and tail [K, P] at K headings of P grid points
    with true distance [P] to the goal (m), per ring of true distance:
      - scan_stops: at how many points some heading passes the agent's stop test (feasible
        and d < delta1): a turn there stops (a success within the radius, a false stop out);
      - trigger_<T>: how often d < T at a single heading (each of the K an arrival heading):
        the chance that a robot passing with that heading would start a turn at threshold T.
    """
    r = SUCCESS_RADIUS_M
    rings = {"0-1.5m": true <= r, "1.5-3m": (true > r) & (true <= 3.0),
             "3-6m": (true > 3.0) & (true <= 6.0), "beyond_6m": true > 6.0}  # fmt: skip
    stop = (tail > eps) & (d < delta1)
    out = {}
    for ring, m in rings.items():
        if not m.any():
            continue
        rec = {"points": int(m.sum()), "scan_stops": float(np.mean(stop[:, m].any(0)))}
        rec["heading_stops"] = float(np.mean(stop[:, m]))
        for t in triggers:
            rec[f"trigger_{t:g}"] = float(np.mean(d[:, m] < t))
        out[ring] = rec
    return out


def turns_towards(w, bearing) -> float:
    """How often the angular velocity w turns towards goals 20-90 degrees off the heading (as in
    training pairs, whose goals lie ahead)."""
    turn = (np.abs(bearing) > np.deg2rad(20)) & (np.abs(bearing) < np.deg2rad(90))
    return float(np.mean(np.sign(w[turn]) == np.sign(bearing[turn])))


def plot_world(path, rec, ep, i, xy, res, goal_img, start, args):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    occ = ep.occupancy[i]
    g = ep.goals[i]
    r = args.radius + 1
    ext = [ep.origin[0], ep.origin[0] + occ.shape[1] * ep.resolution,
           ep.origin[1], ep.origin[1] + occ.shape[0] * ep.resolution]  # fmt: skip
    # 25 steps spans a model trained on goals up to 20 steps ahead; one trained on longer
    # horizons gets a scale that reaches its far predictions.
    vmax = max(25.0, float(np.percentile(np.concatenate([res[n][:, 0] for n in res]), 95)))
    fig, axes = plt.subplots(1, 3, figsize=(14, 4.6))
    for ax, name in zip(axes[:2], ("goal_heading", "facing_goal"), strict=True):
        ax.imshow(occ, origin="lower", extent=ext, cmap="Greys", vmin=0, vmax=1.5)
        sc = ax.scatter(xy[:, 0], xy[:, 1], c=res[name][:, 0], s=30, cmap="viridis_r",
                        vmin=0, vmax=vmax, marker="s")  # fmt: skip
        stop = res[name][:, 0] < args.delta1
        ax.scatter(xy[stop, 0], xy[stop, 1], s=60, facecolors="none", edgecolors="red")
        ax.add_patch(plt.Circle(g[:2], 1.5, fill=False, color="red", ls="--"))
        ax.arrow(g[0], g[1], 1.2 * np.cos(g[2]), 1.2 * np.sin(g[2]), color="red", width=0.08)
        ax.plot(*start[:2], "b^", ms=9)
        ax.set_xlim(g[0] - r, g[0] + r)
        ax.set_ylim(g[1] - r, g[1] + r)
        ax.set_aspect("equal")
        st = rec[name]
        ax.set_title(f"{name.replace('_', ' ')}: Spearman {st['spearman']:.2f}", fontsize=9)
        fig.colorbar(sc, ax=ax, shrink=0.8, label="predicted distance (steps)")
    axes[2].imshow(goal_img)
    axes[2].set_title(f"goal photo (world {i}, {rec['family']})", fontsize=9)
    axes[2].axis("off")
    fig.suptitle(
        f"red circles: stop test d < {args.delta1:g} fires; red dashed: success radius; "
        f"blue: start; turns towards goal {rec['turns_towards_goal']:.0%}",
        fontsize=9,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


if __name__ == "__main__":
    entry(main)
