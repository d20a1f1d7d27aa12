"""The shipped pretrained model (data/pretrained) loads and drives a real exploration run."""

import json
import math
from pathlib import Path

import numpy as np

from recon_jax import cli
from recon_jax.checkpoint import load_model

SHIPPED = Path(__file__).resolve().parents[1] / "data" / "pretrained"


def test_shipped_model_loads_and_predicts():
    model, cfg = load_model(SHIPPED)
    assert (cfg.image_width, cfg.image_height, cfg.latent_dim) == (64, 48, 64)
    rng = np.random.default_rng(0)
    obs = rng.integers(0, 256, (2, 48, 64, 3), dtype=np.uint8)
    mean, log_std = model.encode(obs, obs[::-1])
    dec, _ = model.decode(mean, obs)
    assert mean.shape == (2, 64) and dec.shape == (2, 3)
    assert np.all(np.isfinite(np.asarray(dec))) and np.all(np.isfinite(np.asarray(log_std)))


def _golden_pairs():
    """(obs, goal) [4, 48, 64, 3] uint8: views A, B, C and A' (A with its dark block 3 px to the
    right), built with linear arithmetic and rounding alone (no RNG, no libm), paired as (A, B),
    (B, A), (A, C), (A, A')."""
    y, x = np.mgrid[0:48, 0:64].astype(np.float64)

    def view(horizon, sky, ground, block, shade):
        img = np.empty((48, 64, 3))
        up = y < horizon
        img[up] = np.asarray(sky) + 60 * (y[up, None] / 48)  # lighter towards the horizon
        img[~up] = np.asarray(ground) * (0.6 + 0.4 * (y[~up, None] / 48))  # darker far away
        c0, c1, r0 = block
        img[(x >= c0) & (x < c1) & (y >= r0)] = shade
        return np.clip(np.round(img), 0, 255).astype(np.uint8)

    a = view(20, (90, 140, 210), (70, 130, 60), (8, 20, 6), (40, 30, 25))
    b = view(28, (150, 160, 190), (160, 130, 90), (40, 60, 12), (200, 190, 170))
    c = view(14, (60, 90, 150), (110, 110, 110), (24, 30, 10), (20, 60, 20))
    a2 = view(20, (90, 140, 210), (70, 130, 60), (11, 23, 6), (40, 30, 25))
    return np.stack([a, b, a, a]), np.stack([b, a, c, a2])


LATENT_PROBE = np.linspace(-1, 1, 64)  # a fixed direction: one number per latent mean


def _golden_outputs(model, cfg, obs, goal):
    """Distance d (steps), action mean [B, 2] and latent mean [B, 64]; z = the latent mean."""
    mean, _ = model.encode(obs, goal)
    dec, _ = model.decode(mean, obs)
    mean, dec = np.asarray(mean), np.asarray(dec)
    return dec[:, 2] * cfg.distance_scale, dec[:, :2], mean


def test_shipped_model_golden_outputs():
    # Golden numbers of data/pretrained, recorded once on the CPU (the default "shift"
    # depthwise, under the tests' conftest) with
    #   d, action, latent = _golden_outputs(*load_model(SHIPPED), *_golden_pairs())
    #   print(repr(d), repr(action), repr(np.linalg.norm(latent, axis=1)),
    #         repr(latent @ LATENT_PROBE))
    # They must change only with the checkpoint (re-record them with the same snippet when
    # data/pretrained is replaced); anything else that moves them (the fusion order, the input
    # scaling, BatchNorm, a layer) changed the model's function. Two runs, and XLA's optimised
    # pipeline, gave identical bits; RECON_DEPTHWISE=conv agreed to 3.3e-6 relative (single
    # latent components near 0 moved by up to 1.5e-4 relative: hence the norm and LATENT_PROBE).
    model, cfg = load_model(SHIPPED)
    obs, goal = _golden_pairs()
    d, action, latent = _golden_outputs(model, cfg, obs, goal)
    np.testing.assert_allclose(d, [39.92755, 33.097332, 40.00389, 2.99598], rtol=1e-4)
    np.testing.assert_allclose(
        action,
        [[0.7434225, -0.07291964], [0.86147857, 0.0786327],
         [0.747842, -0.07018641], [0.73052096, -0.065733194]],
        rtol=1e-4,
    )  # fmt: skip
    np.testing.assert_allclose(
        np.linalg.norm(latent, axis=1), [7.356792, 4.3741336, 7.372224, 4.2420278], rtol=1e-4
    )
    np.testing.assert_allclose(
        latent @ LATENT_PROBE, [6.781081853, 3.574545881, 6.829226493, -4.593380051], rtol=1e-4
    )
    # o_t and o_g play different parts: the swapped pair (B, A) is another distance than (A, B)
    # (pairs 0 and 1), and a 3-pixel shift of the view is near while other views are far.
    assert abs(d[0] - d[1]) > 1.0
    assert d[3] < 10.0 < min(d[:3])


