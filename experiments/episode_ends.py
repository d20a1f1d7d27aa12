"""Where exploration episodes end: found, stopped falsely, passed the goal unrecognised, or ran
out of time far from it, per method (and per goal distance), from a table's results.json.

    python experiments/episode_ends.py --results docs/gpu_runs/table1_s15/results.json \
        --out docs/gpu_runs/table1_s15/episode_ends.png

The agent's stop test and its exploration are judged apart: "found" = it stopped inside the
success radius; "false stop" = it believed it was at the goal anywhere else (the run ends, a
failure); "passed" = it came within the success radius at some moment (closest_approach_m)
and drove on; "near" = closest approach within 3 m but never inside the radius; "far" = the
rest. The categories are exclusive and cover every episode (found first, then false stop,
passed, near, far). For false stops it also gives how far from the goal they were (rows with
end_distance_m: median, and how many within 3 m, i.e. just outside the radius). The picture:
per method, the cumulative share of episodes whose closest approach to the goal is under x
metres, with the success radius marked, beside the stacked categories. Also reads `recon
explore`'s results.json (a list of rows) and `recon sweep`'s rows. 2-core CPU: about 2 s.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import common  # noqa: F401  (puts the repo on sys.path)
import numpy as np
from common import pyplot

from recon_jax.errors import UserError
from recon_jax.metrics import EPISODE_ENDS as KINDS
from recon_jax.metrics import SUCCESS_RADIUS_M as RADIUS_M
from recon_jax.metrics import episode_end as kind


def summarize(rows: list[dict]) -> dict:
    """{"n", every KINDS count, "median_closest_m"} of some episodes."""
    counts = {k: 0 for k in KINDS}
    for r in rows:
        counts[kind(r)] += 1
    close = [r["closest_approach_m"] for r in rows if r.get("closest_approach_m") is not None]
    # How far from the goal the false stops were (rows from before end_distance_m: None).
    ends = [r["end_distance_m"] for r in rows
            if kind(r) == "false stop" and r.get("end_distance_m") is not None]  # fmt: skip
    return {"n": len(rows), **counts,
            "median_closest_m": float(np.median(close)) if close else None,
            "false_stop_median_m": float(np.median(ends)) if ends else None,
            "false_stops_within_3m": sum(e < 3.0 for e in ends) if ends else None}  # fmt: skip


def load_rows(path: Path) -> list[dict]:
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise UserError(f"{path}: unreadable results ({e})") from None
    rows = data["rows"] if isinstance(data, dict) and "rows" in data else data
    if not isinstance(rows, list) or not rows or not all(isinstance(r, dict) for r in rows):
        raise UserError(f"{path}: no episode rows (expected a table's results.json)")
    need = {"explore_success", "closest_approach_m"}
    if missing := need - set(rows[0]):
        raise UserError(f"{path}: rows lack {', '.join(sorted(missing))}")
    return [{"method": "recon", **r} for r in rows]


def report(rows: list[dict]) -> dict:
    methods = list(dict.fromkeys(r["method"] for r in rows))
    out = {}
    for m in methods:
        mine = [r for r in rows if r["method"] == m]
        dists = sorted({r["goal_distance_arg"] for r in mine if r.get("goal_distance_arg")})
        out[m] = {"all": summarize(mine),
                  "by_distance": {f"{d:g}": summarize([r for r in mine
                                                        if r.get("goal_distance_arg") == d])
                                  for d in dists}}  # fmt: skip
    return out


def plot(rows: list[dict], rep: dict, path: Path) -> None:
    plt = pyplot()
    fig, (a0, a1) = plt.subplots(1, 2, figsize=(12, 4.5))
    xs = np.linspace(0.0, 30.0, 301)
    for m in rep:
        close = np.array([r["closest_approach_m"] for r in rows if r["method"] == m], float)
        a0.plot(xs, [(close < x).mean() for x in xs], label=m)
    a0.axvline(RADIUS_M, color="k", ls="--", lw=1)
    a0.text(RADIUS_M + 0.3, 0.02, "success radius", fontsize=8)
    a0.set_xlabel("closest approach to the goal while exploring (m)")
    a0.set_ylabel("share of episodes")
    a0.set_ylim(0, 1)
    a0.legend()
    bottom = np.zeros(len(rep))
    for k in KINDS:
        vals = np.array([rep[m]["all"][k] / rep[m]["all"]["n"] for m in rep])
        a1.bar(list(rep), vals, bottom=bottom, label=k)
        bottom += vals
    a1.set_ylabel("share of episodes")
    # Eight method names side by side overlap unless turned.
    a1.tick_params(axis="x", labelrotation=30)
    a1.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    a1.set_title("how exploration ended")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--results", required=True, help="a results.json with episode rows")
    p.add_argument("--out", help="picture (.png); the numbers go to the same name .json")
    args = p.parse_args(argv)
    rows = load_rows(Path(args.results))
    rep = report(rows)
    print(f"{'method':<18}{'n':>5}" + "".join(f"{k:>12}" for k in KINDS) + f"{'median m':>10}")
    for m, r in rep.items():
        a = r["all"]
        print(f"{m:<18}{a['n']:>5}" + "".join(f"{a[k]:>12}" for k in KINDS)
              + f"{a['median_closest_m']:>10.1f}")  # fmt: skip
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        plot(rows, rep, out)
        out.with_suffix(".json").write_text(json.dumps(rep, indent=1))
        print(f"wrote {out} and {out.with_suffix('.json')}")
    return 0


if __name__ == "__main__":
    common.entry(main)
