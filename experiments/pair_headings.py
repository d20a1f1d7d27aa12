"""How far apart in heading are the training pairs of a dataset? (the stop test's blind spot)

    python experiments/pair_headings.py --data DIR [--max-label 20] [--out pairs.json]

For every positive pair (o_t, o_t+k) the pipeline can draw (same file, same collision-free
segment, label k = 1..max-label steps), the heading change |yaw_t+k - yaw_t| from the file's
odometry (jackal/yaw). Printed per label band: the share of pairs whose headings differ by more
than 15 / 30 / 60 / 90 degrees, and the median. The labels under the stop threshold (d < 4 steps:
k = 1-3) are the pairs that teach the model what "at the goal" looks like; if they almost never
differ by more than ~30 degrees, a goal photo is recognised only from about its own heading,
whatever the model (docs/RESULTS.md 1g). Files without jackal/yaw are skipped and counted.
2-core CPU: under a second for 128 files of 120 steps.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import common  # noqa: F401  (puts the repo on sys.path)
import numpy as np

from recon_jax.data import recon_h5

YAW_KEY = "jackal/yaw"
THRESHOLDS_DEG = (15, 30, 60, 90)


def heading_changes(yaw: np.ndarray, segments, k: int) -> np.ndarray:
    """|wrapped yaw change| in degrees of every pair (t, t + k) inside one segment."""
    out = []
    for a, b in segments:
        y = np.asarray(yaw[a:b], np.float64)
        if len(y) > k:
            out.append(np.abs((y[k:] - y[:-k] + np.pi) % (2 * np.pi) - np.pi))
    return np.degrees(np.concatenate(out)) if out else np.zeros(0)


def bands(max_label: int) -> list[tuple[int, int]]:
    """Label bands (inclusive, clipped to max_label): each of 1-3 (under the stop threshold),
    1-3 together, 4-8, 9-max."""
    out = [(1, 1), (2, 2), (3, 3), (1, 3), (4, 8), (9, max_label)]
    clipped = [(lo, min(hi, max_label)) for lo, hi in out if lo <= max_label]
    return list(dict.fromkeys(clipped))  # max_label < 3 makes some bands the same


def pair_heading_table(files, max_label: int = 20) -> dict:
    """{"bands": [{"labels": [lo, hi], "pairs": n, "over_deg": {15: share, ...}, "median_deg"}],
    "files": used, "skipped": [(file, reason)]}"""
    import h5py

    per_k = {k: [] for k in range(1, max_label + 1)}
    skipped, used = [], 0
    for path in files:
        try:
            idx = recon_h5.index_file(path, check_images=False)
        except recon_h5.BadFileError as e:
            skipped.append((str(path), str(e)))
            continue
        with h5py.File(path, "r", locking=False) as f:
            if YAW_KEY not in f:
                skipped.append((str(path), f"no {YAW_KEY}"))
                continue
            yaw = np.asarray(f[YAW_KEY][()], np.float64)
        used += 1
        for k in per_k:
            per_k[k].append(heading_changes(yaw, idx.segments, k))
    rows = []
    for lo, hi in bands(max_label):
        d = np.concatenate([x for k in range(lo, hi + 1) for x in per_k[k]] or [np.zeros(0)])
        rows.append(
            {
                "labels": [lo, hi],
                "pairs": int(d.size),
                "over_deg": {t: float(np.mean(d > t)) if d.size else None for t in THRESHOLDS_DEG},
                "median_deg": float(np.median(d)) if d.size else None,
            }
        )
    return {"bands": rows, "files": used, "skipped": skipped}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", required=True, help="directory of RECON-layout .hdf5 files")
    ap.add_argument("--max-label", type=int, default=20, help="largest label k in steps")
    ap.add_argument("--out", help="write the table as JSON here")
    args = ap.parse_args(argv)
    if args.max_label < 1:
        ap.error(f"--max-label must be >= 1, got {args.max_label}")
    files = recon_h5.list_files(args.data)
    table = pair_heading_table(files, args.max_label)
    print(f"{table['files']} files ({len(table['skipped'])} skipped) in {args.data}")
    print("labels  pairs    " + "  ".join(f"> {t:>2} deg" for t in THRESHOLDS_DEG) + "  median")
    for r in table["bands"]:
        lo, hi = r["labels"]
        name = f"{lo}" if lo == hi else f"{lo}-{hi}"
        shares = "  ".join(
            "     -  " if r["over_deg"][t] is None else f"{r['over_deg'][t]:>8.1%}"
            for t in THRESHOLDS_DEG
        )
        med = "-" if r["median_deg"] is None else f"{r['median_deg']:.1f}"
        print(f"{name:>6}  {r['pairs']:>7}  {shares}  {med}")
    for path, why in table["skipped"][:5]:
        print(f"skipped {path}: {why}")
    if args.out:
        Path(args.out).write_text(json.dumps(table, indent=1))
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
