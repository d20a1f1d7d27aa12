"""RECON's topological memory as a fixed-capacity pytree (paper appendix, Alg. "subroutines").

One `GraphState` describes the graph of ONE world; batch it with `jax.vmap`. Every operation is
pure and jittable: nodes live in M preallocated slots with a `valid` mask, edges in a dense
[M, M] matrix of predicted distances (inf = no edge). The graph never calls the model: callers
pass the predicted distances in (explore.py computes them), which keeps this module testable
against plain graph libraries.

Conventions
- dist[i, j] is the predicted number of steps from node i (as o_t) to node j (as goal).
  The matrix is directed because the model's predictions are: d(o_i -> o_j) != d(o_j -> o_i).
- The diagonal of a valid node is 0; rows and columns of invalid slots are inf.
- Negative predictions (an untrained decoder can make them) are clamped to 0 so that shortest
  paths stay well defined (Dijkstra needs non-negative weights).
- Capacity overflow is never silent: an insert that finds no free slot is dropped, the state is
  otherwise unchanged, and `overflow` is raised for good.
"""

from __future__ import annotations

import json
import zipfile
import zlib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from recon_jax.errors import UserError

GRAPH_FORMAT_VERSION = 1
INF = jnp.inf


@struct.dataclass
class GraphState:
    """Topological graph of one world (M = capacity slots; add a leading [N] axis under vmap).

    node_obs: uint8 [M, H, W, 3]  node observations at model resolution.
    node_pose: float32 [M, 3]     ground-truth (x, y, yaw) at insertion: plots and metrics only,
                                  never read by the agent.
    counts: int32 [M]             visitation counts (0 on invalid slots).
    valid: bool [M]               slot holds a node.
    dist: float32 [M, M]          predicted-distance edge weights in steps, inf = no edge.
    driven: bool [M, M]           the edge was driven (a temporal edge: the robot went from src
                                  to dst in one cycle), not only predicted.
    num_nodes: int32 []           == valid.sum().
    overflow: bool []             an insert found no free slot (sticky).
    """

    node_obs: jax.Array
    node_pose: jax.Array
    counts: jax.Array
    valid: jax.Array
    dist: jax.Array
    driven: jax.Array
    num_nodes: jax.Array
    overflow: jax.Array

    @property
    def capacity(self) -> int:
        return self.valid.shape[-1]


def init_graph(capacity: int, image_shape: tuple[int, int, int]) -> GraphState:
    """An empty graph with `capacity` slots for images of shape (H, W, 3)."""
    m = int(capacity)
    return GraphState(
        node_obs=jnp.zeros((m, *image_shape), jnp.uint8),
        node_pose=jnp.zeros((m, 3), jnp.float32),
        counts=jnp.zeros((m,), jnp.int32),
        valid=jnp.zeros((m,), bool),
        dist=jnp.full((m, m), INF, jnp.float32),
        driven=jnp.zeros((m, m), bool),
        num_nodes=jnp.zeros((), jnp.int32),
        overflow=jnp.zeros((), bool),
    )


def edge_weights(dists, valid, edge_threshold):
    """ExpandGraph's edge rule: keep a predicted distance as an edge iff it is < edge_threshold.

    The paper adds an edge to every existing node, weighted by the predicted distance
    (edge_threshold = inf reproduces that). We default to a finite threshold in ExploreConfig
    because the model is trained on goals at most `max_horizon` steps ahead: longer predictions
    are extrapolation and, as graph shortcuts, send the planner across unseen ground.
    dists: [M] -> [M] float32 with inf where there is no edge.
    """
    d = jnp.maximum(dists.astype(jnp.float32), 0.0)
    return jnp.where(valid & (d < edge_threshold), d, INF)


