"""`recon export`: checkpoint -> ONNX graphs + weights + metadata for the on-robot shim."""

from __future__ import annotations

import json
import zipfile

from recon_jax.errors import UserError


def add_parser(subparsers):
    p = subparsers.add_parser(
        "export",
        help="export a checkpoint to ONNX (+ metadata) for recon_jax.robot",
        description="Writes encoder/decoder ONNX graphs, weights.safetensors and metadata.json; "
        "fails if onnxruntime and JAX disagree by more than 1e-4.",
    )
    p.add_argument("--checkpoint", required=True, help="checkpoint directory (recon train)")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--opset", type=int, default=17, help="ONNX opset (default 17: Jetson TRT)")
    p.add_argument(
        "--exploration",
        default=None,
        help="JSON object overriding exploration hyperparameters (delta1, delta2, eps, ...)",
    )
    p.add_argument("--frames", default=None, help="optional .npy uint8 [N,H,W,3] parity frames")
    p.set_defaults(func=run)


def run(args) -> int:
    import numpy as np

    from recon_jax.export import export_checkpoint

    exploration = None
    if args.exploration:
        try:
            exploration = json.loads(args.exploration)
        except json.JSONDecodeError as e:
            raise UserError(f"--exploration: not valid JSON ({e})") from None
        if not isinstance(exploration, dict):
            raise UserError("--exploration: expected a JSON object")
    frames = None
    if args.frames:
        try:
            frames = np.load(args.frames, allow_pickle=False)
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:  # EOFError: empty
            raise UserError(
                f"{args.frames}: not a readable .npy array ({type(e).__name__}: {e})"
            ) from None
        if not isinstance(frames, np.ndarray):  # np.load opens an .npz archive as a mapping
            frames.close()
            raise UserError(f"{args.frames}: an .npz archive; expected one .npy array")
    meta = export_checkpoint(
        args.checkpoint, args.out, opset=args.opset, exploration=exploration, parity_frames=frames
    )
    worst = max(meta["parity"]["max_abs_diff"].values())
    print(f"exported to {args.out} (opset {meta['opset']}, parity max abs diff {worst:.2e})")
    return 0
