"""Does a model know a place again under another light? Pairs across the Sec. 5.2 conditions.

    python experiments/light_pairs.py --checkpoints data/pretrained,RUN/checkpoints/2500 \
        --names shipped,jitter --out runs/light_pairs [--worlds 16] [--steps 120] [--seed 5] \
        [--conditions sunny,overcast,twilight,recolor]

Collects the same held-out random walks (`recon collect`, one seed) once per condition: only
the pictures differ (sunny, overcast, twilight, recolor: recon_jax/sim/conditions.py). Then,
per model and condition, experiments/eval_distance.py scores pairs whose o_t is seen under the
condition and whose o_g under sunny light: the goal photo taken before the change, as in the
paper's non-stationary test. Reported per cell: goal AUC (predicted distance separating pairs
<= 3 steps apart from far ones), the rate of Alg. 1's stop test (predicted distance < delta1)
for pairs <= 3 steps apart and for far pairs, mean predicted distance of pairs <= 3 steps
apart, distance MAE and Spearman over pairs within the horizon. The sunny row is the model's
ordinary held-out accuracy: a condition's row against it is the loss to the change.

Writes OUT/data_<condition>/ (the collections; a rerun reuses them), OUT/light_pairs.json,
OUT/light_pairs.md (the table) and OUT/light_pairs.png (AUC and stop rates per condition and
model, with one frame of world 0 under each condition). 2-core CPU: ~40 s per condition to
collect 16 worlds x 120 steps at 64x48, ~15 s per model and condition to score.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import common  # noqa: F401  (puts the repo on sys.path)
import eval_distance
import numpy as np
from common import device_line, entry, pyplot, say, write_json

from recon_jax.errors import UserError

KEYS = ("goal_auc", "stop_near", "stop_far", "near_mean_pred", "distance_mae", "spearman")


def collect_conditions(out: Path, conditions, *, worlds, steps, seed, image_size, size_m):
    from recon_jax.sim.collect import collect
    from recon_jax.sim.scenes import generate_worlds

    base = generate_worlds(worlds, split="heldout", seed=seed, size_m=size_m)
    for c in conditions:
        t0 = time.time()
        collect(
            out / f"data_{c}", base, steps=steps, chunk_steps=steps, seed=seed,
            image_size=image_size, progress=False, lighting=c,
        )  # fmt: skip
        say("collect", f"{c}: {time.time() - t0:.0f} s")


def cell(res: dict, delta1: float) -> dict:
    """The table's numbers from one eval_distance.evaluate result."""
    stop = res["stop_test"][str(int(delta1))]
    return {
        "goal_auc": res["goal_auc_near3_vs_far"],
        "stop_near": stop["d_le_3"],
        "stop_far": stop["far"],
        "near_mean_pred": res["buckets"]["0-3"]["mean_pred"],
        "distance_mae": res["distance_mae"],
        "spearman": res["spearman"],
    }


def table(rows: list[dict]) -> str:
    head = "| model | o_t seen under (o_g sunny) | goal AUC | stop, <= 3 steps | stop, far |"
    head += " mean predicted, <= 3 steps | distance MAE | Spearman |"
    lines = [head, "|" + "---|" * 8]
    for r in rows:
        lines.append(
            f"| {r['model']} | {r['condition']} | {r['goal_auc']:.3f} | {r['stop_near']:.0%} | "
            f"{r['stop_far']:.1%} | {r['near_mean_pred']:.1f} | {r['distance_mae']:.2f} | "
            f"{r['spearman']:.3f} |"
        )
    return "\n".join(lines)


