"""How well a checkpoint predicts temporal distance and recognises goals on RECON-layout data.

    python experiments/eval_distance.py --checkpoint data/pretrained --data DIR [--out eval.json]
        [--max-horizon 20] [--pairs-per-segment 64] [--far 40] [--seed 0] [--goal-data DIR]

For (o_t, o_g) pairs drawn from each trajectory segment (collision cuts as in training) with
g - t uniform in 0..max_horizon, plus "far" pairs (g - t >= --far steps in the same segment,
or frames of another session) it reports, on the encoder mean as the agent uses it:
  distance MAE per bucket of true distance, against a constant predictor (the median label);
  Spearman rank correlation of predicted and true distance;
  goal recognition AUC: predicted distance separating near pairs (d <= 3 steps) from far ones,
  which is what the agent's stop test (predicted distance < delta) needs;
  mean KL of the encoder to the prior (nats; ~0 means the latent carries no goal information);
  for bottleneck models, the exploration's feasibility test (prior tail probability of a latent
  sampled from p(z | o_t, o_g) > eps): the rate at which near and far goals pass it, and the AUC
  of the tail probability separating near from far. A test that passes far goals as often as
  near ones makes Alg. 1 always drive at the goal latent and never use its frontier rule.
With --goal-data the goal frames come from the same trajectories collected under another light
(`recon collect --lighting twilight`, same seed): o_t under one light, o_g under another, the
situation of a goal photo taken before a change (paper Sec. 5.2); a pair at 0 steps is then the
same view under two lights.
This is the check that tells whether a model is worth exploring with, in seconds on a CPU.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def draw_pairs(indices, rng, max_horizon: int, per_segment: int, far: int):
    """[(file i, t, g, label)]: label = g - t for near pairs, -1 for far / cross-session pairs."""
    near, far_pairs = [], []
    for i, idx in enumerate(indices):
        for start, end in idx.segments:
            n = end - start
            if n < 2:
                continue
            t = rng.integers(start, end - 1, per_segment)
            k = rng.integers(0, max_horizon + 1, per_segment)
            ok = t + k < end
            near += [(i, int(a), int(a + b), int(b)) for a, b in zip(t[ok], k[ok], strict=True)]
            if n > far + 1:
                t = rng.integers(start, end - far, per_segment // 4)
                g = np.minimum(t + far + rng.integers(0, n, t.size), end - 1)
                far_pairs += [(i, int(a), int(b), -1) for a, b in zip(t, g, strict=True)]
    # cross-session pairs: the goal frame comes from another file
    for _ in range(max(len(near) // 8, 1)):
        i, j = rng.choice(len(indices), 2, replace=len(indices) < 2)
        if indices[i].session == indices[j].session:
            continue
        far_pairs.append((int(i), int(indices[i].segments[0][0]), -int(j) - 1, -1))
    return near, far_pairs


def auc(pos_scores, neg_scores) -> float:
    """P(score of a positive < score of a negative) + ties / 2 (small distance = positive)."""
    from scipy.stats import rankdata

    pos, neg = np.asarray(pos_scores), np.asarray(neg_scores)
    ranks = rankdata(np.concatenate([pos, neg]))  # 1-based, ties averaged
    u = ranks[: len(pos)].sum() - len(pos) * (len(pos) + 1) / 2
    return float(1.0 - u / (len(pos) * len(neg)))


def spearman(a, b) -> float:
    from scipy.stats import spearmanr

    return float(spearmanr(a, b).statistic)


def evaluate(
    checkpoint,
    data_dir,
    *,
    max_horizon=20,
    per_segment=64,
    far=40,
    seed=0,
    batch=256,
    eps=1e-2,
    goal_data=None,
):
    import jax
    import jax.numpy as jnp
    from flax import nnx

    from recon_jax import losses
    from recon_jax.agent_model import prior_tail_prob
    from recon_jax.checkpoint import load_model

    model, cfg = load_model(checkpoint)
    model.eval()
    hw = (cfg.image_height, cfg.image_width)
    indices, frames, odometry = read_walks(data_dir, hw)
    rng = np.random.default_rng(seed)
    near, far_pairs = draw_pairs(indices, rng, max_horizon, per_segment, far)
    pairs = near + far_pairs
    goal_frames = frames if goal_data is None else matched_frames(indices, odometry, goal_data, hw)
    obs, goal = pair_frames(pairs, frames, goal_frames)
    graphdef, state = nnx.split(model)

    @jax.jit
    def forward(state, o, g, key):
        m = nnx.merge(graphdef, state)
        mean, log_std = m.encode(o, g)
        dec, _ = m.decode(mean, o)
        z = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape)  # as explore.goal_test
        kl = losses.kl_to_standard_normal(mean, log_std)
        return dec[:, 2] * cfg.distance_scale, kl, prior_tail_prob(z), dec[:, :2]

    dist, kl, tail, act = [], [], [], []
    key = jax.random.key(seed)
    for s in range(0, len(pairs), batch):
        o, g = obs[s : s + batch], goal[s : s + batch]
        pad = batch - len(o)
        if pad:
            o, g = np.concatenate([o, o[:pad] * 0]), np.concatenate([g, g[:pad] * 0])
        out = forward(state, jnp.asarray(o), jnp.asarray(g), jax.random.fold_in(key, s))
        d, k, q, a = (x[: batch - pad] for x in jax.device_get(out))
        dist.append(d), kl.append(k), tail.append(q), act.append(a)
    dist, kl, tail, act = (np.concatenate(x) for x in (dist, kl, tail, act))
    labels = np.array([p[3] for p in pairs])
    is_near = labels >= 0
    d_true, d_pred = labels[is_near].astype(float), dist[is_near]
    const = np.median(d_true)
    buckets = {}
    for lo, hi in [(0, 3), (4, 8), (9, 14), (15, max_horizon)]:
        sel = (d_true >= lo) & (d_true <= hi)
        if sel.any():
            buckets[f"{lo}-{hi}"] = {
                "n": int(sel.sum()),
                "mae": float(np.abs(d_pred[sel] - d_true[sel]).mean()),
                "mean_pred": float(d_pred[sel].mean()),
            }
    return {
        "checkpoint": str(checkpoint),
        "data": str(data_dir),
        "goal_data": None if goal_data is None else str(goal_data),
        "pairs": int(len(pairs)),
        "near_pairs": int(is_near.sum()),
        "far_pairs": int((~is_near).sum()),
        "distance_mae": float(np.abs(d_pred - d_true).mean()),
        "constant_mae": float(np.abs(const - d_true).mean()),
        "spearman": spearman(d_pred, d_true),
        "buckets": buckets,
        "far_mean_pred": float(dist[~is_near].mean()) if (~is_near).any() else None,
        "goal_auc_near3_vs_far": auc(d_pred[d_true <= 3], dist[~is_near])
        if (~is_near).any()
        else None,
        "goal_auc_near3_vs_ge10": auc(d_pred[d_true <= 3], d_pred[d_true >= 10]),
        "kl_nats": float(kl[is_near].mean()),
        "feasibility": feasibility_report(tail, is_near, d_true, eps) if cfg.bottleneck else None,
        "stop_test": stop_test_report(d_pred, d_true, dist[~is_near]),
        "action": action_report(near, act[is_near], indices, odometry),
    }


def read_walks(data_dir, hw):
    """(indices, {file i: frames [T,H,W,3]}, {file i: (positions [T,2], yaws [T])}) of the
    usable RECON-layout files of data_dir (odometry only where a file has it)."""
    import h5py

    from recon_jax.data import recon_h5

    indices = []
    for f in recon_h5.list_files(data_dir):
        try:
            indices.append(recon_h5.index_file(f, check_images="none"))
        except recon_h5.BadFileError:
            continue
    if not indices:
        raise SystemExit(f"{data_dir}: no usable RECON-layout files")
    frames, odometry = {}, {}
    for i, idx in enumerate(indices):
        with h5py.File(idx.path, "r", locking=False) as h:
            frames[i] = recon_h5.read_frames(h, range(idx.num_steps), hw)
            if "jackal/position" in h and "jackal/yaw" in h:
                odometry[i] = (np.asarray(h["jackal/position"])[:, :2], np.asarray(h["jackal/yaw"]))
    return indices, frames, odometry


def pair_frames(pairs, frames, goal_frames):
    """(o_t [N,H,W,3], o_g [N,H,W,3]) of draw_pairs' pairs; a far pair's g < 0 names the file
    whose first frame is the goal."""
    obs = np.stack([frames[i][t] for i, t, _, _ in pairs])
    goal = np.stack(
        [goal_frames[i][g] if g >= 0 else goal_frames[-g - 1][0] for i, _, g, _ in pairs]
    )
    return obs, goal


def matched_frames(indices, odometry, goal_dir, hw) -> dict:
    """{file i: frames [T,H,W,3]} of the same-named files in goal_dir: the same trajectories
    collected under another light (`recon collect --lighting`, same seed); positions must match."""
    import h5py

    from recon_jax.data import recon_h5

    out = {}
    for i, idx in enumerate(indices):
        path = Path(goal_dir) / Path(idx.path).name
        if not path.exists():
            raise SystemExit(f"{path}: --goal-data lacks the file matching {idx.path}")
        with h5py.File(path, "r", locking=False) as h:
            steps = h[recon_h5.IMAGE_KEY].shape[0] if recon_h5.IMAGE_KEY in h else 0
            if steps != idx.num_steps:
                raise SystemExit(f"{path}: {steps} frames, {idx.path} has {idx.num_steps}")
            if i in odometry and "jackal/position" in h:
                pos = np.asarray(h["jackal/position"])[:, :2]
                if pos.shape != odometry[i][0].shape or not np.allclose(
                    pos, odometry[i][0], atol=1e-3
                ):
                    raise SystemExit(
                        f"{path}: not the same trajectory as {idx.path} (positions differ)"
                    )
            out[i] = recon_h5.read_frames(h, range(idx.num_steps), hw)
    return out


def action_report(near, pred, indices, odometry, min_steps=2, min_bearing_deg=10.0) -> dict:
    """Does the decoder's action follow the goal? For near pairs at least `min_steps` apart:
    correlation of the predicted with the executed command, and how often the predicted angular
    velocity turns towards the goal frame's position (bearing from odometry, goals more than
    `min_bearing_deg` off the heading), beside the same rate for the executed command (the
    ceiling the paper's action label allows). A model whose decoder ignores the goal latent
    turns towards it about half of the time."""
    executed = np.array([indices[i].commands[t] for i, t, _, _ in near])
    sel = np.array([g - t >= min_steps for _, t, g, _ in near])
    out = {
        "pairs": int(sel.sum()),
        "corr_linear": float(np.corrcoef(pred[sel, 0], executed[sel, 0])[0, 1]),
        "corr_angular": float(np.corrcoef(pred[sel, 1], executed[sel, 1])[0, 1]),
    }
    bearing, rows = [], []
    for r, (i, t, g, _) in enumerate(near):
        if not sel[r] or i not in odometry:
            continue
        pos, yaw = odometry[i]
        d = pos[g] - pos[t]
        c, s = np.cos(yaw[t]), np.sin(yaw[t])
        bearing.append(np.arctan2(-s * d[0] + c * d[1], c * d[0] + s * d[1]))
        rows.append(r)
    bearing, rows = np.array(bearing), np.array(rows, int)
    if rows.size:
        turn = np.abs(bearing) > np.deg2rad(min_bearing_deg)
        towards = lambda w: float(np.mean(np.sign(w[rows][turn]) == np.sign(bearing[turn])))
        out["turns_towards_goal_pred"] = towards(pred[:, 1])
        out["turns_towards_goal_executed"] = towards(executed[:, 1])
        out["turn_pairs"] = int(turn.sum())
    return out


def stop_test_report(d_pred, d_true, far_pred, thresholds=(2, 3, 4, 5, 6, 7, 8, 10)) -> dict:
    """How often Alg. 1's stop test (predicted distance < delta1) fires, per delta1, for pairs
    truly at most 3 steps apart (should stop), 4-8 and 9+ steps apart and far pairs (should not):
    picks delta1 for a model whose distances are compressed (the paper's delta1 = 4 assumes
    calibrated ones)."""
    groups = {
        "d_le_3": d_pred[d_true <= 3],
        "d_4_8": d_pred[(d_true >= 4) & (d_true <= 8)],
        "d_ge_9": d_pred[d_true >= 9],
        "far": far_pred,
    }
    return {
        str(t): {k: float(np.mean(v < t)) if v.size else None for k, v in groups.items()}
        for t in thresholds
    }


def feasibility_report(tail, is_near, d_true, eps: float) -> dict:
    """Pass rates of the feasibility test (tail > eps) for near (d <= 3), all near-horizon and far
    pairs, and the AUC of the tail probability separating d <= 3 from far (1 = perfect)."""
    near3 = tail[is_near][d_true <= 3]
    far = tail[~is_near]
    return {
        "eps": eps,
        "pass_rate_d_le_3": float(np.mean(near3 > eps)),
        "pass_rate_within_horizon": float(np.mean(tail[is_near] > eps)),
        "pass_rate_far": float(np.mean(far > eps)) if far.size else None,
        # auc() counts small scores as positives: feed -tail so that high tail = near
        "auc_near3_vs_far": auc(-near3, -far) if far.size else None,
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--data", required=True, help="RECON-layout directory (e.g. held-out sim)")
    p.add_argument("--max-horizon", type=int, default=20)
    p.add_argument("--pairs-per-segment", type=int, default=64)
    p.add_argument("--far", type=int, default=40, help="far pairs: at least this many steps")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--eps", type=float, default=1e-2, help="feasibility threshold (explore's eps)")
    p.add_argument(
        "--goal-data",
        help="take o_g from the same-named files here: the same trajectories under another "
        "light (recon collect --lighting, same seed), o_t from --data",
    )
    p.add_argument("--out", help="write the JSON here too")
    args = p.parse_args(argv)
    import jax

    print(f"device: {jax.devices()[0].device_kind}", file=sys.stderr)
    res = evaluate(
        args.checkpoint,
        args.data,
        max_horizon=args.max_horizon,
        per_segment=args.pairs_per_segment,
        far=args.far,
        seed=args.seed,
        eps=args.eps,
        goal_data=args.goal_data,
    )
    text = json.dumps(res, indent=1)
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
