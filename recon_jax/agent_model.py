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


def with_compute_dtype(m, dtype):
    """A copy of the NNX goal model m whose layers compute in dtype (bfloat16 for association):
    the same parameters and statistics, cast per call by each layer; outputs stay float32 (the
    model casts its heads' outputs). Call inside jit: the copy is made while tracing. A model
    that is not an nnx.Module (a hand-built oracle) is returned as it is."""
    if not isinstance(m, nnx.Module) or getattr(m, "dtype", None) == jnp.dtype(dtype):
        return m
    copy = nnx.merge(*nnx.split(m))  # a new object: m itself keeps its dtype for the policy
    for _, module in nnx.iter_graph(copy):
        if isinstance(module, nnx.Module) and hasattr(module, "dtype"):
            module.dtype = dtype
    return copy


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


def _per_slot(x, mm):
    """[N, ...] -> [N * mm, ...]: each world's row repeated once per node slot."""
    n = x.shape[0]
    return jnp.broadcast_to(x[:, None], (n, mm, *x.shape[1:])).reshape(n * mm, *x.shape[1:])


def node_pairs(m, obs, feats, node_obs, directions):
    """Encoder + distance head between each world's observation and every one of its node
    slots, all requested directions in ONE call (valid or not: the graph ops mask).

    obs: [N, H, W, 3]; feats: [N, F] decoder features of obs (read by "to" only, else None);
    node_obs: [N, M, H, W, 3]; directions: "to" (obs as o_t -> node j as goal: association)
    and / or "from" (node j as o_t -> obs as goal: the graph's in-edges, the goal's vertex).
    Returns one (mean [N, M, L], log_std [N, M, L], d bar [N, M]) per direction, in order.
    """
    n, mm = node_obs.shape[:2]
    flat = node_obs.reshape(n * mm, *obs.shape[1:])
    if is_late_fusion(m):
        return _node_pairs_late(m, obs, feats, flat, n, mm, directions)
    rep = _per_slot(obs, mm)
    pairs = {"to": lambda: (rep, flat, _per_slot(feats, mm)),
             "from": lambda: (flat, rep, m.obs_features(flat))}  # fmt: skip
    out = encode_distance_many(m, [pairs[d]() for d in directions])
    per_world = lambda x: x.reshape(n, mm, *x.shape[1:])
    return [tuple(per_world(x) for x in r) for r in out]


def is_late_fusion(m) -> bool:
    """Whether m's encoder sees each frame on its own (ModelConfig.encoder_fusion "late")."""
    return m.cfg.encoder_fusion == "late"


def _node_pairs_late(m, obs, feats, flat, n, mm, directions):
    """node_pairs for a late-fusion encoder: each frame's encoder features once (N + N * M
    MobileNet passes on single frames, where early fusion runs N * M on stacked pairs per
    direction), then node_pairs_cached; the decoder's features of the nodes only for "from"."""
    per_slot = lambda x: x.reshape(n, mm, -1)
    dec = per_slot(m.obs_features(flat)) if "from" in directions else jnp.zeros((n, mm, 0))
    nf = NodeFeatures(enc=per_slot(m.frame_features(flat)), dec=dec)
    return node_pairs_cached(m, m.frame_features(obs), feats, nf, directions)


@struct.dataclass
class NodeFeatures:
    """Per-frame features of every graph slot, for a late-fusion encoder (is_late_fusion):
    with them association and graph expansion run only the dense heads per (frame, node) pair.

    enc: float32 [N, M, F_enc]  frame_features (the encoder's MobileNet) of each node image.
    dec: float32 [N, M, F_dec]  obs_features (the decoder's MobileNet) of each node image.
    Slots without a node hold whatever was there (the graph ops mask by valid). Valid only for
    the weights they were computed with: recompute after fine-tuning (node_features).
    """

    enc: jax.Array
    dec: jax.Array


