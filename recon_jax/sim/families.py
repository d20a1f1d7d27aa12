"""Procedural layouts of the scene families, composed from box / cylinder / sphere primitives.

Each family is modelled on one of the paper's environments (appendix "Environments": junkyard,
fire station, warehouse, cafeteria, parking lots, forest cabin, farmlands, residential; Sec. 5:
parking lots, suburban housing, sidewalks, cafeterias). A family fixes the look (ground colour
and texture, sky colour, light) and the obstacle kinds and layout statistics; a seeded numpy
Generator fills one world. Objects go into a fixed pool of primitive slots (`PoolSpec`); an
object that does not fit is counted in `Builder.overflow`, never dropped silently.
"""

from __future__ import annotations

import colorsys
import dataclasses
from collections.abc import Callable

import numpy as np

from recon_jax.sim.slots import (
    BOX,
    CYL,
    MAT_CHECKER,
    MAT_LINES,
    MAT_NOISE,
    MAT_PLAIN,
    Builder,
)


def skyline(b: Builder, rng: np.random.Generator, heights=(4.0, 14.0)) -> None:
    """Walls around the map, just outside it: `pool.n_skyline` segments, split evenly over the
    four sides, each with its own height and colour (hues spread around the compass, so a view
    tells its heading; every third segment checkered).

    Why: the layouts leave most views of grass and sky only (at 64x48 an obstacle 20 m away is
    a few pixels), so two frames of the same place facing other ways share nothing and the goal
    photo cannot be told from any other empty view; real outdoor scenes always show something
    on the horizon. The walls also end the open plane that rollouts used to drive off.
    Uses its own slots and its own generator, so the layout of the map is unchanged."""
    slots = list(b.pool.skyline_slots())
    if not slots:
        return
    per_side = -(-len(slots) // 4)
    half, thick = b.size_m / 2, 0.5
    seg = b.size_m / per_side
    hue0 = rng.uniform(0, 1)
    k = 0
    for side in range(4):  # counter-clockwise: south, east, north, west
        for j in range(per_side):
            if k == len(slots):
                return
            u = -half + (j + 0.5) * seg
            x, y, yaw = {
                0: (u, -half - thick, 0.0),
                1: (half + thick, u, np.pi / 2),
                2: (-u, half + thick, 0.0),
                3: (-half - thick, -u, np.pi / 2),
            }[side]
            h = rng.uniform(*heights)
            rgb = _hsv(
                (hue0 + k / len(slots)) % 1.0, rng.uniform(0.25, 0.6), rng.uniform(0.5, 0.95)
            )
            mat = MAT_CHECKER if k % 3 == 0 else MAT_PLAIN
            i = slots[k]
            b._set(i, "skyline", (x, y, h / 2), (seg / 2, thick, h / 2), yaw, rgb, mat)
            k += 1


def _hsv(h: float, s: float, v: float) -> np.ndarray:
    return np.array(colorsys.hsv_to_rgb(h, s, v))


# ---------------------------------------------------------------------------------------------
# Family layouts. Each takes a Builder and fills it; statistics are in metres for size_m=100 and
# scale with the map side through `k` (counts scale with area, capped by the pool).
# ---------------------------------------------------------------------------------------------


def _parking_lot(b: Builder):
    rng, half = b.rng, b.size_m / 2
    rows = np.arange(-half + 12, half - 10, rng.uniform(14, 18))
    for ry in rows:  # rows of parking spots, cars parked nose-in with random gaps
        for cx in np.arange(-half + 8, half - 8, 2.8):
            if rng.random() < 0.35 and b.free_count(BOX) > 12:
                b.car(cx, ry + rng.choice([-2.6, 2.6]), np.pi / 2 + rng.normal(0, 0.05))
        if rng.random() < 0.7:
            b.pole(rng.uniform(-half + 8, half - 8), ry)
    for _ in range(int(rng.integers(4, 9))):
        b.cone(*b.uniform_xy())
    b.building(0, half - 4, half * 0.6, 3, rng.uniform(6, 10), 0, (0.7, 0.68, 0.62))


def _suburban(b: Builder):
    rng, half = b.rng, b.size_m / 2
    for sy in (-1, 1):  # houses on both sides of a central street, fenced back yards
        for hx in np.arange(-half + 10, half - 8, rng.uniform(16, 20)):
            y = sy * rng.uniform(14, 20)
            b.building(
                hx,
                y,
                rng.uniform(4, 6),
                rng.uniform(4, 5),
                rng.uniform(4, 7),
                0,
                rng.choice([(0.85, 0.8, 0.7), (0.6, 0.7, 0.8), (0.8, 0.6, 0.5), (0.9, 0.9, 0.85)]),
            )
            b.line("fence", hx - 7, y + sy * 8, hx + 7, y + sy * 8, 0.08, 1.2, (0.9, 0.9, 0.9))
            b.tree(hx + rng.uniform(-6, 6), sy * rng.uniform(6, 10))
            if rng.random() < 0.6:
                b.bin(hx + 5, sy * 5.5)
            if rng.random() < 0.5:
                b.car(hx - 5, sy * 6.5, 0.0)
    for _ in range(int(rng.integers(4, 10))):
        b.tree(*b.uniform_xy())


def _sidewalk(b: Builder):
    rng, half = b.rng, b.size_m / 2
    for sy in (-1, 1):  # a long street canyon: building facades, trees and poles along the kerb
        x = -half + 2
        while x < half - 6:
            w = rng.uniform(4, 9)
            b.building(
                x + w,
                sy * rng.uniform(9, 12),
                w,
                3,
                rng.uniform(8, 18),
                0,
                b.jitter((0.65, 0.6, 0.58), 0.12),
            )
            x += 2 * w + rng.uniform(0.5, 4)
        for tx in np.arange(-half + 5, half - 5, rng.uniform(8, 12)):
            if rng.random() < 0.6:
                b.tree(tx, sy * 4.5, 0.8)
            else:
                b.pole(tx, sy * 4.5)
        for _ in range(3):
            b.bench(rng.uniform(-half + 5, half - 5), sy * 6.0, 0.0)
            b.bin(rng.uniform(-half + 5, half - 5), sy * 5.5, (0.3, 0.3, 0.3))
    for _ in range(int(rng.integers(3, 8))):
        b.rock(*b.uniform_xy(), scale=0.5)


def _cafeteria(b: Builder):
    rng, half = b.rng, b.size_m / 2
    b.building(0, half * 0.55, half * 0.5, 6, 8, 0, (0.8, 0.75, 0.65))
    for _ in range(int(rng.integers(14, 22))):  # tables with benches on both sides
        x, y = rng.uniform(-half * 0.6, half * 0.6), rng.uniform(-half * 0.4, half * 0.3)
        yaw = rng.choice([0.0, np.pi / 2])
        b.box("table", x, y, 1.0, 0.5, 0.4, yaw, b.jitter((0.6, 0.45, 0.3)))
        off = np.array([-np.sin(yaw), np.cos(yaw)]) * 1.1
        b.bench(x + off[0], y + off[1], yaw)
        b.bench(x - off[0], y - off[1], yaw)
    for _ in range(int(rng.integers(6, 12))):
        b.bin(*b.uniform_xy(), rgba=(0.2, 0.2, 0.6))
    for _ in range(int(rng.integers(5, 10))):
        b.tree(*b.uniform_xy(), scale=0.9)


def _junkyard(b: Builder):
    rng, half = b.rng, b.size_m / 2
    e = half - 1  # perimeter fence
    for x0, y0, x1, y1 in ((-e, -e, e, -e), (e, -e, e, e), (e, e, -e, e), (-e, e, -e, -e)):
        b.line("fence", x0, y0, x1, y1, 0.1, 2.0, (0.5, 0.5, 0.5))
    for _ in range(int(rng.integers(10, 16))):  # wrecked cars at random angles
        b.car(*b.uniform_xy(4), rng.uniform(0, 2 * np.pi), rgba=rng.uniform(0.2, 0.6, 3))
    for _ in range(int(rng.integers(4, 8))):
        b.dumpster(*b.uniform_xy(4), rng.uniform(0, np.pi))
    for _ in range(int(rng.integers(8, 16))):  # scrap piles and tyres
        x, y = b.uniform_xy(4)
        b.sph("rock", x, y, 0.0, rng.uniform(1.0, 2.5), b.jitter((0.4, 0.33, 0.25)))
    for _ in range(int(rng.integers(6, 12))):
        b.cyl("bin", *b.uniform_xy(4), 0.4, 0.15, (0.1, 0.1, 0.1), lying=False)


def _forest_cabin(b: Builder):
    rng = b.rng
    b.building(
        rng.uniform(-10, 10),
        rng.uniform(-10, 10),
        4,
        3,
        4,
        rng.uniform(0, np.pi),
        (0.45, 0.3, 0.18),
    )
    n_trees = min(int(rng.integers(24, 34)), b.free_count(CYL) - 6)
    for _ in range(n_trees):
        b.tree(*b.uniform_xy(), scale=rng.uniform(0.9, 1.5), leaf=(0.1, 0.3, 0.12))
    for _ in range(int(rng.integers(4, 8))):
        b.rock(*b.uniform_xy())
    for _ in range(int(rng.integers(2, 5))):  # fallen logs
        b.cyl(
            "tree",
            *b.uniform_xy(),
            0.25,
            rng.uniform(1.5, 3),
            (0.35, 0.25, 0.15),
            yaw=rng.uniform(0, np.pi),
            lying=True,
        )


def _farmland(b: Builder):
    rng, half = b.rng, b.size_m / 2
    b.building(-half * 0.5, half * 0.5, 6, 9, 8, 0.2, (0.6, 0.12, 0.1))  # the red barn
    for fy in np.arange(-half + 10, half - 10, rng.uniform(18, 26)):  # long field fences
        gap = rng.uniform(-half * 0.5, half * 0.5)
        b.line("fence", -half + 3, fy, gap - 3, fy, 0.08, 1.1, (0.6, 0.5, 0.35))
        b.line("fence", gap + 3, fy, half - 3, fy, 0.08, 1.1, (0.6, 0.5, 0.35))
    for _ in range(int(rng.integers(10, 18))):  # round hay bales lying in the fields
        b.cyl(
            "hay_bale",
            *b.uniform_xy(),
            0.7,
            0.6,
            (0.85, 0.72, 0.35),
            yaw=rng.uniform(0, np.pi),
            lying=True,
        )
    for _ in range(int(rng.integers(4, 8))):
        b.tree(*b.uniform_xy(), scale=1.3)


def _warehouse(b: Builder):
    rng, half = b.rng, b.size_m / 2
    for wx in (-half * 0.5, half * 0.5):
        b.building(wx, half * 0.55, half * 0.35, 8, 12, 0, (0.55, 0.58, 0.62))
    for _ in range(int(rng.integers(8, 14))):  # stacks of crates / pallets
        x, y = b.uniform_xy(5)
        s = rng.uniform(0.6, 1.2)
        b.box(
            "crate",
            x,
            y,
            s,
            s,
            rng.uniform(0.5, 1.5),
            rng.uniform(0, np.pi),
            b.jitter((0.6, 0.45, 0.25)),
        )
    for _ in range(int(rng.integers(3, 6))):
        b.dumpster(*b.uniform_xy(5), rng.uniform(0, np.pi))
    for _ in range(int(rng.integers(2, 5))):  # trucks at the loading docks
        b.box(
            "truck",
            rng.uniform(-half * 0.7, half * 0.7),
            half * 0.3,
            1.3,
            4.5,
            1.6,
            0,
            b.jitter((0.9, 0.9, 0.9)),
            z0=0.2,
        )
    for _ in range(int(rng.integers(6, 12))):
        b.cone(*b.uniform_xy())


def _fire_station(b: Builder):
    rng, half = b.rng, b.size_m / 2
    b.building(0, half * 0.5, 14, 8, 9, 0, (0.75, 0.35, 0.25))
    for k in range(int(rng.integers(2, 4))):  # fire engines on the apron
        b.box(
            "truck",
            -8 + 8 * k,
            half * 0.5 - 14,
            1.3,
            4.0,
            1.5,
            np.pi / 2,
            (0.85, 0.08, 0.06),
            z0=0.2,
        )
    for _ in range(int(rng.integers(8, 14))):
        b.cone(*b.uniform_xy())
    for _ in range(int(rng.integers(4, 8))):
        b.car(*b.uniform_xy(5), rng.choice([0.0, np.pi / 2]))
    for _ in range(int(rng.integers(4, 8))):
        b.pole(*b.uniform_xy())
    for _ in range(int(rng.integers(4, 8))):
        b.tree(*b.uniform_xy())


@dataclasses.dataclass(frozen=True)
class FamilySpec:
    """Look and layout of one family. Colours are RGB in [0, 1]; the floor material is one of
    MAT_CHECKER (paving), MAT_NOISE (grass/dirt speckle), MAT_LINES (painted grid)."""

    name: str
    layout: Callable[[Builder], None]
    ground: tuple[float, float, float]
    ground_mat: int
    sky: tuple[float, float, float]
    heldout_only: bool = False


FAMILY_SPECS = (
    FamilySpec("parking_lot", _parking_lot, (0.32, 0.32, 0.34), MAT_LINES, (0.55, 0.7, 0.9)),
    FamilySpec("suburban", _suburban, (0.3, 0.5, 0.22), MAT_NOISE, (0.6, 0.75, 0.95)),
    FamilySpec("sidewalk", _sidewalk, (0.6, 0.58, 0.55), MAT_CHECKER, (0.7, 0.75, 0.85)),
    FamilySpec("junkyard", _junkyard, (0.45, 0.38, 0.28), MAT_NOISE, (0.75, 0.72, 0.65)),
    FamilySpec("forest_cabin", _forest_cabin, (0.25, 0.3, 0.15), MAT_NOISE, (0.6, 0.72, 0.8)),
    FamilySpec("farmland", _farmland, (0.55, 0.5, 0.25), MAT_NOISE, (0.5, 0.7, 1.0)),
    FamilySpec("warehouse", _warehouse, (0.5, 0.5, 0.5), MAT_CHECKER, (0.8, 0.82, 0.85)),
    # Reserved for the held-out split (never seen in training), like the paper's unseen
    # test environments.
    FamilySpec("cafeteria", _cafeteria, (0.55, 0.45, 0.38), MAT_CHECKER, (0.65, 0.8, 0.95), True),
    FamilySpec("fire_station", _fire_station, (0.4, 0.4, 0.42), MAT_LINES, (0.7, 0.8, 0.92), True),
)
