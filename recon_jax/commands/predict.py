"""`recon predict`: distance and action from an observation to a goal image, with a checkpoint.

Both images are decoded at the model resolution as training decodes its frames. The latent is
the encoder mean, so the output is deterministic; prior_logpdf is log r(z) of that mean (the
feasibility score of the exploration algorithm).
"""

from __future__ import annotations

import json


def add_parser(subparsers):
    p = subparsers.add_parser("predict", help="predict distance/action from obs to goal image")
    p.add_argument("--checkpoint", required=True, help="workdir, step dir or model-only dir")
    p.add_argument("--obs", required=True, help="current observation (PNG/JPEG)")
    p.add_argument("--goal", required=True, help="goal image (PNG/JPEG)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


def load_image(path, width: int, height: int):
    """PNG/JPEG -> uint8 [height, width, 3] RGB, decoded as training decodes its frames (a JPEG at
    the smallest DCT scale that covers the size, then bilinear: robot.predict.load_image, the
    pixels of data.recon_h5.decode_frame); UserError if unreadable."""
    from recon_jax.errors import UserError
    from recon_jax.robot.predict import load_image as load_like_training

    try:
        return load_like_training(str(path), (width, height))
    except ValueError as e:  # robot.predict's one-line error names the file
        raise UserError(str(e)) from None


_FORWARD: dict = {}


def predict(model, obs, goal) -> dict:
    """obs, goal: uint8 [H, W, 3] at the model resolution -> dict of floats (see module doc)."""
    import jax
    from flax import nnx

    from recon_jax.models.goal_model import distance_steps, prior_logpdf

    graphdef, state = nnx.split(model)
    if graphdef not in _FORWARD:  # one compile per model structure, however many calls

        @jax.jit
        def forward(state, obs, goal):
            m = nnx.merge(graphdef, state)
            z, _ = m.encode(obs[None], goal[None])
            mean, _ = m.decode(z, obs[None])
            return distance_steps(m.cfg, mean)[0], mean[0, 0], mean[0, 1], prior_logpdf(z)[0]

        _FORWARD[graphdef] = forward
    d, lin, ang, lp = jax.device_get(_FORWARD[graphdef](state, obs, goal))
    return {
        "distance": float(d),
        "linear": float(lin),
        "angular": float(ang),
        "prior_logpdf": float(lp),
    }


def run(args) -> int:
    from recon_jax import checkpoint as ckpt

    # The images are read before the weights: a bad image fails before the slow restore.
    model_cfg, _ = ckpt.read_configs(args.checkpoint)
    obs = load_image(args.obs, model_cfg.image_width, model_cfg.image_height)
    goal = load_image(args.goal, model_cfg.image_width, model_cfg.image_height)
    model, _ = ckpt.load_model(args.checkpoint)
    out = predict(model, obs, goal)
    if args.json:
        print(json.dumps(out))
    else:
        print(
            f"distance {out['distance']:.2f} steps  linear {out['linear']:+.3f}  "
            f"angular {out['angular']:+.3f}  prior_logpdf {out['prior_logpdf']:.2f}"
        )
    return 0
