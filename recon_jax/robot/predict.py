"""`python -m recon_jax.robot.predict --export DIR --obs IMAGE --goal IMAGE [--json]`.

One prediction from an export, without JAX: the posterior mean z of p(z | o_t, o_g) decoded with
o_t. Prints distance (steps), linear, angular and prior_logpdf (log r(z-bar)), the keys of
`recon predict`.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np
from PIL import UnidentifiedImageError

from recon_jax.robot import prior
from recon_jax.robot.runtime import ExportedModel, decode_image


def load_image(path: str, size: tuple[int, int] | None = None) -> np.ndarray:
    """An image file as uint8 RGB, at size = (width, height) if given, decoded as training
    decodes its frames (runtime.decode_image); ValueError naming the file if unreadable."""
    try:
        return decode_image(path, size)
    except FileNotFoundError:
        raise ValueError(f"{path}: image file not found") from None
    except (UnidentifiedImageError, OSError, SyntaxError) as e:
        raise ValueError(f"{path}: not a readable image ({e})") from None


def predict(model: ExportedModel, obs, goal) -> dict[str, float]:
    o, g = model.prepare(obs)[None], model.prepare(goal)[None]
    z, _ = model.encode(o, g)
    mean, _ = model.head(z, model.features(o))
    return {
        "distance": float(mean[0, 2] * model.distance_scale),
        "linear": float(mean[0, 0]),
        "angular": float(mean[0, 1]),
        "prior_logpdf": float(prior.prior_logpdf(z[0])),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m recon_jax.robot.predict", description=__doc__)
    p.add_argument("--export", required=True, help="directory written by `recon export`")
    p.add_argument("--obs", required=True, help="current frame (any RGB image file)")
    p.add_argument("--goal", required=True, help="goal frame")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--threads", type=int, default=None, help="onnxruntime intra-op threads")
    args = p.parse_args(argv)
    try:
        model = ExportedModel(args.export, threads=args.threads)
        size = (model.width, model.height)
        out = predict(model, load_image(args.obs, size), load_image(args.goal, size))
    except (ValueError, FileNotFoundError) as e:
        sys.stderr.write(f"recon_jax.robot.predict: error: {e}\n")
        return 2
    if args.json:
        print(json.dumps(out, sort_keys=True))
    else:
        for k, v in out.items():
            print(f"{k:>12s} {v: .4f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