def add_node(g: GraphState, obs, pose, dists_to_nodes, dists_from_nodes, edge_threshold):
    """ExpandGraph: insert o_t as a node with count 1 and edges under `edge_threshold`.

    obs: uint8 [H, W, 3]; pose: [3] ground truth (bookkeeping only);
    dists_to_nodes[j]: predicted steps from the new observation to node j (edge new -> j);
    dists_from_nodes[j]: predicted steps from node j to the new observation (edge j -> new).
    Entries for invalid slots are ignored. Returns (g, index); index = -1 and g.overflow set when
    the graph is full (the insert is dropped, everything else unchanged).
    """
    free = ~g.valid
    has_free = jnp.any(free)
    slot = jnp.argmax(free)  # first free slot (Craftax spawn idiom)
    out_w = edge_weights(dists_to_nodes, g.valid, edge_threshold)
    in_w = edge_weights(dists_from_nodes, g.valid, edge_threshold)
    out_w = out_w.at[slot].set(0.0)  # self loop of the new node
    in_w = in_w.at[slot].set(0.0)
    dist = g.dist.at[slot, :].set(out_w).at[:, slot].set(in_w)
    new = GraphState(
        node_obs=g.node_obs.at[slot].set(obs.astype(jnp.uint8)),
        node_pose=g.node_pose.at[slot].set(pose.astype(jnp.float32)),
        counts=g.counts.at[slot].set(1),
        valid=g.valid.at[slot].set(True),
        dist=dist,
        driven=g.driven.at[slot, :].set(False).at[:, slot].set(False),
        num_nodes=g.num_nodes + 1,
        overflow=g.overflow,
    )
    out = jax.tree.map(lambda a, b: jnp.where(has_free, a, b), new, g)
    out = out.replace(overflow=g.overflow | ~has_free)
    return out, jnp.where(has_free, slot, -1).astype(jnp.int32)


def set_edge(g: GraphState, src, dst, weight, driven=False):
    """Sets dist[src, dst] = weight (clamped >= 0) when both slots are valid and src != dst;
    driven marks it as an edge the robot drove (graph.driven)."""
    ok = g.valid[src] & g.valid[dst] & (src != dst) & (src >= 0) & (dst >= 0)
    w = jnp.maximum(jnp.asarray(weight, jnp.float32), 0.0)
    mark = g.driven[src, dst] | (ok & driven)
    return g.replace(
        dist=g.dist.at[src, dst].set(jnp.where(ok, w, g.dist[src, dst])),
        driven=g.driven.at[src, dst].set(mark),
    )


def driven_only(g: GraphState) -> GraphState:
    """The graph with only its driven edges (planning over the robot's own traversals)."""
    return g.replace(dist=jnp.where(g.driven, g.dist, INF))


def associate(dists_from_obs, g: GraphState):
    """AssociateToVertex: the valid node with the smallest predicted distance from o_t.

    dists_from_obs: [M] predicted steps from the observation to each node.
    Returns (index int32, distance float32); (-1, inf) on an empty graph.
    """
    d = jnp.where(g.valid, dists_from_obs.astype(jnp.float32), INF)
    idx = jnp.argmin(d)
    any_valid = jnp.any(g.valid)
    return jnp.where(any_valid, idx, -1).astype(jnp.int32), jnp.where(any_valid, d[idx], INF)


def least_explored_neighbor(g: GraphState, v, delta2, include_self: bool = False):
    """LeastExploredNeighbor: among nodes v' != v with E(v, v') < delta2, the smallest count.

    Ties go to the nearest (smallest E(v, v')), then to the lowest slot. With no such neighbour
    the result is v itself (the robot is then at its own frontier). v = -1 (empty graph) -> -1.
    include_self (static): the paper's literal V_n = {v' : E(v, v') < delta2}, which holds v
    (E(v, v) = 0): v wins when no neighbour has a lower count, so a fresh node is its own
    frontier. False (ExploreConfig.frontier_includes_current's default, what the simulated
    results were measured with) sends a robot at a fresh node back to its least-visited
    neighbour: the simulated agent adds every cycle's endpoint as a fresh node (count 1) and
    is associated with it next cycle, so with v included it would always explore from where it
    is and never go to a frontier. The robot runtime (robot.Navigator) adds only frames
    delta1 or more from every node and counts revisits, so a fresh node there is new ground: it
    includes v by default (export hparam frontier_includes_current, TopoMap's include_self).
    """
    row = g.dist[jnp.maximum(v, 0)]
    is_nb = g.valid & (row < delta2)
    if not include_self:
        is_nb = is_nb & (jnp.arange(g.capacity) != v)
    big = jnp.iinfo(jnp.int32).max
    min_count = jnp.min(jnp.where(is_nb, g.counts, big))
    tied = is_nb & (g.counts == min_count)
    best = jnp.argmin(jnp.where(tied, row, INF))
    return jnp.where(jnp.any(is_nb) & (v >= 0), best, v).astype(jnp.int32)


