"""RECON's objective (paper Eq. 2) as a loss to minimise, with named terms.

    loss = E_batch[ -log q_theta(a, d | z, o_t) + beta * KL(p_phi(z | o_t, o_g) || N(0, I)) ]

with z drawn by the reparameterisation trick. Labels y = (linear, angular, d / distance_scale).
Without the bottleneck (Vanilla Sampling ablation) z is deterministic and the KL term is dropped.
"""

from __future__ import annotations

import math

import jax.numpy as jnp

from recon_jax.config import ModelConfig
from recon_jax.models.goal_model import sample_latent


def gaussian_nll(y, mean, log_std, weight=1.0):
    """-log N(y | mean, diag(exp(log_std))^2) summed over the last axis. [..., K] -> [...].

    weight (broadcast to [..., K]): per-dimension weights, 0 drops a dimension (no target).
    """
    z = (y - mean) * jnp.exp(-log_std)
    return jnp.sum(weight * (0.5 * z * z + log_std + 0.5 * math.log(2 * math.pi)), axis=-1)


def kl_to_standard_normal(mean, log_std):
    """KL(N(mean, exp(log_std)^2) || N(0, I)) summed over the last axis. [..., L] -> [...]."""
    var = jnp.exp(2 * log_std)
    return 0.5 * jnp.sum(mean * mean + var - 1.0 - 2 * log_std, axis=-1)


def labels(cfg: ModelConfig, action, distance):
    """action: [B, 2], distance: [B] steps -> y: [B, 3]."""
    return jnp.concatenate([action, (distance / cfg.distance_scale)[:, None]], axis=-1)


def target_weights(batch, y):
    """[B, 3] weights of the label dimensions: a negative (TrainConfig.negative_fraction: a goal
    mined from another trajectory) has a distance label but no action target."""
    weight = jnp.ones_like(y)
    negative = batch.get("negative")
    if negative is None:
        return weight
    return weight.at[:, :2].set(1.0 - negative.astype(y.dtype)[:, None])


def action_mae(dec_mean, y, weight):
    """Mean |action error| over the examples that have an action target."""
    w = weight[:, :2]
    return jnp.sum(jnp.abs(dec_mean[:, :2] - y[:, :2]) * w) / jnp.maximum(jnp.sum(w), 1.0)


def distance_metrics(cfg: ModelConfig, dec_mean, y, weight) -> dict:
    """Mean |distance error| in steps: over every example ("distance_mae_steps": with negative
    mining dominated by how well unrelated goals come out at negative_distance) and over the
    examples with an action target ("positive_distance_mae_steps": the recorded hindsight pairs
    t -> t + d, the paper's labels; 0 when the batch has none)."""
    err = jnp.abs(dec_mean[:, 2] - y[:, 2]) * cfg.distance_scale
    pos = weight[:, 0]
    return {
        "distance_mae_steps": jnp.mean(err),
        "positive_distance_mae_steps": jnp.sum(err * pos) / jnp.maximum(jnp.sum(pos), 1.0),
    }


def recon_loss(model, batch, key, beta, fit_std=True, free_nats=0.0, action_weight=1.0):
    """Eq. 2 on a batch {"obs", "goal": [B,H,W,3] uint8, "action": [B,2], "distance": [B]}.

    Returns (scalar loss, metrics dict of scalars). beta may be a traced array (sweepable).
    fit_std: bool or traced [] bool; False holds the decoder log-std at 0 (unit-variance
    Gaussian, i.e. squared error on the means), used as a warm-up (TrainConfig).
    free_nats: the KL penalty of each example is beta * max(KL, free_nats) ("free bits"); the
    reported "kl" metric stays the true KL.
    action_weight: multiplies the action dimensions' log-likelihood terms (1 = Eq. 2); the
    reported "nll" is the weighted sum the loss uses.
    """
    cfg = model.cfg
    enc_mean, enc_log_std = model.encode(batch["obs"], batch["goal"])
    if cfg.bottleneck:
        z = sample_latent(key, enc_mean, enc_log_std)
        kl = kl_to_standard_normal(enc_mean, enc_log_std)
    else:
        z = enc_mean
        kl = jnp.zeros(enc_mean.shape[:1], jnp.float32)
    dec_mean, dec_log_std = model.decode(z, batch["obs"])
    dec_log_std = jnp.where(fit_std, dec_log_std, 0.0)
    y = labels(cfg, batch["action"], batch["distance"])
    dim_weight = target_weights(batch, y)
    nll = gaussian_nll(y, dec_mean, dec_log_std, dim_weight.at[:, :2].multiply(action_weight))
    # free nats floor a KL that exists: without the bottleneck there is none (the floor would
    # add a constant beta * free_nats to the loss, with no gradient)
    kl_cost = jnp.maximum(kl, free_nats) if cfg.bottleneck else kl
    loss = jnp.mean(nll + beta * kl_cost)
    metrics = {
        "loss": loss,
        "nll": jnp.mean(nll),
        "kl": jnp.mean(kl),
        **distance_metrics(cfg, dec_mean, y, dim_weight),
        "action_mae": action_mae(dec_mean, y, dim_weight),
    }
    return loss, metrics