def node_features(m, node_obs, valid, chunk=16, max_pixels=0) -> NodeFeatures:
    """NodeFeatures of node_obs [N, M, H, W, 3], in chunks of `chunk` slots (capped by
    max_pixels per encoder call, effective_chunk); chunks in which no world has a valid slot
    (valid: bool [N, M]) are skipped and read 0."""
    n, mm = node_obs.shape[:2]
    c = effective_chunk(n, mm, chunk, 1, node_obs.shape[2:4], max_pixels)

    def run(take):
        flat = take(node_obs).reshape(n * c, *node_obs.shape[2:])
        per_slot = lambda x: x.reshape(n, c, -1).astype(jnp.float32)
        enc, dec = m.frame_features(flat), m.obs_features(flat)
        return NodeFeatures(enc=per_slot(enc), dec=per_slot(dec))

    zeros = lambda shapes: jax.tree.map(lambda a: jnp.zeros(a.shape, a.dtype), shapes)
    return _over_used_chunks(run, zeros, valid, c)


def set_node_features(nf: NodeFeatures, slot, enc, dec, write) -> NodeFeatures:
    """nf with slot [N] of each world set to enc [N, F_enc] / dec [N, F_dec] where write [N]
    (and slot >= 0: graph.add_node's -1 on overflow writes nothing)."""
    ok = write & (slot >= 0)
    idx = jnp.maximum(slot, 0)
    rows = jnp.arange(nf.enc.shape[0])
    put = lambda a, v: a.at[rows, idx].set(jnp.where(ok[:, None], v.astype(a.dtype), a[rows, idx]))
    return NodeFeatures(enc=put(nf.enc, enc), dec=put(nf.dec, dec))


def node_pairs_cached(m, f_obs, feats, nf: NodeFeatures, directions):
    """node_pairs from per-frame features: f_obs [N, F_enc] (frame_features of obs), feats
    [N, F_dec] (obs_features of obs), nf the nodes'. No MobileNet runs: only the encoder's and
    the decoder's dense heads over N x M pairs per direction. Same outputs as node_pairs."""
    n, mm = nf.enc.shape[:2]
    flat = lambda x: x.reshape(n * mm, x.shape[-1])
    f_rep = _per_slot(f_obs, mm)
    pairs = {"to": lambda: (f_rep, flat(nf.enc), _per_slot(feats, mm)),
             "from": lambda: (flat(nf.enc), f_rep, flat(nf.dec))}  # fmt: skip
    return _pair_heads(m, [pairs[d]() for d in directions], n, mm)


def _pair_heads(m, chosen, n, mm):
    """Encoder head + decoder head on (f_o_t, f_o_g, decoder features of o_t) triples, one call
    for all directions. Returns one (mean, log_std, d bar) per direction, [N, M, ...]."""
    cat = lambda i: jnp.concatenate([pr[i] for pr in chosen], axis=0)
    mean, log_std = m.encode_frame_features(cat(0), cat(1))
    dec, _ = m.decode_features(mean, cat(2))
    d = distance_steps(m.cfg, dec)
    k = len(chosen)
    per_world = lambda x: x.reshape(k, n, mm, *x.shape[1:])
    mean, log_std, d = per_world(mean), per_world(log_std), per_world(d)
    return [(mean[i], log_std[i], d[i]) for i in range(k)]