def increment_count(g: GraphState, v):
    """v.count += 1 for a valid v; a no-op for v = -1 or an invalid slot."""
    ok = (v >= 0) & g.valid[jnp.maximum(v, 0)]
    return g.replace(counts=g.counts.at[jnp.maximum(v, 0)].add(ok.astype(jnp.int32)))


def dijkstra(g: GraphState, src):
    """Single-source shortest paths over the dense edge matrix.

    Dense Dijkstra: M sequential iterations (lax.fori_loop), each an O(M) argmin plus an O(M)
    relaxation, so O(M^2) work per call (M = 256: 65k ops), against O(M^3) for Floyd-Warshall.
    Returns (dist [M] float32, pred [M] int32 (-1 = none), hops [M] int32 edges from src).
    """
    m = g.capacity
    src = jnp.asarray(src, jnp.int32)
    ok = (src >= 0) & g.valid[jnp.maximum(src, 0)]
    dist0 = jnp.full((m,), INF).at[jnp.maximum(src, 0)].set(jnp.where(ok, 0.0, INF))
    init = (dist0, jnp.full((m,), -1, jnp.int32), jnp.zeros((m,), jnp.int32), jnp.zeros(m, bool))

    def body(_, carry):
        dist, pred, hops, done = carry
        u = jnp.argmin(jnp.where(done, INF, dist))
        live = ~done[u] & jnp.isfinite(dist[u])
        cand = dist[u] + g.dist[u]
        better = live & (cand < dist) & ~done
        dist = jnp.where(better, cand, dist)
        pred = jnp.where(better, u, pred)
        hops = jnp.where(better, hops[u] + 1, hops)
        return dist, pred, hops, done.at[u].set(True)

    dist, pred, hops, _ = jax.lax.fori_loop(0, m, body, init)
    return dist, pred, hops


def shortest_path(g: GraphState, src, dst, max_len: int):
    """ShortestPath from src to dst over predicted-distance edges.

    Returns (path int32 [max_len]: node indices src..dst padded with -1, length int32: the number
    of nodes on the full path (may exceed max_len, in which case path holds its first max_len
    nodes; check length > max_len), reachable bool). Unreachable -> path all -1, length 0.
    Cost: one `dijkstra` plus an M-step walk back along predecessors.
    """
    dist, pred, hops = dijkstra(g, src)
    dst = jnp.asarray(dst, jnp.int32)
    reachable = (dst >= 0) & jnp.isfinite(dist[jnp.maximum(dst, 0)])
    length = jnp.where(reachable, hops[jnp.maximum(dst, 0)] + 1, 0)

    def walk(_, carry):
        path, cur = carry
        write = (cur >= 0) & reachable
        pos = jnp.where(write, hops[jnp.maximum(cur, 0)], max_len)  # max_len -> dropped
        path = path.at[pos].set(cur, mode="drop")
        nxt = jnp.where(cur == src, -1, pred[jnp.maximum(cur, 0)])
        return path, jnp.where(write, nxt, -1)

    path0 = jnp.full((max_len,), -1, jnp.int32)
    path, _ = jax.lax.fori_loop(0, g.capacity, walk, (path0, dst))
    return path, length.astype(jnp.int32), reachable


# ---------------------------------------------------------------------------------------------
# Host-side helpers (not jitted): invariants and .npz persistence.

_FIELDS = (
    "node_obs", "node_pose", "counts", "valid", "dist", "driven", "num_nodes", "overflow"
)  # fmt: skip
_DTYPES = {
    "node_obs": np.uint8,
    "node_pose": np.float32,
    "counts": np.int32,
    "valid": np.bool_,
    "dist": np.float32,
    "driven": np.bool_,
    "num_nodes": np.int32,
    "overflow": np.bool_,
}


def check_graph(g: GraphState) -> list[str]:
    """Invariant violations of ONE (unbatched) graph as readable strings; [] when sound."""
    a = {f: np.asarray(getattr(g, f)) for f in _FIELDS}
    valid, dist = a["valid"], a["dist"]
    problems = []
    if int(a["num_nodes"]) != int(valid.sum()):
        problems.append(f"num_nodes {int(a['num_nodes'])} != valid.sum() {int(valid.sum())}")
    if np.any(a["counts"][~valid] != 0):
        problems.append("non-zero counts on invalid slots")
    if np.any(a["counts"][valid] < 1):
        problems.append("a valid node has count < 1")
    if np.any(np.isfinite(dist[~valid, :])) or np.any(np.isfinite(dist[:, ~valid])):
        problems.append("edges to or from invalid slots")
    if np.any(np.diag(dist)[valid] != 0):
        problems.append("non-zero diagonal on a valid node")
    if np.any(dist[np.isfinite(dist)] < 0):
        problems.append("negative edge weight")
    if np.any(a["driven"] & ~np.isfinite(dist)):
        problems.append("a driven edge without a weight")
    return problems