def test_shipped_model_explores_a_heldout_world(tmp_path):
    out = tmp_path / "explore"
    rc = cli.main(
        [
            "explore", "--checkpoint", str(SHIPPED), "--worlds", "1", "--split", "heldout",
            "--goal-distance", "10", "--max-minutes", "0.25", "--nav-max-minutes", "0.25",
            "--no-finetune", "--out", str(out),
        ]
    )  # fmt: skip
    assert rc == 0
    (row,) = json.loads((out / "results.json").read_text())
    assert row["goal_distance_m"] == 10.0 and isinstance(row["success"], bool)
    # 0.25 min = 3 cycles of H = 5 s: times are bounded by the limits, the graph grew by cycles
    assert 0 < row["exploration_time_s"] <= 15.0 + 1e-6
    assert 0 < row["navigation_time_s"] <= 15.0 + 1e-6
    assert 0.0 <= row["sct"] <= 1.0
    assert math.isfinite(row["t_star_s"]) and row["t_star_s"] > 0
    world = out / f"world_{row['world']}"
    route = np.load(world / "trajectory.npy")
    # One node per cycle driven (the start's, then each cycle's endpoint): 1 + 3 unless the
    # robot stopped, believing it was at the goal, before the third cycle ended.
    cycles = math.ceil(row["exploration_time_s"] / 5.0 - 1e-6)
    assert row["graph_nodes"] == 1 + cycles
    assert row["believed_at_goal"] or row["exploration_time_s"] == 15.0
    # It drove: the shipped model's policy moves the robot (a random one would too, but a
    # broken checkpoint that predicts zeros would not).
    assert np.linalg.norm(route[-1, :2] - route[0, :2]) > 1.0
    goal = np.asarray(json.loads((world / "episode.json").read_text())["goal"])[:2]
    expect = np.linalg.norm(route[:, :2] - goal, axis=1).min()
    assert abs(row["closest_approach_m"] - expect) < 1e-4
    assert (world / "map.png").stat().st_size > 10_000


def test_shipped_vanilla_model_is_deterministic_and_loads():
    model, cfg = load_model(SHIPPED.parent / "pretrained_vanilla")
    assert not cfg.bottleneck and (cfg.image_width, cfg.image_height) == (64, 48)
    rng = np.random.default_rng(1)
    obs = rng.integers(0, 256, (2, 48, 64, 3), dtype=np.uint8)
    mean, _ = model.encode(obs, obs[::-1])
    dec, _ = model.decode(mean, obs)
    assert mean.shape == (2, 64) and np.all(np.isfinite(np.asarray(dec)))
    # No bottleneck: log_std is pinned at its floor, so a reparameterised sample is z = mean up
    # to exp(-7) noise, whatever the key; the bottleneck model's samples differ by key.
    import jax

    from recon_jax.models.goal_model import LOG_STD_MIN, sample_latent

    _, log_std = model.encode(obs, obs[::-1])
    assert np.all(np.asarray(log_std) == LOG_STD_MIN)
    keys = jax.random.split(jax.random.key(0))
    draws = [np.asarray(sample_latent(k, mean, log_std)) for k in keys]
    assert np.abs(draws[0] - draws[1]).max() < 1e-2
    base, _ = load_model(SHIPPED)
    b_mean, b_log_std = base.encode(obs, obs[::-1])
    b_draws = [np.asarray(sample_latent(k, b_mean, b_log_std)) for k in keys]
    assert np.abs(b_draws[0] - b_draws[1]).max() > 0.1


