"""Where the robot turned in place during `recon explore` runs, and how far from the goal.

    python experiments/look_turns.py runs/look16_seed0 [runs/look16_seed1 ...]

With `--look-trigger-steps` the robot turns in place one full turn whenever the goal seems near
(ExploreConfig.look_trigger_steps); the exploration rows do not record when that happened, but
the saved routes do (world_<i>/trajectory.npy: x, y, yaw per control step). A turn in place is a
window of `--window` steps over which the robot moved less than `--max-move-m` and its heading
changed by more than `--min-turn-rad` (a full look-around at 2 rad/s is 12.6 steps at 4 Hz;
the collision back-up turns for 1 s only, and driving turns move the robot). Windows do not
overlap. Per directory: turns per run, how many within 3 m and within the success radius of the
goal, and how many of the runs that passed within the radius without stopping turned there.
2-core CPU: about a second per 25 runs.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import common  # noqa: F401  (puts the repo on sys.path)
import numpy as np

from recon_jax.metrics import SUCCESS_RADIUS_M


def turns_in_place(traj, window=12, max_move_m=0.5, min_turn_rad=5.5):
    """Start steps of non-overlapping windows in which the robot turned in place.

    traj: [T, 3] (x, y, yaw) per control step."""
    xy, yaw = traj[:, :2], np.unwrap(traj[:, 2])
    starts, t = [], 0
    while t + window < len(traj):
        moved = np.linalg.norm(xy[t + window] - xy[t])
        turned = abs(yaw[t + window] - yaw[t])
        if moved < max_move_m and turned > min_turn_rad:
            starts.append(t)
            t += window
        else:
            t += 1
    return starts


def summarize(run_dir: Path, window=12, max_move_m=0.5, min_turn_rad=5.5) -> dict:
    rows = json.loads((run_dir / "results.json").read_text())
    total = within_3m = within_radius = passed = passed_with_turn = 0
    for r in rows:
        world = run_dir / f"world_{r['world']}"
        traj = np.load(world / "trajectory.npy")
        goal = np.array(json.loads((world / "episode.json").read_text())["goal"][:2])
        dists = [
            float(np.linalg.norm(traj[s + window // 2, :2] - goal))
            for s in turns_in_place(traj, window, max_move_m, min_turn_rad)
        ]
        total += len(dists)
        within_3m += sum(d < 3.0 for d in dists)
        within_radius += sum(d < SUCCESS_RADIUS_M for d in dists)
        if r["closest_approach_m"] < SUCCESS_RADIUS_M and not r["explore_success"]:
            passed += 1
            passed_with_turn += any(d < SUCCESS_RADIUS_M for d in dists)
    return {
        "runs": len(rows),
        "turns": total,
        "turns_per_run": total / max(len(rows), 1),
        "turns_within_3m": within_3m,
        "turns_within_radius": within_radius,
        "passed_runs": passed,
        "passed_runs_with_a_turn_inside": passed_with_turn,
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("runs", nargs="+", help="`recon explore --out` directories")
    p.add_argument("--window", type=int, default=12)
    p.add_argument("--max-move-m", type=float, default=0.5)
    p.add_argument("--min-turn-rad", type=float, default=5.5)
    args = p.parse_args()
    for d in args.runs:
        path = Path(d)
        if not (path / "results.json").is_file():
            raise SystemExit(f"{path}: no results.json (not a `recon explore --out` directory)")
        print(d, json.dumps(summarize(path, args.window, args.max_move_m, args.min_turn_rad)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
