"""The robot's topological map in numpy: fixed capacity, dense predicted-distance edges.

Nodes are camera frames at the export resolution with a visitation count (Alg. 1's frontier
signal). dist[i, j] is the model's predicted number of steps from node i's frame to node j's
(directed; inf = not predicted). Planning and neighbourhoods only use edges shorter than a radius
(delta2 by default): long predictions are out of the training distribution and unreliable.
A full map refuses new nodes and raises its `overflow` flag instead of dropping data silently.

Saved as <dir>/topomap.npz (plain arrays, loaded with allow_pickle=False) + <dir>/topomap.json.
"""

from __future__ import annotations

import json
import zipfile
import zlib
from pathlib import Path

import numpy as np

FORMAT = "recon_jax-topomap"
FORMAT_VERSION = 1
ARRAYS = ("images", "counts", "mask", "dist")


class TopoMap:
    """Fixed-capacity topological map.

    images: uint8 [capacity, H, W, 3]; counts: int32 [capacity]; mask: bool [capacity] (valid
    nodes, always a prefix: nodes are never removed); dist: float32 [capacity, capacity].
    """

    def __init__(self, capacity: int, image_shape: tuple[int, int, int]):
        if capacity < 1:
            raise ValueError(f"TopoMap: capacity must be >= 1, got {capacity}")
        self.capacity = int(capacity)
        self.image_shape = tuple(int(v) for v in image_shape)
        self.images = np.zeros((self.capacity, *self.image_shape), np.uint8)
        self.counts = np.zeros(self.capacity, np.int32)
        self.mask = np.zeros(self.capacity, bool)
        self.dist = np.full((self.capacity, self.capacity), np.inf, np.float32)
        self.overflow = False

    @property
    def size(self) -> int:
        return int(self.mask.sum())

    def add_node(self, image: np.ndarray, count: int = 1) -> int:
        """Stores a frame as a new node; returns its index, or -1 (and sets overflow) when full."""
        if image.shape != self.image_shape or image.dtype != np.uint8:
            raise ValueError(
                f"TopoMap: node image must be uint8 {list(self.image_shape)}, got "
                f"{image.dtype} {list(image.shape)}"
            )
        i = self.size
        if i >= self.capacity:
            self.overflow = True
            return -1
        self.images[i] = image
        self.counts[i] = count
        self.mask[i] = True
        self.dist[i, i] = 0.0
        return i

    def set_edges(self, i: int, targets: np.ndarray, distances: np.ndarray, *, incoming=False):
        """dist[i, targets] = distances (or dist[targets, i] when incoming); clipped at 0."""
        d = np.maximum(np.asarray(distances, np.float32), 0.0)
        if incoming:
            self.dist[targets, i] = d
        else:
            self.dist[i, targets] = d
        self.dist[i, i] = 0.0

    def neighbors(self, v: int, radius: float) -> np.ndarray:
        """Valid nodes j with dist[v, j] < radius (v itself included): int indices."""
        return np.flatnonzero(self.mask & (self.dist[v] < radius))

    def least_explored_neighbor(self, v: int, radius: float, include_self: bool = True) -> int:
        """LeastExploredNeighbor, as graph.least_explored_neighbor: the node within radius of v
        with the lowest count; ties go to the nearest, then the lowest index. include_self
        (default, the paper's V_n): v is a candidate (a fresh node, count 1 at distance 0, is its
        own frontier); False: v only when it has no neighbour (the simulator's default)."""
        nb = self.neighbors(v, radius)
        if not include_self:
            nb = nb[nb != v]
            if len(nb) == 0:
                return int(v)
        order = np.lexsort((nb, self.dist[v, nb], self.counts[nb]))
        return int(nb[order[0]])

    def weights(self, max_edge: float = np.inf) -> np.ndarray:
        """Edge weights for planning: [capacity, capacity], inf where absent/too long/invalid."""
        valid = self.mask[:, None] & self.mask[None, :]
        return np.where(valid & (self.dist < max_edge), self.dist, np.inf)

    def shortest_path(self, src: int, dst: int, max_edge: float = np.inf) -> list[int] | None:
        """Dijkstra over edges shorter than max_edge (dense O(N^2) numpy). None if unreachable."""
        w = self.weights(max_edge)
        n = self.capacity
        best = np.full(n, np.inf)
        prev = np.full(n, -1, np.int64)
        done = ~self.mask.copy()
        best[src] = 0.0
        while True:
            u = int(np.argmin(np.where(done, np.inf, best)))
            if done[u] or not np.isfinite(best[u]):
                return None
            if u == dst:
                break
            done[u] = True
            alt = best[u] + w[u]
            better = (alt < best) & ~done
            best[better] = alt[better]
            prev[better] = u
        path = [dst]
        while path[-1] != src:
            path.append(int(prev[path[-1]]))
        return path[::-1]

    def path_length(self, path: list[int]) -> float:
        return float(sum(self.dist[a, b] for a, b in zip(path[:-1], path[1:], strict=False)))

    def save(self, directory: str | Path) -> None:
        """topomap.npz (the arrays and, since session 40, the header as a JSON string) replaced
        in one rename, so a crash leaves the old map or the new one, never half of each (the
        two files were written one after the other in place); topomap.json is the same header
        for people to read."""
        import os

        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        info = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "capacity": self.capacity,
            "image_shape": list(self.image_shape),
            "size": self.size,
            "overflow": self.overflow,
        }
        tmp = directory / f".topomap.npz.tmp{os.getpid()}"
        with tmp.open("wb") as f:  # a file object: np.savez adds no suffix
            np.savez(f, info=np.array(json.dumps(info)), **{k: getattr(self, k) for k in ARRAYS})
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, directory / "topomap.npz")
        tmp_json = directory / f".topomap.json.tmp{os.getpid()}"
        tmp_json.write_text(json.dumps(info, indent=2) + "\n")
        os.replace(tmp_json, directory / "topomap.json")

    @classmethod
    def load(cls, directory: str | Path) -> TopoMap:
        directory = Path(directory)
        jpath, npath = directory / "topomap.json", directory / "topomap.npz"
        try:
            with np.load(npath, allow_pickle=False) as data:
                arrays = {k: data[k] for k in ARRAYS}
                # the header inside the archive (one rename saved both); older maps: the json
                hpath = npath if "info" in data else jpath
                info = json.loads(str(data["info"]) if "info" in data else jpath.read_text())
        except FileNotFoundError as e:
            raise FileNotFoundError(f"{e.filename}: topological map file not found") from None
        except (zipfile.BadZipFile, zlib.error, EOFError) as e:  # BadZipFile is no OSError
            # a truncated archive (np.load) or a member whose CRC fails (data[k])
            raise ValueError(
                f"{npath}: unreadable topological map ({type(e).__name__}: {e})"
            ) from None
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise ValueError(f"{directory}: unreadable topological map ({e})") from None
        if not isinstance(info, dict):
            raise ValueError(f"{hpath}: a JSON {type(info).__name__}, not a topological map header")
        if info.get("format") != FORMAT or info.get("format_version") != FORMAT_VERSION:
            raise ValueError(f"{hpath}: not a {FORMAT} v{FORMAT_VERSION} file")
        shape = info.get("image_shape")
        checks = {
            "capacity": _is_int(info.get("capacity")) and info["capacity"] >= 1,
            "size": _is_int(info.get("size")),
            "overflow": isinstance(info.get("overflow"), bool),
            "image_shape": isinstance(shape, list) and len(shape) == 3
            and all(_is_int(v) and v >= 1 for v in shape),
        }  # fmt: skip
        bad = [k for k, ok in checks.items() if not ok]
        if bad:
            raise ValueError(f"{hpath}: header field(s) {', '.join(bad)} missing or invalid")
        m = cls(info["capacity"], tuple(info["image_shape"]))
        for k in ARRAYS:
            want = getattr(m, k)
            if arrays[k].shape != want.shape or arrays[k].dtype != want.dtype:
                got = f"{arrays[k].dtype} {list(arrays[k].shape)}"
                raise ValueError(
                    f"{npath}: array {k!r} is {got}, expected {want.dtype} {list(want.shape)}"
                )
            setattr(m, k, arrays[k].copy())
        m.overflow = bool(info["overflow"])
        if int(m.mask.sum()) != info["size"] or not m.mask[: info["size"]].all():
            raise ValueError(f"{npath}: node mask does not match size {info['size']}")
        return m


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)