def save_graph(path: str | Path, g: GraphState) -> None:
    """Writes one graph (or a batch with a leading axis) as .npz plus a JSON header; no pickle."""
    arrays = {f: np.asarray(getattr(g, f)) for f in _FIELDS}
    header = {
        "format": "recon_jax.graph",
        "version": GRAPH_FORMAT_VERSION,
        "shapes": {f: list(v.shape) for f, v in arrays.items()},
        "dtypes": {f: str(v.dtype) for f, v in arrays.items()},
    }
    with open(path, "wb") as fh:  # file handle: np.savez would otherwise append ".npz"
        np.savez(fh, header=np.array(json.dumps(header)), **arrays)


def load_graph(path: str | Path) -> GraphState:
    """Reads a file written by `save_graph`; a bad file raises a one-line UserError."""
    path = Path(path)
    try:
        z = np.load(path, allow_pickle=False)
        if not isinstance(z, np.lib.npyio.NpzFile):
            raise UserError(f"{path}: not a recon_jax graph .npz (a single .npy array)")
        with z:
            data = {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise UserError(f"{path}: graph file not found") from None
    # BadZipFile (not an OSError): a truncated archive or, from z[k], a member whose CRC fails;
    # zlib.error: a corrupt compressed member
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error) as e:
        raise UserError(
            f"{path}: not a readable recon_jax graph .npz ({type(e).__name__}: {e})"
        ) from None
    try:
        header = json.loads(str(data.pop("header")))
    except (KeyError, json.JSONDecodeError):
        raise UserError(f"{path}: missing or unreadable graph header") from None
    if not isinstance(header, dict) or not isinstance(header.get("shapes"), dict):
        raise UserError(f"{path}: graph header is not an object with array shapes")
    if header.get("format") != "recon_jax.graph" or header.get("version") != GRAPH_FORMAT_VERSION:
        raise UserError(
            f"{path}: unsupported graph format {header.get('format')!r} "
            f"version {header.get('version')!r}"
        )
    if "driven" not in data and "dist" in data:  # written before driven edges were recorded
        data["driven"] = np.zeros(data["dist"].shape, bool)
        header["shapes"]["driven"] = list(data["dist"].shape)
    missing = sorted(set(_FIELDS) - set(data))
    if missing:
        raise UserError(f"{path}: graph file lacks arrays {missing}")
    for f in _FIELDS:
        if list(data[f].shape) != header["shapes"].get(f) or data[f].dtype != _DTYPES[f]:
            raise UserError(
                f"{path}: array {f!r} has shape {list(data[f].shape)} dtype "
                f"{data[f].dtype}, header/format says {header['shapes'].get(f)} "
                f"{np.dtype(_DTYPES[f])}"
            )
    lead = data["valid"].shape[:-1]
    m = data["valid"].shape[-1]
    want = {
        "node_obs": (*lead, m),
        "node_pose": (*lead, m, 3),
        "counts": (*lead, m),
        "dist": (*lead, m, m),
        "driven": (*lead, m, m),
        "num_nodes": lead,
        "overflow": lead,
    }
    for f, shp in want.items():
        if data[f].shape[: len(shp)] != shp or (f != "node_obs" and data[f].shape != shp):
            raise UserError(
                f"{path}: array {f!r} shape {data[f].shape} inconsistent with capacity {m}"
            )
    graph = GraphState(**{f: jnp.asarray(data[f]) for f in _FIELDS})
    # every graph's invariants (counts, edges to empty slots, num_nodes, weights): a batched
    # file was loaded unchecked, and `recon navigate` takes a batch of one
    for index in np.ndindex(*lead):
        problems = check_graph(jax.tree.map(lambda x, i=index: x[i], graph))
        if problems:
            where = f" (graph {list(index)})" if lead else ""
            raise UserError(f"{path}: inconsistent graph{where}: {problems[0]}")
    return graph
