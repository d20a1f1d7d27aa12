"""The latent goal model as the exploring agent uses it: distances, feasibility, fine-tuning.

Shared by explore.py (Alg. 1) and navigate.py (Alg. 2). The NNX model is split once into
(graphdef, params, rest); jitted functions merge it back inside (reference/jax-style.md habit 4).
Two graphdefs are kept: eval mode (BatchNorm running averages, used while acting) and train mode
(batch statistics, used by fine-tuning). Any object with the LatentGoalModel methods `encode`,
`obs_features`, `decode_features` and a `cfg` (ModelConfig) works, e.g. a hand-built oracle.

Distances are "d bar" of the paper: the distance component of the decoder mean given the
encoder MEAN, in steps.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx, struct

from recon_jax import losses
from recon_jax.models.goal_model import distance_steps


@struct.dataclass
class AgentModel:
    """A split model. gd_eval / gd_train: static graphdefs; params: nnx.Param state; rest: the
    other state (BatchNorm statistics)."""

    gd_eval: nnx.GraphDef = struct.field(pytree_node=False)
    gd_train: nnx.GraphDef = struct.field(pytree_node=False)
    params: nnx.State
    rest: nnx.State

    def acting(self):
        """The merged eval-mode module (call inside jit)."""
        return nnx.merge(self.gd_eval, self.params, self.rest)


def split_model(model: nnx.Module) -> AgentModel:
    """Splits an NNX goal model into the two graphdefs and its state (mode is restored)."""
    model.train()
    gd_train, params, rest = nnx.split(model, nnx.Param, ...)
    model.eval()
    gd_eval, _, _ = nnx.split(model, nnx.Param, ...)
    model.train()
    return AgentModel(gd_eval=gd_eval, gd_train=gd_train, params=params, rest=rest)


def encode_distance(m, obs, goal, feats):
    """obs, goal: [B, H, W, 3]; feats: [B, F] decoder features of obs.

    Returns (mean, log_std) of p(z | obs, goal) [B, L] each and d bar [B] in steps.
    """
    mean, log_std = m.encode(obs, goal)
    dec, _ = m.decode_features(mean, feats)
    return mean, log_std, distance_steps(m.cfg, dec)


def encode_distance_many(m, pairs):
    """encode_distance on several (obs, goal, feats) batches in ONE encoder / decoder-head call.

    One big batch instead of several small ones: fewer MobileNet instances to compile (each call
    site is compiled separately) and better device utilisation. Returns a list of results.
    """
    sizes = [o.shape[0] for o, _, _ in pairs]
    cat = lambda i: jnp.concatenate([pr[i] for pr in pairs], axis=0)
    mean, log_std, d = encode_distance(m, cat(0), cat(1), cat(2))
    cuts = list(np.cumsum(sizes)[:-1])
    return list(
        zip(jnp.split(mean, cuts), jnp.split(log_std, cuts), jnp.split(d, cuts), strict=True)
    )


def obs_node_pairs(obs, feats, node_obs):
    """(obs repeated, node_obs, feats repeated) flattened to [N * M, ...]: obs -> every node."""
    n, mm = node_obs.shape[:2]
    rep = lambda x: jnp.broadcast_to(x[:, None], (n, mm, *x.shape[1:])).reshape(
        n * mm, *x.shape[1:]
    )
    return rep(obs), node_obs.reshape(n * mm, *obs.shape[1:]), rep(feats)


def obs_to_nodes(m, obs, feats, node_obs):
    """From each world's observation to each of its nodes.

    obs: [N, H, W, 3], feats: [N, F], node_obs: [N, M, H, W, 3]
    -> mean, log_std [N, M, L], d bar [N, M] (steps from obs to node). The encoder runs on all
    N * M pairs at once; invalid slots are computed too and masked by the graph ops.
    """
    n, mm = node_obs.shape[:2]
    mean, log_std, d = encode_distance(m, *obs_node_pairs(obs, feats, node_obs))
    return mean.reshape(n, mm, -1), log_std.reshape(n, mm, -1), d.reshape(n, mm)


def nodes_to_obs(m, node_obs, obs):
    """From each of a world's nodes to that world's observation (e.g. its goal image).

    node_obs: [N, M, H, W, 3], obs: [N, H, W, 3] -> mean, log_std [N, M, L], d bar [N, M]
    (steps from node j, as o_t, to obs, as the goal): the direction of the graph's in-edges
    (graph.add_node's dists_from_nodes) and of the stop test d(o_t -> o_g) < delta1.
    """
    n, mm = node_obs.shape[:2]
    flat = node_obs.reshape(n * mm, *obs.shape[1:])
    rep = jnp.broadcast_to(obs[:, None], (n, mm, *obs.shape[1:])).reshape(flat.shape)
    mean, log_std, d = encode_distance(m, flat, rep, m.obs_features(flat))
    return mean.reshape(n, mm, -1), log_std.reshape(n, mm, -1), d.reshape(n, mm)


def prior_tail_prob(z):
    """P_{z' ~ N(0, I)}(r(z') <= r(z)) = P(chi2_L >= ||z||^2) = Q(L / 2, ||z||^2 / 2). [..., L].

    The paper's feasibility test r(z) > eps cannot be applied to the raw density: in 64
    dimensions N(0, I) peaks at (2 pi)^-32 ~ 1e-26, so every z would fail. The tail probability
    is the calibrated version of the same idea: the fraction of prior samples that are LESS likely
    than z. A goal embedding in the typical set (||z||^2 ~ L) scores ~0.5; one far out in the
    tail (out of distribution) scores below eps = 1e-2.
    """
    dim = z.shape[-1]
    return jax.scipy.special.gammaincc(dim / 2.0, 0.5 * jnp.sum(z * z, axis=-1))


def policy_action(m, z, feats, max_linear, max_angular):
    """SubgoalNavigate's action: the decoder mean's (v, w) clipped to the robot limits. [B, 2]."""
    dec, _ = m.decode_features(z, feats)
    v = jnp.clip(dec[:, 0], -max_linear, max_linear)
    w = jnp.clip(dec[:, 1], -max_angular, max_angular)
    return jnp.stack([v, w], axis=-1)


# ---------------------------------------------------------------------------------------------
# Fine-tuning on the collected segments (Alg. 1 line "Step L for gamma epochs").


def sample_batch(buffer, key, batch_size):
    """Relabelled (o_t, o_H, a_t, H - t) samples from a SegmentBuffer of all worlds.

    Segments are drawn with probability proportional to their length, then t uniformly in
    [0, length), so every stored step is equally likely. The goal is the segment's endpoint
    frame, the distance label its length minus t (paper: D_w = (o_t, o_H, a_t, H - t)).
    """
    frames, actions, length = buffer.frames, buffer.actions, buffer.length
    n, s = length.shape
    k_seg, k_t = jax.random.split(key)
    flat_len = length.reshape(-1).astype(jnp.float32)
    idx = jax.random.categorical(k_seg, jnp.log(flat_len), shape=(batch_size,))
    w, g = idx // s, idx % s
    seg_len = length[w, g]
    t = jnp.floor(jax.random.uniform(k_t, (batch_size,)) * seg_len).astype(jnp.int32)
    t = jnp.minimum(t, seg_len - 1)
    return {
        "obs": frames[w, g, t],
        "goal": frames[w, g, seg_len],
        "action": actions[w, g, t],
        "distance": (seg_len - t).astype(jnp.float32),
    }


def make_finetune(optimizer: optax.GradientTransformation, *, batch_size: int, chunk: int):
    """A jitted `chunk`-step Adam loop on Eq. 2: (agent, opt_state, buffer, key, beta) ->
    (agent, opt_state, mean loss). Weights are shared across worlds: every step's batch mixes the
    data of all worlds (one model for the whole sweep)."""

    def loss_fn(params, rest, gd, batch, key, beta):
        # copy=True: fresh Variables at this trace level, so train-mode BatchNorm may update them.
        model = nnx.merge(gd, params, rest, copy=True)
        loss, _ = losses.recon_loss(model, batch, key, beta)
        _, _, new_rest = nnx.split(model, nnx.Param, ...)
        return loss, new_rest

    @jax.jit
    def run(agent: AgentModel, opt_state, buffer, key, beta):
        def step(carry, k):
            params, rest, opt = carry
            k_batch, k_loss = jax.random.split(k)
            batch = sample_batch(buffer, k_batch, batch_size)
            (loss, rest), grads = jax.value_and_grad(loss_fn, has_aux=True)(
                params, rest, agent.gd_train, batch, k_loss, beta
            )
            updates, opt = optimizer.update(grads, opt, params)
            return (optax.apply_updates(params, updates), rest, opt), loss

        (params, rest, opt_state), loss = jax.lax.scan(
            step, (agent.params, agent.rest, opt_state), jax.random.split(key, chunk)
        )
        return agent.replace(params=params, rest=rest), opt_state, jnp.mean(loss)

    return run
