"""`recon collect`: random-walk data collection in simulated worlds, RECON release layout."""

from __future__ import annotations

import argparse


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "collect",
        help="collect random-walk trajectories in simulated worlds (RECON-layout HDF5)",
        description="Time-correlated random walk with collision back-ups in N procedural worlds; "
        "one HDF5 file per (world, chunk); rerun the same command to resume a killed run.",
    )
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--worlds", type=int, default=4, help="number of worlds (simulated together)")
    p.add_argument("--steps", type=int, required=True, help="commands per world (4 Hz)")
    p.add_argument("--family", default=None, help="scene family (default: cycle the split's)")
    p.add_argument("--split", default="train", help="train | heldout")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--image-size", default="160x120", help="WxH of the stored frames")
    p.add_argument("--chunk-steps", type=int, default=200, help="commands per file")
    p.add_argument("--size-m", type=float, default=100.0, help="side of each square map (m)")
    p.add_argument(
        "--turn-frac", type=float, default=0.7,
        help="random-walk turn targets up to this fraction of the max turn rate (default 0.7)",
    )  # fmt: skip
    p.add_argument(
        "--spin-share", type=float, default=0.0,
        help="share of random-walk targets that turn in place (0.7 x max turn rate): one "
        "place seen under many headings (default 0: the walk of earlier collections)",
    )  # fmt: skip
    p.add_argument(
        "--lighting", default="sunny",
        help="sunny (default) | varied (each world its own mix of sunny, overcast and twilight) | "
        "overcast | twilight | recolor (the Sec. 5.2 conditions; same trajectories per seed)",
    )  # fmt: skip
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=run)


def _image_size(text: str) -> tuple[int, int]:
    from recon_jax.errors import UserError

    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise UserError(f"--image-size {text!r}: expected WxH, e.g. 160x120") from None
    if not (16 <= w <= 1280 and 16 <= h <= 960):
        raise UserError(f"--image-size {text!r}: width and height must be in 16..1280 / 16..960")
    return w, h


def check_args(args: argparse.Namespace) -> tuple[int, int]:
    from recon_jax.errors import UserError

    if args.worlds < 1:
        raise UserError(f"--worlds: must be >= 1, got {args.worlds}")
    if args.steps < 2:
        raise UserError(f"--steps: must be >= 2, got {args.steps}")
    if args.chunk_steps < 2:
        raise UserError(f"--chunk-steps: must be >= 2, got {args.chunk_steps}")
    if args.seed < 0:
        raise UserError(f"--seed: must be >= 0, got {args.seed}")
    if not 0 <= args.turn_frac <= 1:
        raise UserError(f"--turn-frac: must be in [0, 1], got {args.turn_frac}")
    if not 0 <= args.spin_share <= 1:
        raise UserError(f"--spin-share: must be in [0, 1], got {args.spin_share}")
    from recon_jax.sim.conditions import LIGHTINGS

    if args.lighting not in LIGHTINGS:
        raise UserError(f"--lighting {args.lighting!r}: choose from {', '.join(LIGHTINGS)}")
    return _image_size(args.image_size)


def run(args: argparse.Namespace) -> int:
    size = check_args(args)
    from recon_jax.sim.scenes import generate_worlds

    worlds = generate_worlds(
        args.worlds, family=args.family, split=args.split, seed=args.seed, size_m=args.size_m
    )
    try:
        paths = _collect(args, size, worlds, spent := {})
    except KeyboardInterrupt:
        _interrupted(args.out)
    if spent.get("chunks"):
        print(
            f"collect: {spent['chunks']} chunk(s); env built in {spent['build_s']:.1f} s, first "
            f"rollout compiled in {spent['compile_s']:.1f} s, waited {spent['simulate_s']:.1f} s "
            f"for the device, wrote files for {spent['write_s']:.1f} s"
        )
    print(f"{len(paths)} files in {args.out}")
    return 0


def _collect(args, size, worlds, spent: dict):
    from recon_jax.sim.collect import WalkConfig, collect

    return collect(
        args.out,
        worlds,
        steps=args.steps,
        chunk_steps=args.chunk_steps,
        seed=args.seed,
        image_size=size,
        progress=not args.no_progress,
        walk=WalkConfig(angular_frac=args.turn_frac, spin_share=args.spin_share),
        lighting=args.lighting,
        timings=spent,
    )


def _interrupted(out) -> None:
    """Ctrl-C: the files written so far are whole (each is written under a temporary name and
    renamed; the writes in progress finished while the exception unwound) and a rerun resumes
    from them. Exits at once: the next chunk is still running on the device and its renderer
    would be torn down under it on a normal exit (MJX's FFI callback then raised KeyError and
    JAX's exit handlers printed three tracebacks)."""
    import os
    import sys
    from pathlib import Path

    n = len(list(Path(out).glob("jackal_*.hdf5")))
    sys.stdout.flush()
    sys.stderr.write(
        f"recon collect: interrupted; {n} file(s) in {out}; rerun the same command to resume\n"
    )
    sys.stderr.flush()
    os._exit(130)
