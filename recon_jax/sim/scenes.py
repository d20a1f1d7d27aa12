"""Procedural open-world scenes: a batch of worlds over one fixed pool of obstacle slots.

`generate_worlds` is deterministic by (family, split, seed, world index): every world draws from
its own `np.random.SeedSequence([seed, split, family, index])`, so the train and held-out seed
spaces never overlap and adding worlds to a batch never changes the earlier ones.

Splits (documented in the README of the sim): split="train" uses the families in
`TRAIN_FAMILIES`; split="heldout" uses held-out seeds of every family, including the two
families reserved for it (`HELDOUT_FAMILIES`: cafeteria, fire_station), as the paper evaluates
in unseen environments.

Ground truth (occupancy, start, goal) is for planners and metrics only, never an observation.
"""

from __future__ import annotations

import numpy as np
from flax import struct
from scipy import ndimage

from recon_jax.errors import UserError
from recon_jax.sim.families import FAMILY_SPECS, skyline
from recon_jax.sim.slots import BOX, CYL, KIND, SPH, Builder, PoolSpec

FAMILIES = tuple(f.name for f in FAMILY_SPECS)
TRAIN_FAMILIES = tuple(f.name for f in FAMILY_SPECS if not f.heldout_only)
HELDOUT_FAMILIES = tuple(f.name for f in FAMILY_SPECS if f.heldout_only)
SPLITS = ("train", "heldout")

# The true map is conservative (free cells never touch an obstacle; some blocked ones could be
# driven): inflation by the circumscribed radius, not the 0.43 m width; boxes inflated with
# square corners (up to 0.48 m at a corner); and ROBOT_TOP above the chassis top (0.32 m), so a
# canopy 0.32-0.5 m up blocks. All make T* a little slower in narrow gaps, never faster.
ROBOT_RADIUS = 0.34  # half-diagonal of the 0.51 x 0.43 m Jackal-like chassis
ROBOT_TOP = 0.5  # obstacles whose bottom is below this height block the robot

# Lighting presets: directional sun (dir, diffuse), ambient, and a multiplier on the sky colour.
LIGHT_PRESETS = {
    "sunny": ((0.4, 0.3, -1.0), (0.75, 0.72, 0.65), (0.35, 0.35, 0.38), 1.0),
    "overcast": ((0.0, 0.0, -1.0), (0.3, 0.3, 0.32), (0.5, 0.5, 0.52), 0.75),
    "twilight": ((1.0, 0.2, -0.25), (0.55, 0.3, 0.15), (0.12, 0.1, 0.16), 0.35),
}


@struct.dataclass
class WorldBatch:
    """N worlds over one pool of S obstacle slots (numpy arrays; a pytree for jax.tree.map).

    family: tuple of N family names.     split: "train" | "heldout".   size_m: map side (m),
    the map spans [-size_m/2, size_m/2]^2.   pool: PoolSpec (slot s has primitive slot_type[s]).
    world_seed [N] int64: the seed of the generator that built the world.
    index [N] int: position of the world in its (family, split, seed) sequence.
    active [N,S] bool; kind [N,S] int8 (families.KINDS, -1 unused); pos [N,S,3] centre (m);
    quat [N,S,4] (w,x,y,z); yaw [N,S]; lying [N,S] bool (cylinder axis horizontal);
    size [N,S,3] MuJoCo geom size; rgba [N,S,4]; mat [N,S] int8 material id.
    ground_rgba [N,4], ground_mat [N], sky_rgba [N,4];
    light_dir [N,3], light_diffuse [N,3], light_ambient [N,3].
    start [N,3], goal [N,3]: (x, y, yaw) poses.   overflow [N]: objects that did not fit.
    """

    active: np.ndarray
    kind: np.ndarray
    pos: np.ndarray
    quat: np.ndarray
    yaw: np.ndarray
    lying: np.ndarray
    size: np.ndarray
    rgba: np.ndarray
    mat: np.ndarray
    ground_rgba: np.ndarray
    ground_mat: np.ndarray
    sky_rgba: np.ndarray
    light_dir: np.ndarray
    light_diffuse: np.ndarray
    light_ambient: np.ndarray
    start: np.ndarray
    goal: np.ndarray
    world_seed: np.ndarray
    index: np.ndarray
    overflow: np.ndarray
    family: tuple = struct.field(pytree_node=False, default=())
    split: str = struct.field(pytree_node=False, default="train")
    size_m: float = struct.field(pytree_node=False, default=100.0)
    pool: PoolSpec = struct.field(pytree_node=False, default=PoolSpec())

    @property
    def num_worlds(self) -> int:
        return int(self.active.shape[0])

    @property
    def slot_type(self) -> np.ndarray:
        return self.pool.slot_type

    def take(self, idx) -> WorldBatch:
        """The sub-batch of worlds `idx` (list/array of indices)."""
        idx = np.asarray(idx)
        new = {f: getattr(self, f)[idx] for f in _ARRAY_FIELDS}
        return self.replace(family=tuple(self.family[i] for i in idx), **new)