def plot(rows, models, conditions, frames, path: Path, delta1: float) -> None:
    plt = pyplot()
    n = len(conditions)
    fig = plt.figure(figsize=(4 + 3 * n, 6.5))
    grid = fig.add_gridspec(2, 2 * n, height_ratios=[3, 1.3])  # two charts over n frames
    x = np.arange(n)
    width = 0.8 / len(models)
    for j, (key, title) in enumerate(
        [("goal_auc", "goal AUC (<= 3 steps vs far)"), ("stop_near", f"stop test d < {delta1:g}")]
    ):
        ax = fig.add_subplot(grid[0, j * n : (j + 1) * n])
        for k, m in enumerate(models):
            v = [next(r[key] for r in rows if r["model"] == m and r["condition"] == c)
                 for c in conditions]  # fmt: skip
            ax.bar(x + (k - (len(models) - 1) / 2) * width, v, width, label=m)
        if key == "goal_auc":
            ax.axhline(0.5, color="grey", lw=0.8, ls="--")
        ax.set_xticks(x, conditions)
        ax.set_ylim(0, 1)
        ax.set_title(title + (", pairs <= 3 steps apart" if key == "stop_near" else ""))
        ax.legend(fontsize=8)
    for j, c in enumerate(conditions):
        ax = fig.add_subplot(grid[1, 2 * j : 2 * j + 2])
        ax.imshow(frames[c])
        ax.set_title(f"{c} (world 0)", fontsize=9)
        ax.axis("off")
    fig.suptitle("o_t under each condition, o_g the sunny photo of the same walk")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoints", required=True, help="comma-separated checkpoints")
    p.add_argument("--names", help="comma-separated names for the table (default: the paths)")
    p.add_argument("--out", required=True)
    p.add_argument("--worlds", type=int, default=16)
    p.add_argument("--steps", type=int, default=120)
    p.add_argument("--seed", type=int, default=5)
    p.add_argument("--size-m", type=float, default=60.0)
    p.add_argument("--conditions", default="sunny,overcast,twilight,recolor")
    p.add_argument("--delta1", type=float, default=4.0, help="the stop test's threshold (steps)")
    args = p.parse_args(argv)
    ckpts = args.checkpoints.split(",")
    names = args.names.split(",") if args.names else ckpts
    conditions = args.conditions.split(",")
    if len(names) != len(ckpts):
        raise UserError(f"--names: {len(names)} names for {len(ckpts)} checkpoints")
    if "sunny" not in conditions:
        raise UserError("--conditions: must include sunny (the goal photos' light)")
    if int(args.delta1) != args.delta1 or not 2 <= args.delta1 <= 8:
        raise UserError(f"--delta1 {args.delta1}: a whole number of steps in 2..8")
    for c in ckpts:
        if not Path(c).exists():
            raise UserError(f"--checkpoints: {c} does not exist")
    from recon_jax.checkpoint import read_configs, resolve_step_dir

    model_cfg, _ = read_configs(resolve_step_dir(ckpts[0]))
    size = (model_cfg.image_width, model_cfg.image_height)
    say("device", device_line())
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    collect_conditions(
        out, conditions, worlds=args.worlds, steps=args.steps, seed=args.seed, image_size=size,
        size_m=args.size_m,
    )  # fmt: skip
    rows = []
    for name, ck in zip(names, ckpts, strict=True):
        for c in conditions:
            t0 = time.time()
            res = eval_distance.evaluate(ck, out / f"data_{c}", goal_data=out / "data_sunny")
            rows.append({"model": name, "checkpoint": ck, "condition": c,
                         **cell(res, args.delta1)})  # fmt: skip
            say("score", f"{name} / {c}: AUC {rows[-1]['goal_auc']:.3f} ({time.time() - t0:.0f} s)")
    import h5py

    from recon_jax.data import recon_h5

    frames = {}
    for c in conditions:
        path = sorted((out / f"data_{c}").glob("jackal_*.hdf5"))[0]
        with h5py.File(path, "r") as h:
            frames[c] = recon_h5.read_frames(h, [min(20, args.steps - 1)], None)[0]
    write_json(out / "light_pairs.json", {"settings": vars(args), "rows": rows})
    md = table(rows)
    (out / "light_pairs.md").write_text(md + "\n")
    plot(rows, names, conditions, frames, out / "light_pairs.png", args.delta1)
    print(md)
    return 0


if __name__ == "__main__":
    entry(main)
