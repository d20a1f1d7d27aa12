"""Association against a shortlist of the graph's nodes: how often it matches the full one.

The paper's AssociateToVertex (and ExpandGraph's edges) run the early-fusion encoder on the
endpoint o_H paired with EVERY node, in both directions: at a full graph that is most of an
exploration cycle's work (docs/BENCHMARKS.md: 2 x M MobileNet pairs a cycle against ~50 for
the 20 control steps). A shortlist of K nodes, chosen by something cheap, would cut that to 2 x K
pairs whatever the graph's size. This script measures, offline, how much such a shortlist
changes: on graphs written by `recon explore` (graph.npz; a graph fills its slots in insertion
order and every node was some cycle's o_H), it replays each cycle's association: node j against
nodes 0..j-1 as the graph held them then, with the model's exact distances on all pairs, and
for each shortlist rule and K reports

  agree     the shortlist's nearest node (smallest d bar) is the full association's
  excess    d bar of the shortlist's choice minus the full choice's, in steps (mean; 0 if agree)
  edges     share of ExpandGraph's edges (either direction, d bar < edge_threshold) whose
            other node is in the shortlist: the edges a shortlisted ExpandGraph keeps
  near edges  the same for the edges whose nodes were truly within --near-m metres (the
            graphs' ground-truth node poses): the edges a planner would want
  metres    true distance between node j and the node it is associated with (mean), for the
            shortlist's choice; the full association's and the nearest node's are printed as
            the rows "full" and "nearest": when the model's distances hardly follow space, the
            full association's choice is itself often far, and agreement with it says little

over the cycles whose graph held more than K nodes (below that every rule is exact). Rules
(recon_jax/shortlist.py builds the same descriptors; ExploreConfig.association_descriptor):
  pixels    cosine similarity of the frames' 8 x 6 thumbnails less their mean ("pixels")
  features  cosine similarity of the decoder's MobileNet features of the two frames (the
            cycle computes o_H's anyway; a node's are computed once, when it is added)
  recent    the K nodes added last (the robot is usually near where it just was)
  mixed     half the K recent, half by pixels (association_recent = K / 2)
  random    K nodes at random: the floor that a useful rule must beat

    python experiments/association_shortlist.py --checkpoint data/pretrained \\
        --graphs OUT/world_*/graph.npz --k 8,16,32 --out shortlist.json --plot shortlist.png
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

RULES = ("pixels", "features", "recent", "mixed", "random")


def pair_distances(agent, images, batch=512):
    """d bar [n, n] of the model on every ordered pair (row: o_t, column: goal) of images
    [n, h, w, 3] uint8, and the decoder features [n, F] of each image."""
    import jax
    import jax.numpy as jnp

    from recon_jax import agent_model as am

    @jax.jit
    def feats_of(x):
        return agent.acting().obs_features(x)

    @jax.jit
    def dist_of(o, g, f):
        return am.encode_distance(agent.acting(), o, g, f)[2]

    n = images.shape[0]
    x = jnp.asarray(images)
    feats = np.concatenate([np.asarray(feats_of(x[i : i + batch])) for i in range(0, n, batch)])
    rows, cols = np.divmod(np.arange(n * n), n)
    d = np.empty(n * n, np.float32)
    for s in range(0, n * n, batch):
        idx = slice(s, min(s + batch, n * n))
        r, c = rows[idx], cols[idx]
        pad = batch - len(r)  # one compiled shape: pad the last batch
        r_p, c_p = np.pad(r, (0, pad)), np.pad(c, (0, pad))
        out = dist_of(x[r_p], x[c_p], jnp.asarray(feats[r_p]))
        d[idx] = np.asarray(out)[: len(r)]
    return d.reshape(n, n), feats


def shortlist(rule, j, k, descs, rng):
    """Indices (< j) of the k nodes rule picks for query node j; descs: "pixels" and
    "features" descriptors [n, D] of every node."""
    if rule == "recent":
        return np.arange(max(0, j - k), j)
    if rule == "random":
        return rng.choice(j, size=k, replace=False)
    desc = descs["features" if rule == "features" else "pixels"]
    unit = desc / np.maximum(np.linalg.norm(desc, axis=1, keepdims=True), 1e-12)
    by_sim = np.argsort(-(unit[:j] @ unit[j]), kind="stable")
    if rule in ("features", "pixels"):
        return by_sim[:k]
    if rule == "mixed":  # as shortlist.pick: the recent ones first, then by similarity
        recent = list(range(max(0, j - k // 2), j))
        return np.asarray(recent + [i for i in by_sim if i not in recent][: k - len(recent)])
    raise ValueError(rule)


def replay(d, descs, poses, ks, edge_threshold, near_m, seed=0):
    """Per rule and K: rows (agree, excess, edges kept, edges, near edges kept, near edges,
    metres to the chosen node) over the cycles j > K; rules "full" and "nearest" give the
    full association's and the truly nearest node's metres (the other columns: nan)."""
    n = d.shape[0]
    rng = np.random.default_rng(seed)
    out = {(r, k): [] for r in (*RULES, "full", "nearest") for k in ks}
    for j in range(1, n):
        to_nodes = d[j, :j]  # o_H -> node i: AssociateToVertex
        full = int(np.argmin(to_nodes))
        metres = np.hypot(*(poses[:j, :2] - poses[j, :2]).T)
        edges = (to_nodes < edge_threshold) | (d[:j, j] < edge_threshold)  # either direction
        near = edges & (metres < near_m)
        nan = float("nan")
        for k in ks:
            if j <= k:
                continue
            for r in RULES:
                s = shortlist(r, j, k, descs, rng)
                choice = int(s[np.argmin(to_nodes[s])])
                out[r, k].append((choice == full, float(to_nodes[choice] - to_nodes[full]),
                                  int(edges[s].sum()), int(edges.sum()), int(near[s].sum()),
                                  int(near.sum()), float(metres[choice])))  # fmt: skip
            out["full", k].append((nan,) * 6 + (float(metres[full]),))
            out["nearest", k].append((nan,) * 6 + (float(metres.min()),))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--graphs", nargs="+", required=True, help="graph.npz files of recon explore")
    ap.add_argument("--k", default="8,16,32", help="comma-separated shortlist sizes")
    ap.add_argument("--edge-threshold", type=float, default=None, help="default: ExploreParams'")
    ap.add_argument("--near-m", type=float, default=3.0, help="true distance of a near edge")
    ap.add_argument("--out", help="JSON of the per-rule figures")
    ap.add_argument("--plot", help="PNG: agreement and edges kept against K, per rule")
    args = ap.parse_args(argv)
    from recon_jax import graph as G
    from recon_jax import shortlist as SL
    from recon_jax.commands.explore import load_agent
    from recon_jax.explore_config import ExploreConfig

    ks = [int(v) for v in args.k.split(",")]
    thr = args.edge_threshold if args.edge_threshold is not None else ExploreConfig().edge_threshold
    agent, _ = load_agent(args.checkpoint)
    total = {(r, k): [] for r in (*RULES, "full", "nearest") for k in ks}
    sizes = []
    for path in args.graphs:
        g = G.load_graph(path)
        valid = np.asarray(g.valid)
        n = int(valid.sum())
        if valid.ndim != 1 or not valid[:n].all():
            raise SystemExit(f"{path}: expected one graph whose nodes fill a prefix of its slots")
        images = np.asarray(g.node_obs)[:n]
        d, feats = pair_distances(agent, images)
        descs = {"features": feats, "pixels": np.asarray(SL.thumbnail(images))}
        poses = np.asarray(g.node_pose)[:n]
        for key, rows in replay(d, descs, poses, ks, thr, args.near_m).items():
            total[key] += rows
        sizes.append(n)
        print(f"{path}: {n} nodes", flush=True)
    print(f"{len(sizes)} graphs, {sum(sizes)} nodes; edge threshold {thr} steps")
    print(f"{'rule':>9} {'K':>4} {'cycles':>7} {'agree':>7} {'excess':>7} {'edges kept':>11}"
          f" {'near kept':>10} {'metres':>7}")  # fmt: skip
    summary = []
    for (r, k), rows in total.items():
        if not rows:
            continue
        a = np.asarray(rows, np.float64)
        share = lambda i, a=a: a[:, i].sum() / a[:, i + 1].sum() if a[:, i + 1].sum() else np.nan
        row = {"rule": r, "k": k, "cycles": len(rows), "agree": a[:, 0].mean(),
               "excess_steps": a[:, 1].mean(), "edges_kept": share(2),
               "near_edges_kept": share(4), "near_edges": a[:, 5].sum(),
               "metres_to_choice": a[:, 6].mean()}  # fmt: skip
        summary.append(row)
        print(f"{r:>9} {k:>4} {len(rows):>7} {row['agree']:>7.3f} {row['excess_steps']:>7.2f}"
              f" {row['edges_kept']:>11.3f} {row['near_edges_kept']:>10.3f}"
              f" {row['metres_to_choice']:>7.2f}")  # fmt: skip
    if args.out:
        record = {"graphs": args.graphs, "nodes": sizes, "edge_threshold": thr, "rows": summary}
        Path(args.out).write_text(json.dumps(record, indent=2))
    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
        keys = ("agree", "near_edges_kept", "metres_to_choice")
        titles = ("association agrees with the full one",
                  f"edges between nodes < {args.near_m:g} m kept",
                  "metres to the associated node")  # fmt: skip
        for r in (*RULES, "full", "nearest"):
            rows = [s for s in summary if s["rule"] == r]
            for ax, key in zip(axes, keys, strict=True):
                if key != "metres_to_choice" and r in ("full", "nearest"):
                    continue
                style = "k--" if r == "full" else ("k:" if r == "nearest" else "o-")
                ax.plot([s["k"] for s in rows], [s[key] for s in rows], style, label=r)
        for ax, title in zip(axes, titles, strict=True):
            ax.set_xlabel("shortlist size K")
            ax.set_title(title, fontsize=10)
            ax.grid(alpha=0.3)
        axes[0].set_ylim(0, 1.02)
        axes[1].set_ylim(0, 1.02)
        axes[2].set_ylim(bottom=0)
        axes[2].legend(fontsize=8)
        fig.suptitle(f"{len(sizes)} graphs, {sum(sizes)} nodes ({args.checkpoint})")
        fig.tight_layout()
        fig.savefig(args.plot, dpi=120)


if __name__ == "__main__":
    main()