_ARRAY_FIELDS = tuple(
    f for f in WorldBatch.__dataclass_fields__ if f not in ("family", "split", "size_m", "pool")
)


def _footprint_masks(xs, ys, pos, size, yaw, lying, slot_type, active, inflate):
    """bool [G,G] union of the blocking footprints of one world's slots on cell centres xs, ys.

    Only slots whose bottom is below ROBOT_TOP block. Each slot is rasterised inside its own
    bounding window, so the cost is the obstacles' area, not slots x cells.
    """
    g = len(xs)
    res = xs[1] - xs[0]
    occ = np.zeros((g, g), bool)
    for s in np.nonzero(active)[0]:
        t, (x, y, z), sz = slot_type[s], pos[s], size[s]
        if t == BOX:
            bottom, hx, hy, rad = z - sz[2], sz[0], sz[1], None
        elif t == CYL and lying[s]:
            bottom, hx, hy, rad = z - sz[0], sz[1], sz[0], None
        elif t == CYL:
            bottom, rad = z - sz[1], sz[0]
        else:  # sphere: its widest cross-section inside the robot's height band
            dz = max(0.0, z - ROBOT_TOP) if z > ROBOT_TOP else max(0.0, -z)
            bottom, rad = z - sz[0], np.sqrt(max(sz[0] ** 2 - dz**2, 0.0))
        if bottom >= ROBOT_TOP or z + max(sz) <= 0.0 or (rad is not None and rad <= 0):
            continue
        reach = (rad if rad is not None else np.hypot(hx, hy)) + inflate
        i0, i1 = np.searchsorted(ys, [y - reach - res, y + reach + res])
        j0, j1 = np.searchsorted(xs, [x - reach - res, x + reach + res])
        if i0 >= g or j0 >= g or i1 <= 0 or j1 <= 0:
            continue
        dx = xs[None, j0:j1] - x
        dy = ys[i0:i1, None] - y
        if rad is not None:
            m = dx**2 + dy**2 <= (rad + inflate) ** 2
        else:
            c, sn = np.cos(yaw[s]), np.sin(yaw[s])
            u, v = c * dx + sn * dy, -sn * dx + c * dy
            m = (np.abs(u) <= hx + inflate) & (np.abs(v) <= hy + inflate)
        occ[i0:i1, j0:j1] |= m
    return occ


def _grid(size_m, resolution_m):
    g = int(np.ceil(size_m / resolution_m))
    origin = -size_m / 2
    centres = origin + (np.arange(g) + 0.5) * resolution_m
    return g, origin, centres


def occupancy_grid(worlds: WorldBatch, resolution_m: float = 0.25, inflate_m: float = ROBOT_RADIUS):
    """Ground-truth occupancy for planners and metrics: (occ bool [N,G,G], origin_xy, resolution).

    occ[n, i, j] is True where a robot centred on cell (row i = y, column j = x) would touch an
    obstacle (footprints inflated by inflate_m). Cell (i, j) has centre
    origin_xy + ((j + 0.5) * resolution, (i + 0.5) * resolution). The map border is not marked.
    """
    g, origin, c = _grid(worlds.size_m, resolution_m)
    occ = np.stack(
        [
            _footprint_masks(
                c,
                c,
                worlds.pos[n],
                worlds.size[n],
                worlds.yaw[n],
                worlds.lying[n],
                worlds.slot_type,
                worlds.active[n],
                inflate_m,
            )
            for n in range(worlds.num_worlds)
        ]
    )
    return occ, np.array([origin, origin], np.float32), float(resolution_m)


