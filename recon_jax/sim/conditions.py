"""Non-stationary conditions (paper Sec. 5.2): lighting, appearance changes, unseen obstacles.

`apply_condition(worlds, name, seed)` returns a modified WorldBatch; turn it into batched
fields with `env.world_fields(new)` and pass them to `env.reset(key, fields=...)`: the render
context and compiled functions are reused. Names:

- "sunny", "overcast", "twilight": light direction / colour / ambient and sky colour presets;
- "recolor": appearance change, every obstacle colour and the ground shifted (as seasons do);
- "new_obstacles": 3 cones, 2 bins and a parked car from the reserved pool slots, placed near
  the start-goal line (never within 2.5 m of the start or the goal, and keeping the goal
  reachable: a placement that disconnects them is undone).
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from recon_jax.errors import UserError
from recon_jax.sim.scenes import LIGHT_PRESETS, WorldBatch, occupancy_grid
from recon_jax.sim.slots import BOX, CYL, KIND, yaw_quat

CONDITIONS = ("sunny", "overcast", "twilight", "recolor", "new_obstacles")


def apply_condition(worlds: WorldBatch, name: str, seed: int = 0) -> WorldBatch:
    """A copy of `worlds` under condition `name` (deterministic by seed and world seed)."""
    if name not in CONDITIONS:
        raise UserError(f"condition {name!r}: choose from {', '.join(CONDITIONS)}")
    if name in LIGHT_PRESETS:
        d, diff, amb, sky = LIGHT_PRESETS[name]
        n = worlds.num_worlds
        ldir = np.tile(np.asarray(d, np.float32) / np.linalg.norm(d), (n, 1))
        base = worlds.sky_rgba / np.maximum(LIGHT_PRESETS["sunny"][3], 1e-6)
        sky_rgba = base.copy()
        sky_rgba[:, :3] = base[:, :3] * sky
        if name == "twilight":  # warm horizon
            sky_rgba[:, :3] = np.clip(sky_rgba[:, :3] + np.array([0.25, 0.08, 0.0]), 0, 1)
        if name == "overcast":  # grey
            sky_rgba[:, :3] = 0.5 * sky_rgba[:, :3] + 0.5 * sky_rgba[:, :3].mean(1, keepdims=True)
        return worlds.replace(
            light_dir=ldir,
            light_diffuse=np.tile(np.asarray(diff, np.float32), (n, 1)),
            light_ambient=np.tile(np.asarray(amb, np.float32), (n, 1)),
            sky_rgba=sky_rgba.astype(np.float32),
        )
    rngs = [
        np.random.default_rng([seed, int(s), CONDITIONS.index(name)]) for s in worlds.world_seed
    ]
    if name == "recolor":
        rgba, ground = worlds.rgba.copy(), worlds.ground_rgba.copy()
        for i, rng in enumerate(rngs):
            shift = rng.uniform(-0.25, 0.25, (rgba.shape[1], 3))
            rgba[i, :, :3] = np.clip(rgba[i, :, :3] + shift, 0, 1)
            ground[i, :3] = np.clip(ground[i, :3] * rng.uniform(0.7, 1.3, 3), 0, 1)
        return worlds.replace(rgba=rgba.astype(np.float32), ground_rgba=ground.astype(np.float32))
    return _new_obstacles(worlds, rngs)


LIGHTINGS = ("sunny", "varied", "overcast", "twilight", "recolor")


def varied_lighting(worlds: WorldBatch, seed: int = 0) -> WorldBatch:
    """Each world lit by its own random mix of the three presets (not in the paper).

    Per world, weights w ~ Dirichlet(0.5, 0.5, 0.5) over (the world's own sunny light, overcast,
    twilight) blend the sun's direction, its colour, the ambient light and the sky; the
    concentration 0.5 puts much of the mass near one preset and the rest between them. Meant for
    training data ("recon collect --lighting varied"): the test conditions of Sec. 5.2 are the
    pure presets, so they lie inside this span (the paper's 18 months of data spanned its test
    conditions too).
    """
    presets = [worlds, apply_condition(worlds, "overcast"), apply_condition(worlds, "twilight")]
    n = worlds.num_worlds
    w = np.stack(
        [np.random.default_rng([seed, int(s), 7]).dirichlet([0.5] * 3) for s in worlds.world_seed]
    ).astype(np.float32)

    def blend(field):
        return np.einsum("np,pn...->n...", w, np.stack([getattr(b, field) for b in presets]))

    ldir = blend("light_dir")
    ldir /= np.maximum(np.linalg.norm(ldir, axis=-1, keepdims=True), 1e-6)
    assert ldir.shape == (n, 3)
    return worlds.replace(
        light_dir=ldir.astype(np.float32),
        light_diffuse=blend("light_diffuse").astype(np.float32),
        light_ambient=blend("light_ambient").astype(np.float32),
        sky_rgba=blend("sky_rgba").astype(np.float32),
    )


def collection_lighting(worlds: WorldBatch, name: str, seed: int = 0) -> WorldBatch:
    """`worlds` under a collection's --lighting: "sunny" (as generated), "varied"
    (varied_lighting) or a condition of CONDITIONS other than new_obstacles."""
    if name not in LIGHTINGS:
        raise UserError(f"--lighting {name!r}: choose from {', '.join(LIGHTINGS)}")
    if name == "sunny":
        return worlds
    if name == "varied":
        return varied_lighting(worlds, seed)
    return apply_condition(worlds, name, seed)


def _set(w, i, s, kind, pos, size, yaw, rgba):
    w["active"][i, s], w["kind"][i, s] = True, KIND[kind]
    w["pos"][i, s], w["size"][i, s], w["yaw"][i, s] = pos, size, yaw
    w["quat"][i, s], w["lying"][i, s] = yaw_quat(yaw), False
    w["rgba"][i, s], w["mat"][i, s] = (*rgba, 1.0), 0


def _connected(wb: WorldBatch, i: int) -> bool:
    occ, origin, res = occupancy_grid(wb.take([i]), resolution_m=0.5)
    lab, _ = ndimage.label(~occ[0])
    a = tuple(((wb.start[i, 1::-1] - origin[::-1]) // res).astype(int))
    b = tuple(((wb.goal[i, 1::-1] - origin[::-1]) // res).astype(int))
    return lab[a] != 0 and lab[a] == lab[b]


# New obstacles keep this far from the start and the goal (surface to point), and each kind's
# farthest point from its centre: cone and bin radii, the car's half-diagonal.
CLEARANCE_M = 2.5
REACH = {"cone": 0.18, "bin": 0.3, "car": float(np.hypot(2.2, 0.9))}


def _new_obstacles(worlds: WorldBatch, rngs) -> WorldBatch:
    fields = ("active", "kind", "pos", "size", "yaw", "quat", "lying", "rgba", "mat")
    w = {f: getattr(worlds, f).copy() for f in fields}
    cyl = list(worlds.pool.slots(CYL, reserved=True))
    box = list(worlds.pool.slots(BOX, reserved=True))
    for i, rng in enumerate(rngs):
        s, g = worlds.start[i, :2], worlds.goal[i, :2]
        length = float(np.linalg.norm(g - s))
        along = (g - s) / max(length, 1e-6)
        side = np.array([-along[1], along[0]])
        plan = [("cone", c) for c in cyl[:3]] + [("bin", c) for c in cyl[3:5]] + [("car", box[0])]
        for kind, slot in plan:
            for _ in range(20):  # retry placements that land on start/goal or cut the path
                t = rng.uniform(2.5, max(length - 2.5, 2.6))
                p = s + along * t + side * rng.normal(0, 1.5)
                # CLEARANCE_M from the object's surface, not its centre (a car's centre 2.5 m
                # away left its end ~0.3 m from the goal): its centre at clearance + reach
                if min(np.linalg.norm(p - s), np.linalg.norm(p - g)) < CLEARANCE_M + REACH[kind]:
                    continue
                yaw = float(np.arctan2(along[1], along[0]) + rng.normal(0, 0.3))
                if kind == "cone":
                    _set(w, i, slot, kind, (*p, 0.35), (0.18, 0.35, 0), 0.0, (1.0, 0.45, 0.05))
                elif kind == "bin":
                    _set(w, i, slot, kind, (*p, 0.5), (0.3, 0.5, 0), 0.0, (0.2, 0.2, 0.6))
                else:
                    _set(w, i, slot, kind, (*p, 0.55), (2.2, 0.9, 0.4), yaw, (0.8, 0.1, 0.1))
                if _connected(worlds.replace(**w), i):
                    break
                w["active"][i, slot], w["kind"][i, slot] = False, -1
    return worlds.replace(**w)
