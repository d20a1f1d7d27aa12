"""The fixed pool of primitive slots a world's obstacles live in, and the Builder that fills it.

Every world has the same number of box / cylinder / sphere slots (`PoolSpec`), so the scenes of
a batch share one MJCF model and differ only in per-slot arrays (active, pose, size, colour,
material). `Builder` places primitives and composite objects (trees, cars, landmarks, ...) into
free slots; an object that does not fit is counted in `Builder.overflow`, never dropped
silently. The family layouts that drive a Builder are in families.py.
"""

from __future__ import annotations

import dataclasses

import numpy as np

BOX, CYL, SPH = 0, 1, 2
PRIM_NAMES = ("box", "cylinder", "sphere")

# Obstacle kinds (for maps, occupancy and plots). Index = kind id stored per slot.
KINDS = (
    "tree",
    "canopy",
    "rock",
    "building",
    "wall",
    "fence",
    "car",
    "dumpster",
    "bin",
    "bench",
    "cone",
    "pole",
    "hay_bale",
    "crate",
    "table",
    "truck",
    "landmark",
    "skyline",
)
KIND = {k: i for i, k in enumerate(KINDS)}

# Material ids used by obstacle slots and the floor (see mjcf.py; order matters).
MAT_PLAIN, MAT_CHECKER, MAT_NOISE, MAT_LINES = 0, 1, 2, 3


@dataclasses.dataclass(frozen=True)
class PoolSpec:
    """Fixed pool of obstacle slots per world: boxes first, then cylinders, then spheres.

    The last `reserved_*` slots of each primitive are never used by the layouts: they hold the
    unseen obstacles that `conditions.apply_condition` adds to an existing world. After all
    `n_box` boxes come `n_skyline` more that only `skyline` fills (the map's boundary walls).
    """

    n_box: int = 72
    n_cyl: int = 48
    n_sph: int = 40
    reserved_box: int = 4
    reserved_cyl: int = 6
    n_skyline: int = 24

    @property
    def n_slots(self) -> int:
        return self.n_box + self.n_skyline + self.n_cyl + self.n_sph

    @property
    def slot_type(self) -> np.ndarray:
        """int8 [S]: primitive of each slot (BOX, CYL, SPH)."""
        boxes = self.n_box + self.n_skyline
        return np.array([BOX] * boxes + [CYL] * self.n_cyl + [SPH] * self.n_sph, np.int8)

    def skyline_slots(self) -> range:
        return range(self.n_box, self.n_box + self.n_skyline)

    def slots(self, prim: int, reserved: bool = False) -> range:
        """Slot indices of one primitive: the layout part, or the reserved tail."""
        boxes = self.n_box + self.n_skyline
        start = {BOX: 0, CYL: boxes, SPH: boxes + self.n_cyl}[prim]
        n = {BOX: self.n_box, CYL: self.n_cyl, SPH: self.n_sph}[prim]
        res = {BOX: self.reserved_box, CYL: self.reserved_cyl, SPH: 0}[prim]
        return range(start + n - res, start + n) if reserved else range(start, start + n - res)


def yaw_quat(yaw: float, lying: bool = False) -> np.ndarray:
    """(w, x, y, z) for a rotation about z by yaw; lying=True first turns a cylinder's axis
    from z onto the body x axis (90 degrees about y), so it rolls along its yaw direction."""
    qz = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
    if not lying:
        return qz
    qy = np.array([np.cos(np.pi / 4), 0.0, np.sin(np.pi / 4), 0.0])
    w1, x1, y1, z1 = qz
    w2, x2, y2, z2 = qy
    return np.array(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]
    )