def effective_chunk(n, slots, chunk, n_directions, image_hw, max_pixels):
    """The slot chunk C actually used: `chunk` (<= 0: all slots), shrunk so one chunk's encoder
    batch, n x C x n_directions image pairs of image_hw, stays under max_pixels (<= 0: no cap).

    The encoder's activations grow with the pairs in one call: at 4,096 worlds, C = 16 and
    both directions, 131,072 pairs of 64x48 needed more than an H100's 80 GB for the paper-size
    model (BENCHMARKS.md), where 1,024 worlds (32,768 pairs) ran. At least 1 slot.
    """
    c = slots if chunk <= 0 or chunk >= slots else int(chunk)
    if max_pixels > 0:
        per_slot = n * n_directions * image_hw[0] * image_hw[1]
        c = min(c, max(1, int(max_pixels) // per_slot))
    return c


def node_pairs_chunked(m, obs, feats, node_obs, valid, chunk, directions, max_pixels=0):
    """`node_pairs` that skips the node slots no world uses. valid: bool [N, M]; chunk: C,
    capped by max_pixels per encoder call (effective_chunk).

    Association and graph expansion used to run the encoder on every (world, slot) pair, but a
    graph fills its slots as a prefix (graph.add_node takes the first free slot; nothing is
    deleted) and grows by at most one node per cycle, so early in an episode most slots are
    empty. Here the M slots are cut into K = ceil(M / C) chunks of C, encoded one after another
    (lax.map); a chunk in which no world has a valid slot is skipped: lax.cond on a SCALAR
    predicate, a real branch as long as no caller vmaps this (under vmap cond becomes a select
    that runs both sides). Its slots read d bar = +inf and mean = log_std = 0: absent for every
    graph op, which mask by valid anyway. When C does not divide M the last chunk starts at
    M - C, overlapping the one before (padding node_obs to K * C slots would copy all of it).
    C <= 0 or C >= M: one chunk, exactly `node_pairs`. Valid slots get node_pairs' values (up
    to float rounding of a different batch size); the cost is ~C / M of it per used chunk.
    """
    n, mm = node_obs.shape[:2]
    chunk = effective_chunk(n, mm, chunk, len(directions), obs.shape[1:3], max_pixels)
    if chunk >= mm:
        return node_pairs(m, obs, feats, node_obs, directions)
    run = lambda take: node_pairs(m, obs, feats, take(node_obs), directions)
    absent = lambda shapes: [
        (jnp.zeros(mu.shape, mu.dtype), jnp.zeros(ls.shape, ls.dtype), jnp.full(d.shape, jnp.inf))
        for mu, ls, d in shapes
    ]
    return _over_used_chunks(run, absent, valid, chunk)


def _over_used_chunks(run, absent, valid, chunk):
    """The M slots of valid [N, M] cut into K = ceil(M / C) chunks of C (the last starts at
    M - C, overlapping the one before), run(take) on each in turn (lax.map; take slices a
    chunk's slots from any [N, M, ...] array), absent(shapes) instead where no world has a
    valid slot (lax.cond on a scalar: a real branch unless vmapped). run returns a pytree of
    [N, C, ...] leaves; the result has [N, M, ...] leaves, slot j from its chunk."""
    mm = valid.shape[1]
    k = -(-mm // chunk)
    starts = np.minimum(np.arange(k) * chunk, mm - chunk)

    def one(start):
        take = lambda x: jax.lax.dynamic_slice_in_dim(x, start, chunk, axis=1)
        shapes = jax.eval_shape(lambda: run(take))
        return jax.lax.cond(jnp.any(take(valid)), lambda: run(take), lambda: absent(shapes))

    out = jax.lax.map(one, jnp.asarray(starts, jnp.int32))  # leaves [K, N, C, ...]
    # Slot j from its chunk (static indices): the last chunk holds the slots past (K - 1) * C.
    of = np.minimum(np.arange(mm) // chunk, k - 1)
    at = np.arange(mm) - starts[of]
    return jax.tree.map(lambda x: jnp.moveaxis(x[of, :, at], 0, 1), out)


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


def sample_batch(
    buffer, key, batch_size, negative_fraction=0.0, negative_distance=40.0, negative_min_gap=40
):
    """Relabelled (o_t, o_H, a_t, H - t) samples from a SegmentBuffer of all worlds.

    Segments are drawn with probability proportional to their length, then t uniformly in
    [0, length), so every stored step is equally likely. The goal is the segment's endpoint
    frame, the distance label its length minus t (paper: D_w = (o_t, o_H, a_t, H - t)).

    negative_fraction (not in the paper; static): that share of samples instead takes its goal
    from ANOTHER segment of the same world (any frame of it), labelled `negative_distance` steps
    with no action target ("negative": True), as `recon train --same-file-negatives` does
    offline. Segments alone only ever show goals under H steps away, so fine-tuning on them
    teaches that every place of the world is near. A world with one segment so far gets none.
    negative_min_gap (static, control steps; = TrainConfig.same_file_min_gap): a negative's goal
    is at least this many steps of driving away from o_t in time. Consecutive segments share a
    frame (a cycle starts where the last one ended), so without the gap the same (o_t, goal)
    pair would be a positive labelled length - t and a negative labelled negative_distance. The
    buffer does not keep times: a segment written d segments later starts >= d * H steps later,
    so segments ceil(gap / H) + 1 or more apart in write order qualify (every frame of them).
    """
    frames, actions, length = buffer.frames, buffer.actions, buffer.length
    n, s = length.shape
    k_seg, k_t, k_neg, k_oseg, k_ot = jax.random.split(key, 5)
    flat_len = length.reshape(-1).astype(jnp.float32)
    idx = jax.random.categorical(k_seg, jnp.log(flat_len), shape=(batch_size,))
    w, g = idx // s, idx % s
    seg_len = length[w, g]
    t = jnp.floor(jax.random.uniform(k_t, (batch_size,)) * seg_len).astype(jnp.int32)
    t = jnp.minimum(t, seg_len - 1)
    batch = {
        "obs": frames[w, g, t],
        "goal": frames[w, g, seg_len],
        "action": actions[w, g, t],
        "distance": (seg_len - t).astype(jnp.float32),
    }
    if not negative_fraction > 0:
        return batch
    # Another non-empty segment of the same world far enough apart in time, uniformly, then a
    # frame 0..length of it. Write order of slot j: total - 1 - ((cursor - 1 - j) mod S).
    horizon = frames.shape[2] - 1
    min_apart = -(-int(negative_min_gap) // horizon) + 1
    slots = jnp.arange(s)
    order = buffer.total[:, None] - 1 - jnp.mod(buffer.cursor[:, None] - 1 - slots[None, :], s)
    apart = jnp.abs(order[w] - jnp.take_along_axis(order[w], g[:, None], axis=1))  # [B, S]
    other = (length[w] > 0) & (apart >= min_apart)  # [B, S]
    g2 = jax.random.categorical(k_oseg, jnp.where(other, 0.0, -jnp.inf))
    len2 = length[w, g2]
    t2 = jnp.floor(jax.random.uniform(k_ot, (batch_size,)) * (len2 + 1)).astype(jnp.int32)
    neg = (jax.random.uniform(k_neg, (batch_size,)) < negative_fraction) & other.any(-1)
    pick = lambda a, b: jnp.where(neg.reshape((-1,) + (1,) * (a.ndim - 1)), a, b)
    batch["goal"] = pick(frames[w, g2, jnp.minimum(t2, len2)], batch["goal"])
    batch["distance"] = jnp.where(neg, jnp.float32(negative_distance), batch["distance"])
    batch["negative"] = neg
    return batch


def make_finetune(
    optimizer: optax.GradientTransformation,
    *,
    batch_size: int,
    chunk: int,
    negative_fraction: float = 0.0,
    negative_distance: float = 40.0,
    negative_min_gap: int = 40,
):
    """A jitted `chunk`-step Adam loop on Eq. 2: (agent, opt_state, buffer, key, beta) ->
    (agent, opt_state, mean loss). Weights are shared across worlds: every step's batch mixes the
    data of all worlds (one model for the whole sweep). negative_*: see sample_batch.
    The objective is Eq. 2 as written (unit action weight, no free nats, the learned variance),
    whatever the pretraining's TrainConfig used: the paper fine-tunes with Eq. 2."""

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
            batch = sample_batch(
                buffer, k_batch, batch_size, negative_fraction, negative_distance, negative_min_gap
            )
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
