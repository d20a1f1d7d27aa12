"""Photometric jitter of training images: the same place under another light (not in the paper).

RECON's model stays usable under lighting and seasonal change (paper Sec. 5.2) because its 40
hours of data were recorded over 18 months. Simulated training data are all rendered under one
light, and the model trained on them recognised no goal again under overcast or twilight light
(docs/RESULTS.md section 3). `jitter_pair` draws, independently for o_t and o_g, with
probability `share` per image, a global gain (exposure), per-channel gains (the light's colour),
a contrast change about the image's mean and a gamma, so a training pair can show its two
frames under different "lights", the situation of a goal photo taken before a change.

Runs inside the jitted train step on the device (elementwise; no host work), keyed by the step
key, so a resumed run draws the same jitter.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp


@dataclasses.dataclass(frozen=True)
class PhotometricConfig:
    """Ranges of the jitter, each a half-width in log space (0 = off for that component).

    share: probability that an image is jittered (drawn per image, obs and goal independently).
    gain: log of the global gain, uniform in [-gain, gain] (0.9: x0.41..x2.46; twilight renders
        at about a third of sunny's brightness).
    color: log of each channel's gain, uniform in [-color, color] (0.25: x0.78..x1.28).
    contrast: log of the contrast factor about the image mean.
    gamma: log of the gamma exponent.
    """

    share: float = 0.0
    gain: float = 0.9
    color: float = 0.25
    contrast: float = 0.4
    gamma: float = 0.3


def jitter(key: jax.Array, images: jax.Array, cfg: PhotometricConfig) -> jax.Array:
    """images uint8 [B,H,W,3] -> uint8 [B,H,W,3], image b jittered with probability cfg.share."""
    b = images.shape[0]
    k_on, k_gain, k_col, k_con, k_gam = jax.random.split(key, 5)

    def log_uniform(k, shape, half_width):
        return jnp.exp(jax.random.uniform(k, shape, jnp.float32, -half_width, half_width))

    on = jax.random.uniform(k_on, (b,)) < cfg.share
    gain = log_uniform(k_gain, (b, 1, 1, 1), cfg.gain) * log_uniform(k_col, (b, 1, 1, 3), cfg.color)
    contrast = log_uniform(k_con, (b, 1, 1, 1), cfg.contrast)
    gamma = log_uniform(k_gam, (b, 1, 1, 1), cfg.gamma)
    x = images.astype(jnp.float32) / 255.0
    y = x**gamma
    mean = jnp.mean(y, axis=(1, 2, 3), keepdims=True)
    y = jnp.clip((mean + (y - mean) * contrast) * gain, 0.0, 1.0)
    y = jnp.round(y * 255.0).astype(jnp.uint8)
    return jnp.where(on[:, None, None, None], y, images)


def jitter_pair(key: jax.Array, batch: dict, cfg: PhotometricConfig) -> dict:
    """The batch with "obs" and "goal" jittered independently (other entries unchanged)."""
    k_obs, k_goal = jax.random.split(key)
    return dict(
        batch, obs=jitter(k_obs, batch["obs"], cfg), goal=jitter(k_goal, batch["goal"], cfg)
    )
