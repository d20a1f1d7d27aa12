"""Association against a shortlist of the graph's nodes (ExploreConfig.association_shortlist).

The paper's AssociateToVertex and ExpandGraph pair a frame with EVERY node of the graph, and
with the early-fusion encoder each pair is a MobileNet pass: a cycle costs 2 x (nodes) passes
for them against ~50 for its 20 control steps, so an exploration slows as its graph grows (a
20-minute run holds ~240 nodes). Here a frame is paired only with the `recent` nodes added
last and then the nodes whose descriptors are nearest its own (cosine similarity), K in all.
Descriptors (ExploreConfig.association_descriptor), cached per node when it is added:
  "pixels"   the frame average-pooled to 8 x 6 pixels (x 3 colours), less its mean: the
             model's nearest node is usually among the pixel-nearest ones (on the shipped
             model's explorations the K = 32 nearest hold it 86% of the time)
  "decoder"  the decoder MobileNet's features (the policy computes them for every frame): for
             the shipped model no better than K nodes at random (docs/BENCHMARKS.md)
Choosing the K costs a [D] x [M, D] product a world.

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


DESCRIPTORS = ("pixels", "decoder")
THUMB_HW = (6, 8)


def thumbnail(frames):
    """uint8 frames [..., H, W, 3] -> float32 [..., 6 * 8 * 3]: average-pooled to 6 x 8 pixels
    (an exact block mean when 6 divides H and 8 divides W, e.g. 48 x 64 and 120 x 160; an
    antialiased resize otherwise), less the thumbnail's own mean (a brightness shift is not a
    different place)."""
    *lead, h, w, c = frames.shape
    x = frames.astype(jnp.float32).reshape(-1, h, w, c)
    th, tw = THUMB_HW
    if h % th == 0 and w % tw == 0:
        x = x.reshape(-1, th, h // th, tw, w // tw, c).mean(axis=(2, 4))
    else:
        x = jax.image.resize(x, (x.shape[0], th, tw, c), "linear", antialias=True)
    x = x.reshape(*lead, th * tw * c)
    return x - x.mean(axis=-1, keepdims=True)


def descriptor(kind: str, frames, feats):
    """The shortlist's descriptor of frames [B, H, W, 3] whose decoder features are feats
    [B, F] (kind "decoder"; unused for "pixels"), unit length: [B, D]."""
    if kind == "pixels":
        return unit(thumbnail(frames))
    if kind == "decoder":
        return unit(feats)
    raise ValueError(f"association descriptor must be one of {DESCRIPTORS}, not {kind!r}")


def node_unit_features(m, node_obs, valid, chunk=16, max_pixels=0, kind="decoder"):
    """descriptor(kind) of every used slot of node_obs [N, M, H, W, 3] (valid: bool [N, M]):
    [N, M, D]; for "decoder" the MobileNet runs in chunks of slots as association does (chunks
    no world uses are skipped and read 0)."""
    if kind == "pixels":
        return unit(thumbnail(node_obs))
    n, mm = node_obs.shape[:2]
    c = am.effective_chunk(n, mm, chunk, 1, node_obs.shape[2:4], max_pixels)

    def run(take):
        flat = take(node_obs).reshape(n * c, *node_obs.shape[2:])
        return unit(m.obs_features(flat)).reshape(n, c, -1)

    zeros = lambda shapes: jnp.zeros(shapes.shape, shapes.dtype)
    return am._over_used_chunks(run, zeros, valid, c)


def set_slot(node_unit, slot, desc, write):
    """node_unit with slot [N] of each world set to the unit descriptors desc [N, D] where
    write [N] and slot >= 0 (graph.add_node returns -1 on overflow)."""
    ok = write & (slot >= 0)
    rows = jnp.arange(node_unit.shape[0])
    idx = jnp.maximum(slot, 0)
    new = jnp.where(ok[:, None], desc, node_unit[rows, idx])
    return node_unit.at[rows, idx].set(new)


def pick(node_unit, valid, desc, k: int, recent: int = 0):
    """The shortlist of frames with unit descriptors desc [N, D]: (slots [N, K], ok [N, K]).

    The `recent` valid slots filled last (slots fill in insertion order, graph.add_node, and
    are never freed), then the nodes of highest cosine similarity to desc among the others, K
    in all. ok is False where the graph has fewer than K nodes. Recency is the rank among the
    valid slots, not the slot index, so a graph with empty slots between nodes (one loaded
    from a file) marks no node recent when recent = 0."""
    n, mm = valid.shape
    slots = jnp.arange(mm)[None, :]
    rank = jnp.cumsum(valid, axis=1)  # 1 for the first valid slot, ..., the count at the last
    is_recent = valid & (rank > rank[:, -1:] - recent)
    sim = jnp.einsum("nf,nmf->nm", desc, node_unit)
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
