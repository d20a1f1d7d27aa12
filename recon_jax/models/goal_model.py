"""The latent goal model of RECON (paper Sec. 4.1 and appendix Table "Architectural Details").

Encoder p_phi(z | o_t, o_g): both frames stacked on channels -> MobileNet -> dense -> mean and
log-std of a diagonal Gaussian over z (64-d). With ModelConfig.encoder_fusion "late" (not in the
paper) each frame goes through the same MobileNet and a pair head (PairHead) compares the two
feature vectors.
Decoder q_theta(a, d | z, o_t): its own MobileNet on o_t -> features, concatenated with
z -> dense -> mean and log-std of a 3-d Gaussian over (linear velocity, angular velocity,
distance / distance_scale). Prior r(z) = N(0, I).

Images enter as uint8 [B, H, W, 3] (or float in [0, 1]); the model scales them to [-1, 1]
(ModelConfig.input_norm "unit") or standardises each picture on its own ("image").
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import nnx

from recon_jax.config import IMAGE_NORM_EPS, ModelConfig
from recon_jax.models.mobilenet import MobileNetV1

# Bounds on predicted log-std: exp() of an unbounded output is the paper's choice but makes early
# training spike; the bounds are wide enough never to bind on a trained model.
LOG_STD_MIN, LOG_STD_MAX = -7.0, 3.0


def to_unit_float(images, dtype=jnp.float32):
    """uint8 [0, 255] (or float [0, 1]) -> float in [-1, 1]."""
    if images.dtype == jnp.uint8:
        images = images.astype(dtype) / 255.0
    return images.astype(dtype) * 2.0 - 1.0


def normalize_images(images, input_norm: str = "unit", dtype=jnp.float32):
    """[..., H, W, C] uint8 (or float in [0, 1]) -> float, as ModelConfig.input_norm says.

    "unit": to_unit_float. "image": 0.5 * (x - mean) / sqrt(var + IMAGE_NORM_EPS), mean and var
    per picture and channel over its H x W pixels, computed in float32 (x in [0, 1]); the 0.5
    gives the spread of "unit" inputs, so a "unit" model fine-tunes from its own weights.
    """
    if input_norm == "unit":
        return to_unit_float(images, dtype)
    x = images.astype(jnp.float32)
    if images.dtype == jnp.uint8:
        x = x / 255.0
    mean = jnp.mean(x, axis=(-3, -2), keepdims=True)
    var = jnp.mean(jnp.square(x - mean), axis=(-3, -2), keepdims=True)
    return (0.5 * (x - mean) / jnp.sqrt(var + IMAGE_NORM_EPS)).astype(dtype)


class PairHead(nnx.Module):
    """Late fusion's comparison of two frames' pooled features [B, F] each -> [B, out].

    Each vector is layer-normalised (shared scale and offset), then a hidden ReLU layer sees
    [n_o, n_g, n_o * n_g, |n_o - n_g|]. Why this and not one dense layer on [f_o, f_g,
    f_o * f_g] (session 11's head): pooled MobileNet features of different frames differ by
    about 4% of their mean (std 0.010 against 0.24, RESULTS.md 1g), so without the
    normalisation the product and difference carry almost nothing a linear layer can read,
    and that head learned no distances at all. The absolute difference and the hidden layer
    let the head express "how far apart", which is not linear in the features.
    """

    def __init__(self, features: int, out: int, *, rngs: nnx.Rngs, dtype=jnp.float32):
        self.norm = nnx.LayerNorm(features, dtype=dtype, rngs=rngs)
        self.hidden = nnx.Linear(4 * features, features, dtype=dtype, rngs=rngs)
        # float32 output layer (as LatentGoalModel's heads): bf16 would round the latent
        self.out = nnx.Linear(features, out, dtype=jnp.float32, rngs=rngs)

    def __call__(self, f_obs, f_goal):
        n_obs, n_goal = self.norm(f_obs), self.norm(f_goal)
        pair = jnp.concatenate([n_obs, n_goal, n_obs * n_goal, jnp.abs(n_obs - n_goal)], -1)
        return self.out(jax.nn.relu(self.hidden(pair)))


class LatentGoalModel(nnx.Module):
    """Encoder + decoder of RECON. All outputs are float32 whatever the compute dtype."""

    def __init__(self, cfg: ModelConfig, *, rngs: nnx.Rngs, dtype=jnp.float32):
        self.cfg = cfg
        self.dtype = dtype
        late = cfg.encoder_fusion == "late"
        self.encoder_net = MobileNetV1(
            3 if late else 6, cfg.width, rngs=rngs, dtype=dtype, blocks=cfg.blocks
        )
        out = 2 * cfg.latent_dim if cfg.bottleneck else cfg.latent_dim
        feats = self.encoder_net.features
        if late:
            self.encoder_head = PairHead(feats, out, rngs=rngs, dtype=dtype)
        else:
            self.encoder_head = nnx.Linear(feats, out, dtype=jnp.float32, rngs=rngs)
        self.decoder_net = MobileNetV1(3, cfg.width, rngs=rngs, dtype=dtype, blocks=cfg.blocks)
        # The output layers compute in float32 whatever the compute dtype: their outputs are the
        # loss's inputs, and bf16 (8 bits of mantissa) would round them first: a distance of 40
        # steps (4.0 scaled) to 0.03 (0.3 steps), a log-std by ~3%. They are tiny (1024 x 128,
        # 1088 x 6), so the cost is nothing.
        self.decoder_head = nnx.Linear(
            self.decoder_net.features + cfg.latent_dim, 6, dtype=jnp.float32, rngs=rngs
        )

    def _normalize(self, images):
        return normalize_images(images, self.cfg.input_norm, self.dtype)

    def encode(self, obs, goal):
        """p_phi(z | o_t, o_g). obs, goal: [B, H, W, 3] -> (mean, log_std): [B, latent_dim] each.

        Without the bottleneck log_std is -inf-like (a constant LOG_STD_MIN) and z = mean.
        """
        if self.cfg.encoder_fusion == "late":
            # One trunk call over both frames: one batch, one set of batch statistics.
            both = self.frame_features(jnp.concatenate([obs, goal], axis=0))
            return self.encode_frame_features(*jnp.split(both, 2, axis=0))
        x = jnp.concatenate([self._normalize(obs), self._normalize(goal)], -1)
        return self._posterior(self.encoder_head(self.encoder_net(x)))

    def frame_features(self, images):
        """Late fusion only: the encoder's MobileNet on single frames [B, H, W, 3] -> [B, F].
        A frame's features serve every pair it is in (as o_t or as o_g)."""
        return self.encoder_net(self._normalize(images))

    def encode_frame_features(self, f_obs, f_goal):
        """Late fusion only: p_phi(z | o_t, o_g) from frame_features of both. [B, F] each."""
        return self._posterior(self.encoder_head(f_obs, f_goal))

    def _posterior(self, h):
        h = h.astype(jnp.float32)
        if not self.cfg.bottleneck:
            return h, jnp.full_like(h, LOG_STD_MIN)
        mean, log_std = jnp.split(h, 2, axis=-1)
        return mean, jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)

    def obs_features(self, obs):
        """The decoder's MobileNet on o_t: [B, H, W, 3] -> [B, F]. Reusable across goals."""
        return self.decoder_net(self._normalize(obs))

    def decode_features(self, z, features):
        """q_theta given precomputed o_t features. z: [B, L] -> (mean, log_std): [B, 3] each.

        Output order: (linear velocity, angular velocity, distance / distance_scale).
        """
        h = jnp.concatenate([features, z.astype(features.dtype)], axis=-1)
        out = self.decoder_head(h).astype(jnp.float32)
        mean, log_std = jnp.split(out, 2, axis=-1)
        return mean, jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)

    def decode(self, z, obs):
        """q_theta(a, d | z, o_t). z: [B, L], obs: [B, H, W, 3] -> (mean, log_std): [B, 3]."""
        return self.decode_features(z, self.obs_features(obs))


def distance_steps(cfg: ModelConfig, decoder_mean):
    """Predicted distance in steps from the decoder mean [..., 3]."""
    return decoder_mean[..., 2] * cfg.distance_scale


def prior_logpdf(z):
    """log r(z) under N(0, I). z: [..., L] -> [...]."""
    dim = z.shape[-1]
    return -0.5 * (jnp.sum(z * z, axis=-1) + dim * math.log(2 * math.pi))


def sample_latent(key, mean, log_std):
    """Reparameterised sample z = mean + exp(log_std) * noise."""
    return mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape, mean.dtype)


def count_params(model: nnx.Module) -> int:
    """Number of trainable parameters (nnx.Param leaves)."""
    params = nnx.state(model, nnx.Param)
    return int(sum(x.size for x in jax.tree.leaves(params)))