class Builder:
    """Fills one world's slot arrays. Positions are world metres, origin at the map centre."""

    def __init__(self, pool: PoolSpec, rng: np.random.Generator, size_m: float):
        s = pool.n_slots
        self.pool, self.rng, self.size_m = pool, rng, size_m
        self.active = np.zeros(s, bool)
        self.kind = np.full(s, -1, np.int8)
        self.pos = np.zeros((s, 3), np.float32)
        self.quat = np.tile(np.array([1, 0, 0, 0], np.float32), (s, 1))
        self.yaw = np.zeros(s, np.float32)
        self.lying = np.zeros(s, bool)
        self.size = np.full((s, 3), 0.01, np.float32)
        self.rgba = np.tile(np.array([0.5, 0.5, 0.5, 1], np.float32), (s, 1))
        self.mat = np.zeros(s, np.int8)
        self.overflow = 0
        self._free = {p: list(pool.slots(p)) for p in (BOX, CYL, SPH)}

    def _take(self, prim: int) -> int | None:
        if not self._free[prim]:
            self.overflow += 1
            return None
        return self._free[prim].pop(0)

    def _set(self, i, kind, pos, size, yaw, rgba, mat=MAT_PLAIN, lying=False):
        self.active[i], self.kind[i] = True, KIND[kind]
        self.pos[i], self.size[i], self.yaw[i], self.lying[i] = pos, size, yaw, lying
        self.quat[i] = yaw_quat(yaw, lying)
        self.rgba[i] = (*np.clip(rgba[:3], 0, 1), 1.0)
        self.mat[i] = mat

    def release(self, slots) -> None:
        """Undo placements: deactivate slots and return them to the free lists."""
        for i in slots:
            self.active[i], self.kind[i] = False, -1
            self._free[int(self.pool.slot_type[i])].insert(0, int(i))

    def free_count(self, prim: int) -> int:
        return len(self._free[prim])

    def jitter(self, rgba, amount=0.06) -> np.ndarray:
        return np.clip(np.asarray(rgba[:3]) + self.rng.normal(0, amount, 3), 0, 1)

    # -- primitives -------------------------------------------------------------------------
    def box(self, kind, x, y, hx, hy, hz, yaw, rgba, z0=0.0, mat=MAT_PLAIN) -> bool:
        i = self._take(BOX)
        if i is not None:
            self._set(i, kind, (x, y, z0 + hz), (hx, hy, hz), yaw, rgba, mat)
        return i is not None

    def cyl(self, kind, x, y, r, hh, rgba, z0=0.0, yaw=0.0, lying=False) -> bool:
        i = self._take(CYL)
        if i is not None:
            z = z0 + (r if lying else hh)
            self._set(i, kind, (x, y, z), (r, hh, 0.0), yaw, rgba, lying=lying)
        return i is not None

    def sph(self, kind, x, y, z, r, rgba) -> bool:
        i = self._take(SPH)
        if i is not None:
            self._set(i, kind, (x, y, z), (r, 0.0, 0.0), 0.0, rgba)
        return i is not None

    # -- composite objects ------------------------------------------------------------------
    def tree(self, x, y, scale=1.0, leaf=(0.16, 0.42, 0.14)):
        r = self.rng.uniform(0.15, 0.3) * scale
        h = self.rng.uniform(2.0, 3.5) * scale
        self.cyl("tree", x, y, r, h / 2, self.jitter((0.36, 0.24, 0.14)))
        self.sph(
            "canopy", x, y, h + 0.6 * scale, self.rng.uniform(1.2, 2.0) * scale, self.jitter(leaf)
        )

    def car(self, x, y, yaw, rgba=None):
        rgba = self.jitter(rgba if rgba is not None else self.rng.uniform(0.1, 0.9, 3), 0.03)
        c, s = np.cos(yaw), np.sin(yaw)
        self.box("car", x, y, 2.2, 0.9, 0.4, yaw, rgba, z0=0.15)
        self.box("car", x - 0.3 * c, y - 0.3 * s, 1.2, 0.8, 0.3, yaw, rgba * 0.7, z0=0.95)

    def building(self, x, y, hx, hy, h, yaw, rgba):
        self.box("building", x, y, hx, hy, h / 2, yaw, self.jitter(rgba, 0.04))

    def line(self, kind, x0, y0, x1, y1, half_w, h, rgba):
        """A straight wall or fence between two points (one thin box)."""
        length = np.hypot(x1 - x0, y1 - y0)
        yaw = np.arctan2(y1 - y0, x1 - x0)
        self.box(kind, (x0 + x1) / 2, (y0 + y1) / 2, length / 2, half_w, h / 2, yaw, rgba)

    def cone(self, x, y):
        self.cyl("cone", x, y, 0.18, 0.35, (1.0, 0.45, 0.05))

    def bin(self, x, y, rgba=(0.15, 0.35, 0.2)):
        self.cyl("bin", x, y, 0.3, 0.5, self.jitter(rgba))

    def dumpster(self, x, y, yaw):
        self.box("dumpster", x, y, 1.0, 0.7, 0.65, yaw, self.jitter((0.1, 0.3, 0.55)))

    def bench(self, x, y, yaw):
        self.box("bench", x, y, 0.9, 0.25, 0.25, yaw, self.jitter((0.45, 0.3, 0.18)))

    def rock(self, x, y, scale=1.0):
        r = self.rng.uniform(0.4, 1.0) * scale
        self.sph("rock", x, y, r * 0.4, r, self.jitter((0.45, 0.43, 0.4)))

    def pole(self, x, y, h=4.0):
        self.cyl("pole", x, y, 0.1, h / 2, (0.55, 0.55, 0.6))

    def landmark(self, x, y, rgba):
        """A unique, brightly coloured checkerboard pillar with a ball on top: the paper's
        goals are recognisable objects (e.g. a checkerboard); these make goal photos distinct."""
        yaw = self.rng.uniform(0, np.pi)
        self.box("landmark", x, y, 0.5, 0.5, 1.0, yaw, rgba, mat=MAT_CHECKER)
        self.sph("landmark", x, y, 2.5, 0.5, 1.0 - np.asarray(rgba[:3]) * 0.8)

    def uniform_xy(self, margin=2.0) -> tuple[float, float]:
        h = self.size_m / 2 - margin
        return float(self.rng.uniform(-h, h)), float(self.rng.uniform(-h, h))
