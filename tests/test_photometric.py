"""Photometric jitter of training pairs (recon_jax/data/photometric.py)."""

import jax
import numpy as np
import pytest

from recon_jax.data import photometric as P


def images(b=64, seed=0, lo=30, hi=200):
    rng = np.random.default_rng(seed)
    # Smooth ramps plus noise, not saturated: room for gains either way.
    ramp = np.linspace(lo, hi, 16)[None, :, None, None] * np.ones((b, 16, 12, 3))
    return np.clip(ramp + rng.normal(0, 10, ramp.shape), 0, 255).astype(np.uint8)


def run(cfg, x, seed=0):
    return np.asarray(jax.jit(P.jitter, static_argnums=2)(jax.random.key(seed), x, cfg))


def test_off_and_zero_ranges_are_the_identity():
    x = images()
    np.testing.assert_array_equal(run(P.PhotometricConfig(share=0.0), x), x)
    zero = P.PhotometricConfig(share=1.0, gain=0.0, color=0.0, contrast=0.0, gamma=0.0)
    np.testing.assert_array_equal(run(zero, x), x)


def test_gain_scales_each_image_by_one_factor_in_range():
    x = images()
    y = run(P.PhotometricConfig(share=1.0, gain=0.5, color=0.0, contrast=0.0, gamma=0.0), x)
    gains = []
    for xi, yi in zip(x.astype(float), y.astype(float), strict=True):
        ok = (xi > 20) & (yi < 250)  # away from rounding near 0 and the clip at 255
        g = np.sum(xi[ok] * yi[ok]) / np.sum(xi[ok] ** 2)  # least-squares scale
        np.testing.assert_allclose(yi[ok], np.round(xi[ok] * g), atol=1.01)
        gains.append(g)
    gains = np.array(gains)
    assert (gains >= np.exp(-0.5) - 1e-2).all() and (gains <= np.exp(0.5) + 1e-2).all()
    assert gains.std() > 0.1  # drawn per image


def test_color_gains_differ_per_channel():
    x = images()
    y = run(P.PhotometricConfig(share=1.0, gain=0.0, color=0.25, contrast=0.0, gamma=0.0), x)
    ratio = y.astype(float).mean((1, 2)) / x.astype(float).mean((1, 2))  # [B, 3]
    assert ((ratio > np.exp(-0.25) - 0.03) & (ratio < np.exp(0.25) + 0.03)).all()
    assert np.abs(ratio[:, 0] - ratio[:, 2]).mean() > 0.05


def test_gamma_keeps_the_order_and_contrast_keeps_the_mean():
    x = images()
    y = run(P.PhotometricConfig(share=1.0, gain=0.0, color=0.0, contrast=0.0, gamma=0.3), x)
    for xi, yi in zip(x.reshape(len(x), -1), y.reshape(len(y), -1), strict=True):
        order = np.argsort(xi, kind="stable")
        assert (np.diff(yi[order].astype(int)) >= 0).all()  # monotone in each image
    x = images(lo=70, hi=160)  # x1.5 contrast about the mean stays inside 0..255: no clipping
    y = run(P.PhotometricConfig(share=1.0, gain=0.0, color=0.0, contrast=0.4, gamma=0.0), x)
    xf, yf = x.astype(float), y.astype(float)
    np.testing.assert_allclose(yf.mean((1, 2, 3)), xf.mean((1, 2, 3)), atol=1.0)
    spread = yf.std((1, 2, 3)) / xf.std((1, 2, 3))
    assert ((spread > np.exp(-0.4) - 0.02) & (spread < np.exp(0.4) + 0.02)).all()
    assert spread.std() > 0.05


def test_share_is_per_image_and_obs_goal_are_drawn_independently():
    x = images(b=400)
    batch = {"obs": x, "goal": x.copy(), "distance": np.zeros(400, np.float32)}
    cfg = P.PhotometricConfig(share=0.5)
    out = jax.jit(P.jitter_pair, static_argnums=2)(jax.random.key(3), batch, cfg)
    changed_obs = (np.asarray(out["obs"]) != x).any((1, 2, 3))
    changed_goal = (np.asarray(out["goal"]) != x).any((1, 2, 3))
    assert 0.42 < changed_obs.mean() < 0.58 and 0.42 < changed_goal.mean() < 0.58
    assert 0.17 < (changed_obs & changed_goal).mean() < 0.33  # ~0.25: independent draws
    np.testing.assert_array_equal(np.asarray(out["distance"]), batch["distance"])
    both = changed_obs & changed_goal
    assert (np.asarray(out["obs"])[both] != np.asarray(out["goal"])[both]).any((1, 2, 3)).all()


@pytest.mark.parametrize("field", ["gain", "color", "contrast", "gamma"])
def test_each_component_changes_images(field):
    kw = dict(gain=0.0, color=0.0, contrast=0.0, gamma=0.0) | {field: 0.5}
    x = images()
    assert (run(P.PhotometricConfig(share=1.0, **kw), x) != x).any((1, 2, 3)).mean() > 0.9