def _hue_rgb(h: float) -> np.ndarray:
    """A saturated colour of hue h in [0, 1)."""
    k = (np.array([5.0, 3.0, 1.0]) + h * 6.0) % 6.0
    return 1.0 - np.clip(np.minimum(k, 4.0 - k), 0.0, 1.0)


def _pick_start_goal(b: Builder, rng, size_m, goal_distance_m, res=0.5):
    """Start and goal poses in free space, connected by a 4-connected path of free cells
    (connected-component labelling = grid BFS) on the robot-inflated occupancy."""
    g, origin, c = _grid(size_m, res)
    occ = _footprint_masks(
        c, c, b.pos, b.size, b.yaw, b.lying, b.pool.slot_type, b.active, ROBOT_RADIUS
    )
    clear = ndimage.distance_transform_edt(~occ) * res  # distance to the nearest blocked cell
    labels, _ = ndimage.label(~occ)
    margin = int(np.ceil(4.0 / res))
    inner = np.zeros_like(occ)
    inner[margin:-margin, margin:-margin] = True
    cand = np.argwhere(inner & (clear >= 1.0))
    if len(cand) == 0:
        raise UserError("scene generation: no free start cell (layout too dense for size_m)")

    def cell(p):
        return int((p[1] - origin) // res), int((p[0] - origin) // res)

    for _ in range(50):
        si, sj = cand[rng.integers(len(cand))]
        start = np.array([c[sj], c[si], rng.uniform(-np.pi, np.pi)])
        d = goal_distance_m if goal_distance_m is not None else rng.uniform(10.0, 0.4 * size_m)
        for ang in rng.uniform(-np.pi, np.pi, 48):
            gx, gy = start[0] + d * np.cos(ang), start[1] + d * np.sin(ang)
            gi, gj = cell((gx, gy))
            if not (margin <= gi < g - margin and margin <= gj < g - margin):
                continue
            if clear[gi, gj] >= 1.0 and labels[gi, gj] == labels[si, sj]:
                return start, np.array([gx, gy, rng.uniform(-np.pi, np.pi)]), (occ, labels, c)
    raise UserError(
        f"scene generation: no reachable goal at {goal_distance_m} m (try a smaller distance)"
    )


def _cell(p, size_m, res=0.5):
    """(row, column) of point p on the 0.5 m generation grid."""
    return int((p[1] + size_m / 2) // res), int((p[0] + size_m / 2) // res)


def _build_world(spec, pool, rng, size_m, goal_distance_m):
    b = Builder(pool, rng, size_m)
    spec.layout(b)
    start, goal, (occ, labels, c) = _pick_start_goal(b, rng, size_m, goal_distance_m)
    # Landmarks: one in front of the goal (so the goal photo shows it), a few elsewhere. Each
    # is kept only if start and goal stay connected (a grid BFS on the updated map).
    hues = rng.permutation(12)[:4] / 12.0 + rng.uniform(0, 1 / 12)
    spots = [goal[:2] + 4.0 * np.array([np.cos(goal[2]), np.sin(goal[2])])]
    spots += [np.array(b.uniform_xy(6)) for _ in range(3)]
    for hue, (x, y) in zip(hues, spots, strict=True):
        if min(np.hypot(x - start[0], y - start[1]), np.hypot(x - goal[0], y - goal[1])) < 2.5:
            continue
        before = b.active.copy()
        b.landmark(x, y, _hue_rgb(hue))
        occ2 = _footprint_masks(
            c, c, b.pos, b.size, b.yaw, b.lying, pool.slot_type, b.active, ROBOT_RADIUS
        )
        lab, _ = ndimage.label(~occ2)
        (si, sj), (gi, gj) = (_cell(p, size_m) for p in (start, goal))
        if lab[si, sj] == 0 or lab[si, sj] != lab[gi, gj]:
            b.release(np.nonzero(b.active & ~before)[0])
    return b, start, goal


def generate_worlds(
    num_worlds: int,
    *,
    family: str | None = None,
    split: str = "train",
    seed: int = 0,
    size_m: float = 100.0,
    goal_distance_m: float | tuple[float, ...] | None = None,
    pool: PoolSpec = PoolSpec(),
) -> WorldBatch:
    """Build N worlds. family=None cycles through the split's families (world i gets family
    i % len); goal_distance_m=None draws the start-goal distance from U(10, 0.4 * size_m), a
    tuple cycles like the families (world i gets goal_distance_m[i % len]): one batch, and so
    one compiled program, can hold every goal distance of a table."""
    if split not in SPLITS:
        raise UserError(f"--split: unknown split {split!r} (choose from {', '.join(SPLITS)})")
    names = TRAIN_FAMILIES if split == "train" else FAMILIES
    if family is not None:
        if family not in FAMILIES:
            raise UserError(
                f"--family: unknown family {family!r} (choose from {', '.join(FAMILIES)})"
            )
        if family not in names:
            raise UserError(f"--family: {family!r} is reserved for split 'heldout'")
        names = (family,)
    if num_worlds < 1:
        raise UserError(f"--worlds: need at least 1 world, got {num_worlds}")
    if size_m < 30.0:
        raise UserError(f"size_m: maps smaller than 30 m are not supported, got {size_m}")
    specs = {f.name: f for f in FAMILY_SPECS}
    cycled = isinstance(goal_distance_m, tuple | list)
    if cycled and not goal_distance_m:
        raise UserError("goal_distance_m: an empty tuple of goal distances")
    out, fams, seeds = [], [], []
    for i in range(num_worlds):
        name = names[i % len(names)]
        ss = np.random.SeedSequence([seed, SPLITS.index(split), FAMILIES.index(name), i])
        rng = np.random.default_rng(ss)
        spec = specs[name]
        d = goal_distance_m[i % len(goal_distance_m)] if cycled else goal_distance_m
        b, start, goal = _build_world(spec, pool, rng, size_m, d)
        skyline(b, np.random.default_rng(ss.spawn(1)[0]))
        light = LIGHT_PRESETS["sunny"]
        ldir = np.asarray(light[0]) + rng.normal(0, 0.15, 3) * np.array([1, 1, 0])
        out.append((b, start, goal, spec, ldir, light, rng))
        fams.append(name)
        seeds.append(int(ss.generate_state(1, np.uint32)[0]))
    stack = lambda f: np.stack([f(o) for o in out])  # noqa: E731
    return WorldBatch(
        active=stack(lambda o: o[0].active),
        kind=stack(lambda o: o[0].kind),
        pos=stack(lambda o: o[0].pos),
        quat=stack(lambda o: o[0].quat.astype(np.float32)),
        yaw=stack(lambda o: o[0].yaw),
        lying=stack(lambda o: o[0].lying),
        size=stack(lambda o: o[0].size),
        rgba=stack(lambda o: o[0].rgba),
        mat=stack(lambda o: o[0].mat),
        ground_rgba=stack(lambda o: np.r_[o[0].jitter(o[3].ground, 0.03), 1.0]).astype(np.float32),
        ground_mat=np.array([o[3].ground_mat for o in out], np.int8),
        sky_rgba=stack(lambda o: np.r_[o[3].sky, 1.0]).astype(np.float32),
        light_dir=stack(lambda o: o[4] / np.linalg.norm(o[4])).astype(np.float32),
        light_diffuse=stack(lambda o: np.asarray(o[5][1])).astype(np.float32),
        light_ambient=stack(lambda o: np.asarray(o[5][2])).astype(np.float32),
        start=stack(lambda o: o[1]).astype(np.float32),
        goal=stack(lambda o: o[2]).astype(np.float32),
        world_seed=np.array(seeds, np.int64),
        index=np.arange(num_worlds),
        overflow=np.array([o[0].overflow for o in out], np.int32),
        family=tuple(fams),
        split=split,
        size_m=float(size_m),
        pool=pool,
    )


def kind_mask(worlds: WorldBatch, kind: str) -> np.ndarray:
    """bool [N,S]: active slots of one obstacle kind."""
    return worlds.active & (worlds.kind == KIND[kind])


__all__ = [
    "BOX",
    "CYL",
    "FAMILIES",
    "HELDOUT_FAMILIES",
    "SPH",
    "TRAIN_FAMILIES",
    "WorldBatch",
    "generate_worlds",
    "kind_mask",
    "occupancy_grid",
]
