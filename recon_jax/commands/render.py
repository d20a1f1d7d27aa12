"""`recon render`: top-down map, camera frames and (optionally) an animation of one world."""

from __future__ import annotations

import argparse


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "render",
        help="draw a simulated world: map.png, frames.png (last: goal photo), rollout.gif",
    )
    p.add_argument("--family", required=True, help="scene family")
    p.add_argument("--split", default="train", help="train | heldout")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--frames", type=int, default=32, help="random-walk commands to render")
    p.add_argument("--video", action="store_true", help="also write rollout.gif")
    p.add_argument("--image-size", default="160x120", help="WxH camera frames")
    p.add_argument(
        "--condition", default=None, help="sunny|overcast|twilight|recolor|new_obstacles"
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from recon_jax.commands.collect import _image_size
    from recon_jax.errors import UserError

    size = _image_size(args.image_size)
    if not 1 <= args.frames <= 2000:
        raise UserError(f"--frames: must be in 1..2000, got {args.frames}")
    if args.seed < 0:
        raise UserError(f"--seed: must be >= 0, got {args.seed}")
    from recon_jax.sim.conditions import apply_condition
    from recon_jax.sim.render_tools import render_world
    from recon_jax.sim.scenes import generate_worlds

    worlds = generate_worlds(1, family=args.family, split=args.split, seed=args.seed)
    if args.condition:
        worlds = apply_condition(worlds, args.condition, args.seed)
    for p in render_world(
        args.out, worlds, frames=args.frames, seed=args.seed, image_size=size, video=args.video
    ):
        print(p)
    return 0
