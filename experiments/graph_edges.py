"""Are a model's graph edges any good? Node-to-node distances on graphs exploration built.

    python experiments/graph_edges.py --run runs/e12 --checkpoint data/pretrained [--checkpoint B]

The graph's edges are the model's predicted distance between two node images, and navigation
(Alg. 2) plans over them. Node pairs are not like training pairs: two places of one world seen
with arbitrary headings, not a frame and a later frame of one trajectory. For every pair of
nodes (both directions) of every world_*/graph.npz under --run (the images and the true poses
that `recon explore` saved), each --checkpoint predicts d bar (encoder mean, decoder mean, in
steps). Against the true distance between the node positions it reports:
  - Spearman rank correlation (1: edges order node pairs as space does; 0: noise), over all
    pairs and over the pairs whose two headings differ by < 45 degrees (views that overlap);
  - the median prediction per true-distance bin;
  - AUC of "near" pairs (< 3 m) against "far" ones (> 6 m), and the share of far pairs that
    would become edges (predicted < --edge-threshold, 20 steps by default as in ExploreConfig).
OUT (optional --out FILE) gets the numbers as JSON. 2-core CPU: 13 s for 3 checkpoints x 12 graphs.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import common  # noqa: F401  (puts the repo on sys.path)
import numpy as np
from common import device_line

BINS_M = ((0.0, 1.5), (1.5, 3.0), (3.0, 6.0), (6.0, 10.0), (10.0, np.inf))
NEAR_M, FAR_M = 3.0, 6.0


def load_graphs(run: Path):
    """[(world name, node_obs uint8 [n, H, W, 3], node_pose [n, 3])] of the saved graphs."""
    from recon_jax import graph as G

    out = []
    for f in sorted(run.glob("world_*/graph.npz"), key=lambda p: int(p.parent.name[6:])):
        g = G.load_graph(f)
        n = int(np.asarray(g.num_nodes).reshape(-1)[0])
        obs, pose = np.asarray(g.node_obs), np.asarray(g.node_pose)
        if obs.ndim == 5:  # a batch of one
            obs, pose = obs[0], pose[0]
        if n >= 2:
            out.append((f.parent.name, obs[:n], pose[:n]))
    return out


PAIR_BATCH = 512  # pairs per encoder call: one compiled shape for every graph


def pair_distances(checkpoint: str, graphs):
    """(predicted steps, true metres, heading difference rad) over all ordered node pairs i != j
    of all graphs."""
    import jax

    from recon_jax import agent_model as am
    from recon_jax.checkpoint import load_model

    model, _ = load_model(checkpoint)
    m = am.split_model(model).acting()
    score = jax.jit(lambda o, g: am.encode_distance(m, o, g, m.obs_features(o))[2])
    obs_a, obs_b, true, turn = [], [], [], []
    for _, obs, pose in graphs:
        i, j = np.nonzero(~np.eye(len(obs), dtype=bool))
        obs_a.append(obs[i])
        obs_b.append(obs[j])
        true.append(np.hypot(*(pose[i, :2] - pose[j, :2]).T))
        turn.append(np.abs(np.mod(pose[j, 2] - pose[i, 2] + np.pi, 2 * np.pi) - np.pi))
    obs_a, obs_b = np.concatenate(obs_a), np.concatenate(obs_b)
    pred = []
    for k in range(0, len(obs_a), PAIR_BATCH):  # the last batch padded to the same shape
        a, b = obs_a[k : k + PAIR_BATCH], obs_b[k : k + PAIR_BATCH]
        pad = ((0, PAIR_BATCH - len(a)),) + ((0, 0),) * 3
        pred.append(np.asarray(score(np.pad(a, pad), np.pad(b, pad)))[: len(a)])
    return np.concatenate(pred), np.concatenate(true), np.concatenate(turn)


def summarize(pred, true, turn, edge_threshold):
    from scipy.stats import mannwhitneyu, spearmanr

    aligned = turn < np.pi / 4
    near, far = pred[true < NEAR_M], pred[true > FAR_M]
    auc = None
    if len(near) and len(far):  # P(a near pair is predicted nearer than a far one)
        auc = float(mannwhitneyu(far, near).statistic / (len(far) * len(near)))
    bins = {}
    for lo, hi in BINS_M:
        sel = pred[(true >= lo) & (true < hi)]
        bins[f"{lo:g}-{hi:g} m"] = {
            "pairs": int(len(sel)),
            "median_steps": float(np.median(sel)) if len(sel) else None,
        }
    return {
        "pairs": int(len(pred)),
        "spearman": float(spearmanr(pred, true)[0]),
        "aligned_pairs": int(aligned.sum()),
        "spearman_aligned": float(spearmanr(pred[aligned], true[aligned])[0]),
        "auc_near_far": auc,
        "far_pairs_as_edges": float(np.mean(far < edge_threshold)) if len(far) else None,
        "near_pairs_as_edges": float(np.mean(near < edge_threshold)) if len(near) else None,
        "by_true_distance": bins,
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--run", required=True, help="a `recon explore --out` directory")
    p.add_argument("--checkpoint", action="append", required=True, help="repeat to compare")
    p.add_argument("--edge-threshold", type=float, default=20.0)
    p.add_argument("--out", help="write the numbers here (JSON)")
    args = p.parse_args()
    print(device_line())
    graphs = load_graphs(Path(args.run))
    if not graphs:
        raise SystemExit(f"{args.run}: no world_*/graph.npz with 2 or more nodes")
    print(f"{len(graphs)} graphs, {sum(len(o) for _, o, _ in graphs)} nodes")
    report = {"run": args.run, "checkpoints": {}}
    for ck in args.checkpoint:
        r = summarize(*pair_distances(ck, graphs), args.edge_threshold)
        report["checkpoints"][ck] = r
        bins = "  ".join(f"{k}: {v['median_steps']:.1f}" for k, v in r["by_true_distance"].items()
                         if v["median_steps"] is not None)  # fmt: skip
        print(f"{ck}: {r['pairs']} pairs, Spearman {r['spearman']:.2f} (headings within 45 deg: "
              f"{r['spearman_aligned']:.2f}, {r['aligned_pairs']} pairs), AUC near/far "
              f"{r['auc_near_far']:.2f}, far pairs as edges {r['far_pairs_as_edges']:.0%}, "
              f"near pairs as edges {r['near_pairs_as_edges']:.0%}")  # fmt: skip
        print(f"   median predicted steps by true distance: {bins}")
    if args.out:
        Path(args.out).write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