def _max_weight_change(model, base) -> float:
    """The largest absolute difference between two models' parameters (same architecture)."""
    import jax
    from flax import nnx

    pairs = zip(jax.tree.leaves(nnx.state(model, nnx.Param)),
                jax.tree.leaves(nnx.state(base, nnx.Param)), strict=True)  # fmt: skip
    return max(float(np.abs(np.asarray(a) - np.asarray(b)).max()) for a, b in pairs)


def test_shipped_light_model_loads_with_the_shipped_architecture():
    # data/pretrained_light: the shipped model fine-tuned with photometric jitter (data/README.md;
    # its recognition across lights is measured in docs/RESULTS.md 3e, not here).
    light, cfg = load_model(SHIPPED.parent / "pretrained_light")
    _, base_cfg = load_model(SHIPPED)
    assert cfg == base_cfg
    rng = np.random.default_rng(1)
    obs = rng.integers(0, 256, (2, 48, 64, 3), dtype=np.uint8)
    mean, _ = light.encode(obs, obs[::-1])
    dec, _ = light.decode(mean, obs)
    assert dec.shape == (2, 3) and np.all(np.isfinite(np.asarray(dec)))
    # Its own weights: fine-tuning moved them away from the base model's.
    assert _max_weight_change(light, load_model(SHIPPED)[0]) > 1e-3


def test_shipped_negfix_model_is_the_shipped_architecture_with_its_own_weights():
    # data/pretrained_negfix: the shipped model trained on for 7,017 steps on an H200 with the
    # train step's negative flag passed through (data/README.md). Same architecture; its
    # weights moved away from the base model's; its outputs are finite.
    _assert_shipped_architecture_own_weights("pretrained_negfix", seed=3)


def test_shipped_horizon60_model_is_the_shipped_architecture_with_its_own_weights():
    # data/pretrained_horizon60: the shipped model trained on with goals up to 60 steps ahead
    # and negatives labelled 80 (data/README.md, docs/RESULTS.md 3c5). Same architecture, its
    # own weights, finite outputs; its training config says the horizon it was trained on.
    _assert_shipped_architecture_own_weights("pretrained_horizon60", seed=4)
    log = SHIPPED.parent / "pretrained_horizon60_log" / "config_long.json"
    train = json.loads(log.read_text())["train"]
    assert (train["max_horizon"], train["negative_distance"]) == (60, 80.0)


def _assert_shipped_architecture_own_weights(name, seed):
    """data/<name> has the shipped model's config, weights moved away from it, finite outputs."""
    model, cfg = load_model(SHIPPED.parent / name)
    base, base_cfg = load_model(SHIPPED)
    assert cfg == base_cfg
    rng = np.random.default_rng(seed)
    obs = rng.integers(0, 256, (2, 48, 64, 3), dtype=np.uint8)
    mean, _ = model.encode(obs, obs[::-1])
    dec, _ = model.decode(mean, obs)
    dec = np.asarray(dec)
    assert dec.shape == (2, 3) and np.all(np.isfinite(dec))
    assert _max_weight_change(model, base) > 1e-3


def test_shipped_imagenorm_model_reads_a_dimmer_view_as_the_same_place():
    # data/pretrained_imagenorm: fine-tuned with ModelConfig.input_norm "image" (data/README.md;
    # recognition across lights in docs/RESULTS.md 3f). Its inputs are standardised per picture,
    # so a uniformly dimmer and bluer o_t (float, no rounding) predicts the distance it predicts
    # for the original view, while the shipped "unit" model's prediction moves.
    import dataclasses

    import jax.numpy as jnp

    model, cfg = load_model(SHIPPED.parent / "pretrained_imagenorm")
    base, base_cfg = load_model(SHIPPED)
    assert cfg == dataclasses.replace(base_cfg, input_norm="image")
    rng = np.random.default_rng(2)
    obs = jnp.asarray(rng.integers(40, 216, (4, 48, 64, 3)), jnp.float32) / 255.0
    goal = obs[::-1]
    dim = obs * jnp.array([0.5, 0.55, 0.7])

    def distance(m, o):
        mean, _ = m.encode(o, goal)
        return np.asarray(m.decode(mean, o)[0][:, 2]) * cfg.distance_scale

    assert np.abs(distance(model, dim) - distance(model, obs)).max() < 0.05  # steps
    assert np.abs(distance(base, dim) - distance(base, obs)).max() > 0.5
