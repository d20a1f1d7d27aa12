"""Per-step loss and gradient norm of `bench_train.py` runs, one curve per configuration.

bench_train keeps every timed step's metrics in its JSON ("trace"); this draws them so a long
precision check (e.g. `gpu_benchmarks.sh mixedlong`: depthwise mixed against conv32 for 1,500
steps) can be read at a glance: where a curve goes non-finite, and whether one configuration
falls more slowly than another.

    python experiments/plot_train_trace.py run_a.json [run_b.json ...] --out trace.png

Prints, per configuration, the loss at the first step, at the middle and at the end (a
smoothed mean over the last tenth of the steps) and the first non-finite step.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
from common import pyplot


def load_traces(paths: list[Path]) -> list[dict]:
    """One entry per train_step row with a trace: its label and per-step series (floats)."""
    rows = []
    for path in paths:
        try:
            data = json.loads(Path(path).read_text())
        except (OSError, json.JSONDecodeError) as err:
            raise SystemExit(f"{path}: not a bench_train JSON ({err})") from None
        if "train_step" not in data:
            raise SystemExit(f"{path}: no 'train_step' rows (not a bench_train JSON)")
        for r in data["train_step"]:
            trace = r.get("trace") or {}
            if "loss" not in trace:
                continue
            label = f"{r['dtype']} batch {r['batch_size']} depthwise {r['depthwise']}"
            series = {k: np.asarray(v, float) for k, v in trace.items()}
            rows.append({"label": label, "device": data.get("device_kind", "?"),
                         "samples_per_s": r.get("samples_per_s"), "series": series})  # fmt: skip
    if not rows:
        raise SystemExit(f"{', '.join(map(str, paths))}: no row has a per-step trace")
    return rows


def summarize(series: np.ndarray) -> dict:
    """First value, middle value, mean of the last tenth, first non-finite index (or None)."""
    bad = np.flatnonzero(~np.isfinite(series))
    tail = series[-max(1, len(series) // 10) :]
    return {"first": float(series[0]), "middle": float(series[len(series) // 2]),
            "last_tenth_mean": float(np.mean(tail)),
            "first_nonfinite": int(bad[0]) if bad.size else None}  # fmt: skip


def plot(rows: list[dict], out: Path, keys=("loss", "grad_norm")) -> None:
    plt = pyplot()
    fig, axes = plt.subplots(1, len(keys), figsize=(6 * len(keys), 4), squeeze=False)
    for ax, key in zip(axes[0], keys, strict=True):
        for r in rows:
            y = r["series"].get(key)
            if y is None:
                continue
            ax.plot(np.arange(len(y)), y, lw=0.8, label=r["label"])
        ax.set_xlabel("step")
        ax.set_ylabel(key)
        if key == "grad_norm":
            ax.set_yscale("log")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8)
    fig.suptitle(f"bench_train per-step trace ({rows[0]['device']})")
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("runs", nargs="+", type=Path, help="bench_train --out JSON files")
    ap.add_argument("--out", type=Path, default=Path("train_trace.png"))
    args = ap.parse_args(argv)
    rows = load_traces(args.runs)
    for r in rows:
        s = summarize(r["series"]["loss"])
        nf = s["first_nonfinite"]
        rate = r["samples_per_s"]
        rate = "" if rate is None or math.isnan(rate) else f"  {rate:,.0f} samples/s"
        print(f"{r['label']:40s} {len(r['series']['loss'])} steps  loss {s['first']:.2f} -> "
              f"{s['middle']:.2f} (middle) -> {s['last_tenth_mean']:.2f} (last tenth mean)  "
              f"first non-finite: {'none' if nf is None else nf}{rate}")  # fmt: skip
    plot(rows, args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
