"""`recon data {stats,cache,import-rosbag,synth}`: inspect, pre-decode, import and fake datasets."""

from __future__ import annotations

import argparse


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("data", help="inspect, cache, import (rosbag) or synthesise data")
    sub = p.add_subparsers(dest="data_verb", required=True, parser_class=type(p))

    s = sub.add_parser("stats", help="files, frames, trajectories, sessions, skipped files")
    s.add_argument("dir", help="folder of RECON-layout .hdf5 files (searched recursively)")
    s.add_argument("--json", action="store_true", help="print exactly one JSON object")
    s.add_argument("--val-fraction", type=float, default=0.1)
    s.add_argument(
        "--image-check",
        choices=("none", "quick", "full"),
        default="quick",
        help="quick: JPEG markers and headers (default); full: decode every frame (slow)",
    )
    s.set_defaults(func=run, data_func=_stats)

    c = sub.add_parser("cache", help="pre-decode frames at the model resolution (.npy per file)")
    c.add_argument("dir")
    c.add_argument("--image-size", default="160x120", help="WxH (default 160x120)")
    c.add_argument(
        "--workers",
        type=int,
        default=0,
        help="decode in this many processes (default: in this one)",
    )
    c.add_argument("--no-progress", action="store_true", help="no progress bar")
    c.set_defaults(func=run, data_func=_cache)

    r = sub.add_parser("import-rosbag", help="convert a ROS1/ROS2 bag to a RECON-layout file")
    r.add_argument("bag", help="ROS1 .bag file or ROS2 bag folder (metadata.yaml)")
    r.add_argument("--image-topic", required=True)
    r.add_argument("--cmd-topic", required=True, help="geometry_msgs/Twist or TwistStamped")
    r.add_argument("--odom-topic", required=True, help="nav_msgs/Odometry")
    r.add_argument("--out", required=True, help="output folder")
    r.add_argument("--rate", type=float, default=4.0, help="resampling rate, Hz (default 4)")
    r.add_argument("--image-size", default=None, help="WxH to resize to (default: native)")
    r.add_argument(
        "--session",
        default=None,
        help="YYYY-MM-DD-HH-MM-SS session name (default: the first frame's UTC time); give the "
        "chunks of one split drive the same one so they stay on one side of the train/val split",
    )
    r.set_defaults(func=run, data_func=_import_rosbag)

    y = sub.add_parser("synth", help="write a small synthetic RECON-layout dataset")
    y.add_argument("out")
    y.add_argument("--sessions", type=int, default=3)
    y.add_argument("--files-per-session", type=int, default=2)
    y.add_argument("--steps", type=int, default=40)
    y.add_argument("--image-size", default="160x120", help="WxH of the stored JPEGs")
    y.add_argument("--seed", type=int, default=0)
    y.set_defaults(func=run, data_func=_synth)


def run(args: argparse.Namespace) -> int:
    return args.data_func(args)


def _size(text: str | None) -> tuple[int, int] | None:
    """'WxH' -> (W, H) for data files (any positive size; the model's constraints don't apply)."""
    if text is None:
        return None
    from recon_jax.errors import UserError

    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise UserError(f"--image-size {text!r}: expected WxH, e.g. 160x120") from None
    if w < 1 or h < 1:
        raise UserError(f"--image-size {text!r}: both sides must be positive")
    return w, h


def _stats(args) -> int:
    import json

    from recon_jax.data.pipeline import scan_dataset
    from recon_jax.errors import UserError

    if not 0 <= args.val_fraction < 1:
        raise UserError(f"--val-fraction {args.val_fraction}: must be in [0, 1)")

    summary = scan_dataset(args.dir, val_fraction=args.val_fraction, check_images=args.image_check)
    if args.json:
        d = summary.to_json_dict()
        keys = ("files_ok", "frames", "trajectories", "sessions", "skipped")
        print(json.dumps({k: d[k] for k in keys}))
    else:
        print(summary.format())
    return 0


def _cache(args) -> int:
    from recon_jax.data.cache import write_cache
    from recon_jax.errors import UserError

    w, h = _size(args.image_size)
    from pathlib import Path

    if not Path(args.dir).is_dir():
        raise UserError(f"{args.dir}: no such data directory")
    written, skipped = write_cache(
        args.dir, (h, w), workers=args.workers, progress=not args.no_progress
    )
    print(f"cached {written} file(s) at {w}x{h}; skipped {len(skipped)}")
    for f, r in skipped:
        print(f"  skipped {f}: {r}")
    return 0


def _import_rosbag(args) -> int:
    from recon_jax.data.rosbag import import_rosbag

    out = import_rosbag(
        args.bag,
        image_topic=args.image_topic,
        cmd_topic=args.cmd_topic,
        odom_topic=args.odom_topic,
        out_dir=args.out,
        rate=args.rate,
        image_size=_size(args.image_size),
        session=args.session,
    )
    print(out)
    return 0


def _synth(args) -> int:
    from recon_jax.data.synthetic import write_synthetic_dataset
    from recon_jax.errors import UserError

    for flag, value, least in (
        ("--sessions", args.sessions, 1),
        ("--files-per-session", args.files_per_session, 1),
        ("--steps", args.steps, 5),  # a file ends in 3 collision steps; >= 2 must remain
    ):
        if value < least:
            raise UserError(f"{flag} {value}: must be >= {least}")
    w, h = _size(args.image_size)
    paths = write_synthetic_dataset(
        args.out,
        sessions=args.sessions,
        files_per_session=args.files_per_session,
        num_steps=args.steps,
        image_hw=(h, w),
        seed=args.seed,
    )
    print(f"wrote {len(paths)} file(s) to {args.out}")
    return 0
