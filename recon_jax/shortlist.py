"""Association against a shortlist of the graph's nodes (ExploreConfig.association_shortlist).

The paper's AssociateToVertex and ExpandGraph pair a frame with EVERY node of the graph, and
with the early-fusion encoder each pair is a MobileNet pass: a cycle costs 2 x (nodes) passes
for them against ~50 for its 20 control steps, so an exploration slows as its graph grows (a
20-minute run holds ~240 nodes). Here a frame is paired only with the K nodes whose decoder
features are nearest its own (cosine similarity), plus the `recent` nodes added last: the
decoder's MobileNet runs on every frame anyway (the policy reads it), so a node's features cost
one pass when it is added, and choosing the K costs a [F] x [M, F] product a world.

A graph of at most K nodes is scored in full (the same results as without a shortlist); past
that the shortlist's nearest node can differ from the full association's, and edges to nodes
outside it are not made. How often, on explorations of the shipped model, is measured by
experiments/association_shortlist.py (docs/BENCHMARKS.md "Association shortlist").

Arrays: unit features [N, M, F] float32 (L2-normalised; slots without a node hold anything, the
valid mask rules), shortlists as slots [N, K] int32 with ok [N, K] bool (False: no node there).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from recon_jax import agent_model as am


def unit(feats):
    """feats [..., F] scaled to unit length (cosine similarity as a dot product)."""
    norm = jnp.linalg.norm(feats.astype(jnp.float32), axis=-1, keepdims=True)
    return feats.astype(jnp.float32) / jnp.maximum(norm, 1e-12)


def node_unit_features(m, node_obs, valid, chunk=16, max_pixels=0):
    """unit(obs_features) of every used slot of node_obs [N, M, H, W, 3] (valid: bool [N, M]),
    in chunks of slots as association runs (chunks no world uses are skipped and read 0)."""
    n, mm = node_obs.shape[:2]
    c = am.effective_chunk(n, mm, chunk, 1, node_obs.shape[2:4], max_pixels)

    def run(take):
        flat = take(node_obs).reshape(n * c, *node_obs.shape[2:])
        return unit(m.obs_features(flat)).reshape(n, c, -1)

    zeros = lambda shapes: jnp.zeros(shapes.shape, shapes.dtype)
    return am._over_used_chunks(run, zeros, valid, c)


def set_slot(node_unit, slot, feats, write):
    """node_unit with slot [N] of each world set to unit(feats [N, F]) where write [N] and
    slot >= 0 (graph.add_node returns -1 on overflow)."""
    ok = write & (slot >= 0)
    rows = jnp.arange(node_unit.shape[0])
    idx = jnp.maximum(slot, 0)
    new = jnp.where(ok[:, None], unit(feats), node_unit[rows, idx])
    return node_unit.at[rows, idx].set(new)


def pick(node_unit, valid, num_nodes, feats, k: int, recent: int = 0):
    """The shortlist of frames with decoder features feats [N, F]: (slots [N, K], ok [N, K]).

    The `recent` slots filled last (graph slots fill in insertion order, graph.add_node, so
    those are num_nodes - recent .. num_nodes - 1), then the nodes of highest cosine similarity
    to feats among the others, K in all. ok is False where the graph has fewer than K nodes."""
    n, mm = valid.shape
    slots = jnp.arange(mm)[None, :]
    is_recent = (slots >= num_nodes[:, None] - recent) & valid
    sim = jnp.einsum("nf,nmf->nm", unit(feats), node_unit)
    # recent nodes first (any score above the cosine's range), then by similarity, absent last
    score = jnp.where(valid, jnp.where(is_recent, 2.0 + slots / mm, sim), -jnp.inf)
    top, idx = jax.lax.top_k(score, k)
    return idx.astype(jnp.int32), jnp.isfinite(top)


def pairs_on(run, node_obs, idx, ok):
    """run(sub_obs, sub_valid) on the shortlisted node images (sub_obs [N, K, H, W, 3]), its
    per-direction (mean, log_std, d bar) of [N, K] scattered back to [N, M] slots: mean and
    log_std 0 and d bar +inf outside the shortlist (absent for every graph op)."""
    n, mm = node_obs.shape[:2]
    sub = jnp.take_along_axis(node_obs, idx[:, :, None, None, None], axis=1)
    rows = jnp.arange(n)[:, None]

    def back(x, fill):
        x = jnp.where(ok.reshape(*ok.shape, *([1] * (x.ndim - 2))), x, fill)
        full = jnp.full((n, mm, *x.shape[2:]), fill, x.dtype)
        return full.at[rows, idx].set(x)

    return [
        (back(mean, 0.0), back(log_std, 0.0), back(d, jnp.inf)) for mean, log_std, d in run(sub, ok)
    ]
