"""Eq. 2 terms against hand-computed values, and the beta / no-bottleneck invariants."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from recon_jax import losses
from recon_jax.config import ModelConfig
from recon_jax.models.goal_model import LatentGoalModel, sample_latent

LOG2PI = math.log(2 * math.pi)


def test_gaussian_nll_hand_values():
    # y = (1, 2), mean = 0, std = (1, 2): standardised residuals (1, 1), so
    # nll = 2 * 0.5 + (log 1 + log 2) + 2 * 0.5 * log(2 pi) = 1 + log 2 + log(2 pi)
    y = jnp.array([1.0, 2.0])
    nll = losses.gaussian_nll(y, jnp.zeros(2), jnp.log(jnp.array([1.0, 2.0])))
    assert float(nll) == pytest.approx(1 + math.log(2) + LOG2PI, rel=1e-6)
    # at the mean with unit std only the normaliser remains: K/2 log(2 pi), batched over [2, 3]
    nll = losses.gaussian_nll(jnp.ones((2, 3)), jnp.ones((2, 3)), jnp.zeros((2, 3)))
    np.testing.assert_allclose(nll, np.full(2, 1.5 * LOG2PI), rtol=1e-6)


def test_kl_to_standard_normal_hand_values():
    # mean (1, 0), std (1, 2): 0.5 * [(1 + 1 - 1 - 0) + (0 + 4 - 1 - 2 log 2)] = 2 - log 2
    kl = losses.kl_to_standard_normal(jnp.array([1.0, 0.0]), jnp.log(jnp.array([1.0, 2.0])))
    assert float(kl) == pytest.approx(2 - math.log(2), rel=1e-6)
    # KL of the prior to itself is zero
    assert float(losses.kl_to_standard_normal(jnp.zeros(64), jnp.zeros(64))) == 0.0


def test_kl_matches_monte_carlo():
    # E_p[log p(z) - log r(z)] estimated from 200k samples agrees with the closed form.
    mean, log_std = jnp.array([0.5, -1.0, 0.2]), jnp.array([-0.3, 0.4, 0.0])
    z = mean + jnp.exp(log_std) * jax.random.normal(jax.random.key(0), (200_000, 3))
    log_p = -losses.gaussian_nll(z, mean, log_std)
    log_r = -losses.gaussian_nll(z, jnp.zeros(3), jnp.zeros(3))
    mc = float(jnp.mean(log_p - log_r))
    assert mc == pytest.approx(float(losses.kl_to_standard_normal(mean, log_std)), abs=0.02)


def _batch(b=4, hw=(32, 32), seed=0):
    rng = np.random.default_rng(seed)
    return {
        "obs": rng.integers(0, 256, (b, *hw, 3), dtype=np.uint8),
        "goal": rng.integers(0, 256, (b, *hw, 3), dtype=np.uint8),
        "action": rng.normal(size=(b, 2)).astype(np.float32),
        "distance": rng.uniform(0, 20, b).astype(np.float32),
    }


def _jitted_loss(cfg):
    graphdef, state = nnx.split(LatentGoalModel(cfg, rngs=nnx.Rngs(0)))

    @jax.jit
    def f(state, batch, key, beta):
        return losses.recon_loss(nnx.merge(graphdef, state, copy=True), batch, key, beta)

    return lambda batch, key, beta: f(state, batch, key, jnp.float32(beta))


def test_beta_adds_exactly_mean_kl():
    loss_fn = _jitted_loss(ModelConfig(image_width=32, image_height=32, width=0.25, blocks=4))
    batch, key = _batch(), jax.random.key(3)
    loss0, m0 = loss_fn(batch, key, 0.0)
    loss1, m1 = loss_fn(batch, key, 1.0)
    loss2, _ = loss_fn(batch, key, 2.5)
    assert float(m0["kl"]) > 0
    np.testing.assert_allclose(loss1 - loss0, m0["kl"], rtol=1e-5)
    np.testing.assert_allclose(loss2 - loss0, 2.5 * m0["kl"], rtol=1e-5)
    np.testing.assert_allclose(loss0, m0["nll"], rtol=1e-6)
    np.testing.assert_allclose(m0["nll"], m1["nll"], rtol=1e-6)  # same key, same z


def test_no_bottleneck_has_zero_kl_and_deterministic_z():
    cfg = ModelConfig(image_width=32, image_height=32, width=0.25, bottleneck=False, blocks=4)
    loss_fn = _jitted_loss(cfg)
    batch = _batch()
    loss_a, m_a = loss_fn(batch, jax.random.key(0), 1.0)
    loss_b, m_b = loss_fn(batch, jax.random.key(1), 1.0)
    assert float(m_a["kl"]) == 0.0
    np.testing.assert_array_equal(loss_a, loss_b)  # different keys, same z = encoder mean
    np.testing.assert_allclose(loss_a, m_a["nll"], rtol=1e-6)
    # free nats floor a KL the model has: without the bottleneck the loss stays the nll
    graphdef, state = nnx.split(LatentGoalModel(cfg, rngs=nnx.Rngs(0)))
    loss_fn_nats = jax.jit(lambda s, b, k: losses.recon_loss(
        nnx.merge(graphdef, s, copy=True), b, k, 1.0, free_nats=3.0))  # fmt: skip
    loss_c, m_c = loss_fn_nats(state, batch, jax.random.key(0))
    np.testing.assert_allclose(loss_c, m_c["nll"], rtol=1e-6)


def test_variance_warmup_is_squared_error_on_the_means():
    # fit_std=False holds the decoder log-std at 0: nll = 0.5 |y - mean|^2 + 1.5 log(2 pi).
    cfg = ModelConfig(image_width=32, image_height=32, width=0.25, blocks=4)
    graphdef, state = nnx.split(LatentGoalModel(cfg, rngs=nnx.Rngs(0)))

    @jax.jit
    def f(state, batch, key):
        model = nnx.merge(graphdef, state, copy=True)
        _, m_fixed = losses.recon_loss(model, batch, key, 1.0, fit_std=False)
        _, m_fit = losses.recon_loss(model, batch, key, 1.0, fit_std=True)
        z = sample_latent(key, *model.encode(batch["obs"], batch["goal"]))
        mean, log_std = model.decode(z, batch["obs"])
        return m_fixed, m_fit, mean, log_std

    batch, key = _batch(), jax.random.key(5)
    m_fixed, m_fit, mean, log_std = f(state, batch, key)
    y = np.concatenate([batch["action"], batch["distance"][:, None] / cfg.distance_scale], -1)
    sq = 0.5 * np.sum((y - np.asarray(mean)) ** 2, -1) + 1.5 * LOG2PI
    np.testing.assert_allclose(m_fixed["nll"], np.mean(sq), rtol=1e-5)
    full = np.mean(losses.gaussian_nll(jnp.asarray(y), mean, log_std))
    np.testing.assert_allclose(m_fit["nll"], full, rtol=1e-5)
    assert abs(float(m_fit["nll"]) - float(m_fixed["nll"])) > 1e-3  # log-std is not 0 here


def test_free_nats_floor_the_kl_penalty_per_example():
    cfg = ModelConfig(image_width=32, image_height=32, width=0.25, blocks=4)
    graphdef, state = nnx.split(LatentGoalModel(cfg, rngs=nnx.Rngs(0)))

    @jax.jit
    def f(state, batch, key, free):
        model = nnx.merge(graphdef, state, copy=True)
        per_kl = losses.kl_to_standard_normal(*model.encode(batch["obs"], batch["goal"]))
        return losses.recon_loss(model, batch, key, 2.0, free_nats=free), per_kl

    batch, key = _batch(), jax.random.key(3)
    (loss0, m0), kl = f(state, batch, key, 0.0)
    np.testing.assert_allclose(loss0, m0["nll"] + 2.0 * m0["kl"], rtol=1e-5)
    floor = float(np.median(kl))  # half of the examples fall under the floor
    (loss1, m1), _ = f(state, batch, key, floor)
    np.testing.assert_allclose(m1["kl"], m0["kl"], rtol=1e-6)  # the metric is the true KL
    expected = m0["nll"] + 2.0 * np.mean(np.maximum(np.asarray(kl), floor))
    np.testing.assert_allclose(loss1, expected, rtol=1e-5)
    assert float(loss1) > float(loss0)


def test_negatives_carry_no_action_target():
    loss_fn = _jitted_loss(ModelConfig(image_width=32, image_height=32, width=0.25, blocks=4))
    batch, key = _batch(), jax.random.key(0)
    batch["negative"] = np.array([True, False, True, False])
    loss, m = loss_fn(batch, key, 1.0)
    moved = dict(batch, action=batch["action"].copy())
    moved["action"][[0, 2]] += 5.0  # the negatives' actions: no effect
    loss_neg, m_neg = loss_fn(moved, key, 1.0)
    np.testing.assert_allclose(loss_neg, loss, rtol=1e-6)
    np.testing.assert_allclose(m_neg["action_mae"], m["action_mae"], rtol=1e-6)
    moved["action"][1] += 5.0  # a positive's action: counts
    assert float(loss_fn(moved, key, 1.0)[0]) > float(loss) + 1.0
    # With no negatives the loss is the all-positive one, and the negatives' nll is the
    # distance term alone: the difference is the mean of their action terms.
    all_pos = dict(batch, negative=np.zeros(4, bool))
    loss_pos, m_pos = loss_fn(all_pos, key, 1.0)
    assert float(loss_pos) > float(loss)
    np.testing.assert_allclose(loss_fn({k: v for k, v in batch.items() if k != "negative"},
                                       key, 1.0)[0], loss_pos, rtol=1e-6)  # fmt: skip


def test_action_weight_scales_only_the_action_terms():
    cfg = ModelConfig(image_width=32, image_height=32, width=0.25, blocks=4)
    graphdef, state = nnx.split(LatentGoalModel(cfg, rngs=nnx.Rngs(0)))

    @jax.jit
    def f(state, batch, key, weight):
        model = nnx.merge(graphdef, state, copy=True)
        loss, m = losses.recon_loss(model, batch, key, 0.5, action_weight=weight)
        z = sample_latent(key, *model.encode(batch["obs"], batch["goal"]))
        mean, log_std = model.decode(z, batch["obs"])
        return loss, m, mean, log_std

    batch, key = _batch(), jax.random.key(2)
    batch["negative"] = np.array([False, True, False, False])
    loss1, m1, mean, log_std = f(state, batch, key, 1.0)
    loss3, m3, _, _ = f(state, batch, key, 3.0)
    # per-dimension terms by hand: 0.5 r^2 + log std + 0.5 log 2 pi, r = (y - mean) / std
    y = np.concatenate([batch["action"], batch["distance"][:, None] / cfg.distance_scale], -1)
    mean, log_std = np.asarray(mean), np.asarray(log_std)
    terms = 0.5 * ((y - mean) / np.exp(log_std)) ** 2 + log_std + 0.5 * LOG2PI
    has_action = ~batch["negative"]
    action = np.mean(terms[:, :2].sum(-1) * has_action)
    distance = np.mean(terms[:, 2])
    np.testing.assert_allclose(m1["nll"], distance + action, rtol=1e-5)
    np.testing.assert_allclose(m3["nll"], distance + 3.0 * action, rtol=1e-5)
    np.testing.assert_allclose(loss3 - loss1, 2.0 * action, rtol=1e-4)
    np.testing.assert_allclose(m3["kl"], m1["kl"], rtol=1e-6)
    # the reported action_mae: |y - mean| over the action dimensions of the positives only
    mae = np.abs(y[:, :2] - mean[:, :2])[has_action].mean()
    np.testing.assert_allclose(m1["action_mae"], mae, rtol=1e-5)
    np.testing.assert_allclose(m3["action_mae"], mae, rtol=1e-5)  # not scaled by the weight


def test_distance_metrics_by_hand():
    # Errors 1, 2, 30, 4 steps (scale 10); examples 2 and 3 have no action target (negatives):
    # over all (1 + 2 + 30 + 4) / 4 = 9.25, over the positives (1 + 2) / 2 = 1.5.
    cfg = ModelConfig(image_width=32, image_height=32, width=0.25, distance_scale=10.0, blocks=4)
    y = jnp.array([[0.0, 0.0, 0.5], [0.0, 0.0, 1.0], [0.0, 0.0, 4.0], [0.0, 0.0, 0.2]])
    pred = y.at[:, 2].add(jnp.array([0.1, -0.2, -3.0, 0.4]))
    weight = losses.target_weights({"negative": jnp.array([False, False, True, True])}, y)
    m = losses.distance_metrics(cfg, pred, y, weight)
    assert float(m["distance_mae_steps"]) == pytest.approx(9.25, rel=1e-5)
    assert float(m["positive_distance_mae_steps"]) == pytest.approx(1.5, rel=1e-5)
    none = losses.target_weights({"negative": jnp.ones(4, bool)}, y)
    assert float(losses.distance_metrics(cfg, pred, y, none)["positive_distance_mae_steps"]) == 0


def test_action_mae_by_hand():
    # Actions (1, 0), (0, 0) predicted as (0.5, 0), (0, 1): errors 0.5, 0, 0, 1, so over all
    # four action dimensions (0.5 + 0 + 0 + 1) / 4 = 0.375; with the second example a negative
    # (no action target) only the first one's two count: (0.5 + 0) / 2 = 0.25. The distance
    # dimension (errors 2 and 3 here) never enters.
    y = jnp.array([[1.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    pred = jnp.array([[0.5, 0.0, 3.0], [0.0, 1.0, 4.0]])
    all_pos = losses.target_weights({}, y)
    assert float(losses.action_mae(pred, y, all_pos)) == pytest.approx(0.375, rel=1e-6)
    one_neg = losses.target_weights({"negative": jnp.array([False, True])}, y)
    assert float(losses.action_mae(pred, y, one_neg)) == pytest.approx(0.25, rel=1e-6)
    # all negatives: no action target at all, reported as 0 (not 0 / 0)
    none = losses.target_weights({"negative": jnp.ones(2, bool)}, y)
    assert float(losses.action_mae(pred, y, none)) == 0.0
