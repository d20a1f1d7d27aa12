"""`recon demo`: the main job on an embedded default, what `make demo` runs.

1. The shipped pretrained model (data/pretrained, trained by the project's own pipeline: see
   data/README.md) explores a few held-out simulated worlds (Alg. 1) and navigates back
   to their goals with the graph it built (Alg. 2): `recon explore` with small settings.
2. The model is exported for the robot (`recon export`: ONNX + metadata, parity-checked).
3. The shim (recon_jax.robot, no JAX) scores one goal photo of the run, to show the export works.
Then it says where everything is. Sized to finish on a 2-core CPU in a few minutes.
"""

from __future__ import annotations

import argparse
from pathlib import Path

DEFAULT_CHECKPOINT = Path(__file__).resolve().parents[2] / "data" / "pretrained"


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "demo",
        help="explore held-out worlds with the shipped model, navigate back, export it",
        description=__doc__.splitlines()[0],
    )
    p.add_argument("--out", default="demo_out", help="output directory (default demo_out)")
    p.add_argument("--checkpoint", default=str(DEFAULT_CHECKPOINT), help="model checkpoint")
    p.add_argument("--worlds", type=int, default=3, help="held-out worlds (default 3)")
    p.add_argument("--goal-distance", type=float, default=12.0, help="start-goal distance, m")
    p.add_argument("--size-m", type=float, default=None, help="world size, m (explore's default)")
    p.add_argument("--max-minutes", type=float, default=3.0, help="exploration time limit")
    p.add_argument("--nav-max-minutes", type=float, default=1.5, help="navigation time limit")
    p.add_argument(
        "--finetune", action="store_true",
        help="fine-tune while exploring (Alg. 1 line 13); off by default: a CPU backward pass of "
        "the two MobileNets costs seconds per step, which would dominate a CPU demo",
    )  # fmt: skip
    p.add_argument("--seed", type=int, default=0, help="world seed")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import json

    from recon_jax.cli import build_parser
    from recon_jax.errors import UserError

    out = Path(args.out)
    ckpt = Path(args.checkpoint)
    if not ckpt.exists():
        raise UserError(f"{ckpt}: shipped checkpoint not found (is this a full clone?)")
    explore_out, export_out = out / "explore", out / "export"
    parser = build_parser()
    explore_args = parser.parse_args(
        [
            "explore",
            "--checkpoint", str(ckpt),
            "--worlds", str(args.worlds),
            "--split", "heldout",
            "--seed", str(args.seed),
            "--goal-distance", str(args.goal_distance),
            "--max-minutes", str(args.max_minutes),
            "--nav-max-minutes", str(args.nav_max_minutes),
            "--out", str(explore_out),
        ]
        + ([] if args.size_m is None else ["--size-m", str(args.size_m)])
        + ([] if args.finetune else ["--no-finetune"])
    )  # fmt: skip
    print(f"[1/3] exploring {args.worlds} held-out worlds with {ckpt}")
    status = explore_args.func(explore_args)
    if status:  # interrupted: what was explored is written, the rest of the demo is skipped
        return status

    print(f"[2/3] exporting the model for the robot to {export_out}")
    from recon_jax.export import export_checkpoint

    export_checkpoint(ckpt, export_out)

    print("[3/3] the robot shim (numpy + onnxruntime, no JAX) on frames of the run")
    import numpy as np

    from recon_jax.robot import ExportedModel

    shim = ExportedModel(export_out)
    results = json.loads((explore_out / "results.json").read_text())
    graph_file = explore_out / f"world_{results[0]['world']}" / "graph.npz"
    with np.load(graph_file, allow_pickle=False) as g:
        nodes = g["node_obs"][g["valid"]][:6]
    start = nodes[0]
    dist, _ = shim.distances(start, shim.features(start[None]), nodes)
    print(f"      predicted steps from the start frame to the first graph nodes of "
          f"{graph_file.parent.name}: {[round(float(x), 1) for x in dist]}")  # fmt: skip

    ok = sum(bool(r["success"]) for r in results)
    print()
    print(f"Done: {ok}/{len(results)} worlds reached their goal again after exploring.")
    print(f"  results      {explore_out / 'results.json'}")
    print(f"  pictures     {explore_out}/world_<i>/map.png, camera_strip.png")
    print(f"  robot export {export_out}/ (encoder.onnx, decoder.onnx, metadata.json)")
    print(f"  try it       python -m recon_jax.robot.predict --export {export_out} "
          f"--obs IMAGE --goal IMAGE")  # fmt: skip
    return 0
