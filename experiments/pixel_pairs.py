"""A model-free reference for light_pairs.py: how well do the pixels alone tell a near pair
from a far one when o_t is seen under another light and o_g is the sunny photo?

    python experiments/pixel_pairs.py --data lp --out lp/pixels.md     # lp: light_pairs.py --out

Scores the pairs eval_distance.py draws (same seed, horizon and far pairs, so the rows compare
with light_pairs.py's goal AUC and Spearman) by 1 - the correlation of the two images, each
standardised on its own (minus its mean, over its norm, all channels together): a change of
exposure and contrast (any a * x + b with a > 0 over the whole image) leaves that score
unchanged. `rgb` correlates the colour images, `gray` their grey levels, `gray/4` grey levels
averaged over 4x4 blocks (tolerant of small shifts). A learned model that ranks pairs worse
than this does not use what the pixels carry. Reads the data_<condition> folders of
light_pairs.py (`--data`); needs no model.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from eval_distance import auc, draw_pairs, matched_frames, pair_frames, read_walks, spearman

FEATURES = ("rgb", "gray", "gray/4")


def standardised(frames: np.ndarray, feature: str) -> np.ndarray:
    """uint8 [N,H,W,3] -> float [N,D], each row zero-mean and unit-norm."""
    x = frames.astype(np.float64)
    if feature != "rgb":
        x = x.mean(-1, keepdims=True)
    if feature == "gray/4":
        n, h, w, c = x.shape
        x = x[:, : h // 4 * 4, : w // 4 * 4].reshape(n, h // 4, 4, w // 4, 4, c).mean((2, 4))
    x = x.reshape(len(x), -1)
    x = x - x.mean(1, keepdims=True)
    return x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-9)


def score_pairs(data_dir, goal_dir, hw, feature, *, max_horizon=20, per_segment=64, far=40,
                seed=0) -> dict:  # fmt: skip
    """Goal AUC (pairs <= 3 steps apart against the far ones) and Spearman over the near pairs
    of the score 1 - corr, o_t from data_dir, o_g from the same-named files of goal_dir."""
    indices, frames, odometry = read_walks(data_dir, hw)
    near, far_pairs = draw_pairs(
        indices, np.random.default_rng(seed), max_horizon, per_segment, far
    )
    goals = frames if goal_dir is None else matched_frames(indices, odometry, goal_dir, hw)
    pairs = near + far_pairs
    obs, goal = (standardised(x, feature) for x in pair_frames(pairs, frames, goals))
    score = 1.0 - np.einsum("nd,nd->n", obs, goal)
    labels = np.array([p[3] for p in pairs])
    is_near = labels >= 0
    return {
        "feature": feature,
        "pairs": int(len(pairs)),
        "goal_auc": auc(score[is_near][labels[is_near] <= 3], score[~is_near]),
        "spearman": spearman(score[is_near], labels[is_near]),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", required=True, help="light_pairs.py's --out (data_<condition>/)")
    p.add_argument("--conditions", default="sunny,overcast,twilight,recolor")
    p.add_argument("--image-size", default="64x48", help="WxH the frames are read at")
    p.add_argument("--out", help="write the table here (.md) and the rows beside it (.json)")
    args = p.parse_args(argv)
    w, h = (int(v) for v in args.image_size.split("x"))
    data = Path(args.data)
    rows = []
    for c in args.conditions.split(","):
        if not (data / f"data_{c}").is_dir():
            raise SystemExit(f"{data / f'data_{c}'}: missing (run light_pairs.py --out {data})")
        for feature in FEATURES:
            r = score_pairs(data / f"data_{c}", data / "data_sunny", (h, w), feature)
            rows.append({"condition": c, **r})
    lines = ["| o_t under (o_g sunny) | pixels | goal AUC | Spearman |", "|---|---|---|---|"]
    lines += [f"| {r['condition']} | {r['feature']} | {r['goal_auc']:.3f} | {r['spearman']:.3f} |"
              for r in rows]  # fmt: skip
    print("\n".join(lines))
    if args.out:
        Path(args.out).write_text("\n".join(lines) + "\n")
        Path(args.out).with_suffix(".json").write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
