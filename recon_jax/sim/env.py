"""Batched MJX environment: N worlds stepped together, forward RGB camera, collision, stuck.

Physics and rendering run through MJX-Warp (`impl='warp'`; it also runs on CPU). The Warp render
context fixes the number of worlds, so drive the env as `lax.scan` over time of the batched
`step`, never `vmap` of a scan. Per-world scene layouts are batched model fields (`WorldFields`)
plus mocap poses in the data; both live in `EnvState`, so a condition change
(`conditions.apply_condition`) is a new `WorldFields`, not a recompile.

Camera: `projection="fisheye"` (default) overwrites the render context's precomputed camera-space
rays with an equidistant fisheye of `fov_deg` horizontal field of view, which reaches the
paper's 170 degrees; `projection="pinhole"` uses MuJoCo's perspective camera, whose vertical
fovy must stay below 180 degrees (at 4:3 a 170-degree horizontal pinhole is fovy ~167, with
extreme stretching at the edges). Only the camera moves in the rendered scene (obstacles are
static mocap bodies, the robot is in an unrendered geom group), so the camera pose is written
from the robot pose after each step instead of re-running kinematics.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from recon_jax.errors import UserError
from recon_jax.sim import mjcf
from recon_jax.sim.scenes import LIGHT_PRESETS, WorldBatch
from recon_jax.sim.slots import BOX, CYL


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """num_worlds must equal the WorldBatch size. control_hz: command rate (RECON data is ~4 Hz);
    substeps: physics steps per command. max_linear (m/s) / max_angular (rad/s): command limits.
    stuck: over the last stuck_window commands the robot moved less than stuck_ratio of the
    distance its mean commanded speed asked for (and that speed exceeds 0.2 m/s)."""

    num_worlds: int = 16
    image_width: int = 160
    image_height: int = 120
    control_hz: float = 4.0
    substeps: int = 5
    fov_deg: float = 170.0
    projection: str = "fisheye"
    max_linear: float = 1.5
    max_angular: float = 2.0
    impl: str = "warp"
    stuck_window: int = 4
    stuck_ratio: float = 0.25
    contact_force_threshold: float = 1.0
    contacts_per_world: int = 16
    njmax: int = 48
    # Also render planar depth (metres along the optical axis, 0 = no hit) into info["depth"]
    # [N, H, W]; used by the Active Neural SLAM baseline's metric map (baselines/ans.py).
    render_depth: bool = False

    @property
    def dt(self) -> float:
        return 1.0 / self.control_hz

    def validate(self) -> None:
        if self.impl != "warp":
            raise UserError(f"EnvConfig.impl: only 'warp' renders (got {self.impl!r})")
        if self.projection not in ("fisheye", "pinhole"):
            raise UserError(
                f"EnvConfig.projection: 'fisheye' or 'pinhole', got {self.projection!r}"
            )
        if not 10.0 <= self.fov_deg <= (200.0 if self.projection == "fisheye" else 175.0):
            raise UserError(f"EnvConfig.fov_deg: {self.fov_deg} out of range for {self.projection}")
        if self.image_width < 8 or self.image_height < 8:
            raise UserError(f"image size {self.image_width}x{self.image_height}: at least 8x8")


@struct.dataclass
class WorldFields:
    """Per-world batched model fields (G geoms, L lights) and mocap poses (S pool slots).

    geom_size [N,G,3], geom_rgba [N,G,4], geom_matid [N,G] int32, geom_rbound [N,G],
    geom_aabb [N,G,...] (the model's aabb layout), light_dir / light_diffuse / light_ambient
    [N,L,3], mocap_pos [N,S,3], mocap_quat [N,S,4].
    """

    geom_size: jax.Array
    geom_rgba: jax.Array
    geom_matid: jax.Array
    geom_rbound: jax.Array
    geom_aabb: jax.Array
    light_dir: jax.Array
    light_diffuse: jax.Array
    light_ambient: jax.Array
    mocap_pos: jax.Array
    mocap_quat: jax.Array


_MODEL_FIELDS = (
    "geom_size",
    "geom_rgba",
    "geom_matid",
    "geom_rbound",
    "geom_aabb",
    "light_dir",
    "light_diffuse",
    "light_ambient",
)


@struct.dataclass
class EnvState:
    """Carry of `BatchedEnv.step` (a pytree usable in lax.scan).

    data: batched mjx.Data [N, ...]; fields: WorldFields; t [N] int32 steps since reset;
    trail [N, W+1, 2] last positions (oldest first); cmd_trail [N, W] last commanded speeds.
    """

    data: mjx.Data
    fields: WorldFields
    t: jax.Array
    trail: jax.Array
    cmd_trail: jax.Array


def quiet_warp() -> None:
    """Warp's log threshold at warnings: at its default (info) it prints ~45 lines on stdout
    ("Warp ... initialized", a line a kernel module loaded) before a command's own output.
    RECON_WARP_LOG=info keeps them."""
    import os

    import warp as wp

    if os.environ.get("RECON_WARP_LOG", "").lower() != "info":
        wp.config.log_level = wp.LOG_WARNING


def _quiet_solver_limits(m):
    """MuJoCo Warp prints a line (and a second on how to silence it) every step in which a
    world's solver or line search hits its iteration limit. Our limits (mjcf.py: 4 and 6) are
    set low on purpose, for speed, so hitting them is expected; on the H100 Table 1 runs the
    lines were 90-99% of a method's log (4,433 pairs in one InfoBot run). Only those two
    warnings are turned off: the others (contact or constraint buffers overflowing) stay on,
    because they mean lost physics."""
    impl = getattr(m.opt, "_impl", None)
    if impl is None or not hasattr(impl, "warn_overflow"):
        return m  # impl="jax": no such printing
    from mujoco.mjx.third_party.mujoco_warp._src.types import OverflowType

    mask = int(impl.warn_overflow) & ~int(OverflowType.ITERATIONS | OverflowType.LS_ITERATIONS)
    return m.tree_replace({"opt._impl.warn_overflow": mask})


def wrap_angle(a):
    return (a + jnp.pi) % (2 * jnp.pi) - jnp.pi


def fisheye_rays(width: int, height: int, fov_deg: float) -> np.ndarray:
    """float32 [H*W, 3] unit camera-space rays (x right, y up, -z forward) of an equidistant
    fisheye: a pixel at radius r from the centre looks theta = r / f off-axis, with f set so
    the horizontal edge is at fov_deg / 2. Row-major from the top-left pixel."""
    f = (width / 2) / math.radians(fov_deg / 2)
    u = np.arange(width) + 0.5 - width / 2
    v = height / 2 - (np.arange(height) + 0.5)
    uu, vv = np.meshgrid(u, v)
    r = np.hypot(uu, vv)
    theta = r / f
    s = np.where(r > 0, np.sin(theta) / np.maximum(r, 1e-9), 0.0)
    rays = np.stack([uu * s, vv * s, -np.cos(theta)], -1).reshape(-1, 3)
    return rays.astype(np.float32)


class BatchedEnv:
    """N worlds, one robot each. Public methods are pure functions of their arguments and are
    safe to jit / lax.scan (the model, render context and templates are fixed at construction)."""

    def __init__(self, cfg: EnvConfig, worlds: WorldBatch):
        cfg.validate()
        if worlds.num_worlds != cfg.num_worlds:
            raise UserError(
                f"EnvConfig.num_worlds={cfg.num_worlds} but the WorldBatch has {worlds.num_worlds}"
            )
        self.cfg, self.worlds = cfg, worlds
        n = cfg.num_worlds
        aspect = cfg.image_height / cfg.image_width
        fovy = 2 * math.degrees(
            math.atan(math.tan(math.radians(min(cfg.fov_deg, 175) / 2)) * aspect)
        )
        xml = mjcf.scene_xml(
            worlds.pool,
            size_m=worlds.size_m,
            timestep=cfg.dt / cfg.substeps,
            fovy_deg=min(fovy, 179.0),
            image_width=cfg.image_width,
            image_height=cfg.image_height,
        )
        self.mj_model = mujoco.MjModel.from_xml_string(xml)
        mjm = self.mj_model
        gid = lambda name: mujoco.mj_name2id(mjm, mujoco.mjtObj.mjOBJ_GEOM, name)  # noqa: E731
        self.floor_geom, self.sky_geom = gid("floor"), gid("sky")
        self.slot_geoms = np.array([gid(f"g{s}") for s in range(worlds.pool.n_slots)])
        quiet_warp()
        self.m = _quiet_solver_limits(mjx.put_model(mjm, impl=cfg.impl))
        axes = jax.tree.map(lambda _: None, self.m)
        self._in_axes = axes.tree_replace({f: 0 for f in _MODEL_FIELDS})
        self.rc = mjx.create_render_context(
            mjm,
            nworld=n,
            cam_res=(cfg.image_width, cfg.image_height),
            render_rgb=True,
            render_depth=cfg.render_depth,
            use_textures=True,
            use_shadows=False,
            enable_backface_culling=False,  # the camera sits inside the sky sphere
        )
        if cfg.projection == "fisheye":
            rays = fisheye_rays(cfg.image_width, cfg.image_height, cfg.fov_deg)
            for ctx in self.rc._contexts.values():  # overwrite the precomputed pinhole rays
                ctx.ray.assign(rays)
        self._rcp = self.rc.pytree()
        self._rgb_adr = int(self.rc.rgb_adr.numpy()[0])
        self._depth_adr = int(self.rc.depth_adr.numpy()[0]) if cfg.render_depth else -1
        naconmax = n * cfg.contacts_per_world
        self._d0 = jax.jit(
            jax.vmap(
                lambda _: mjx.make_data(mjm, impl=cfg.impl, naconmax=naconmax, njmax=cfg.njmax)
            )
        )(jnp.arange(n))
        self.default_fields = self.world_fields(worlds)

    # -- world description -> batched fields --------------------------------------------------
    def world_fields(self, worlds: WorldBatch, sky_scale: float | None = None) -> WorldFields:
        """Batched model fields and mocap poses of a WorldBatch (same pool and size as the env)."""
        m, mjm, n = self.m, self.mj_model, worlds.num_worlds
        g = self.slot_geoms
        rep = lambda x: np.repeat(np.asarray(x)[None], n, axis=0).copy()  # noqa: E731
        size, rgba = rep(mjm.geom_size), rep(mjm.geom_rgba)
        matid, rbound = rep(mjm.geom_matid).astype(np.int32), rep(mjm.geom_rbound)
        act = worlds.active
        size[:, g] = np.where(act[..., None], worlds.size, 0.01)
        rgba[:, g] = worlds.rgba
        matid[:, g] = worlds.mat
        st = worlds.slot_type[None]
        s = size[:, g]
        half = np.where((st == BOX)[..., None], s, 0)
        half = np.where(
            (st == CYL)[..., None], np.stack([s[..., 0], s[..., 0], s[..., 1]], -1), half
        )
        half = np.where((st > CYL)[..., None], s[..., :1].repeat(3, -1), half)
        rbound[:, g] = np.where(
            st == BOX,
            np.linalg.norm(s, axis=-1),
            np.where(st == CYL, np.hypot(s[..., 0], s[..., 1]), s[..., 0]),
        )
        aabb = rep(mjm.geom_aabb).reshape(n, mjm.ngeom, 2, 3)
        aabb[:, g, 0], aabb[:, g, 1] = 0.0, half
        light_scale = LIGHT_PRESETS["sunny"][3] if sky_scale is None else sky_scale
        rgba[:, self.floor_geom] = worlds.ground_rgba
        rgba[:, self.sky_geom] = worlds.sky_rgba * np.array([light_scale] * 3 + [1.0])
        matid[:, self.floor_geom] = worlds.ground_mat
        mocap_pos = np.where(act[..., None], worlds.pos, np.array([0, 0, mjcf.PARK_Z]))
        f = jnp.asarray
        return WorldFields(
            geom_size=f(size, jnp.float32),
            geom_rgba=f(rgba, jnp.float32),
            geom_matid=f(matid),
            geom_rbound=f(rbound, jnp.float32),
            geom_aabb=f(aabb.reshape((n,) + tuple(m.geom_aabb.shape)), jnp.float32),
            light_dir=f(worlds.light_dir[:, None], jnp.float32),
            light_diffuse=f(worlds.light_diffuse[:, None], jnp.float32),
            light_ambient=f(worlds.light_ambient[:, None], jnp.float32),
            mocap_pos=f(mocap_pos, jnp.float32),
            mocap_quat=f(worlds.quat, jnp.float32),
        )

    def _model(self, fields: WorldFields):
        return self.m.tree_replace({k: getattr(fields, k) for k in _MODEL_FIELDS})

    def _vmap(self, fn, *extra):
        return jax.vmap(fn, in_axes=(self._in_axes, 0) + (None,) * len(extra))

    # -- camera -------------------------------------------------------------------------------
    def _place_camera(self, d):
        """Write the camera pose from the planar robot pose (x, y, yaw)."""
        x, y, yaw = d.qpos[:, 0], d.qpos[:, 1], d.qpos[:, 2]
        c, s = jnp.cos(yaw), jnp.sin(yaw)
        cx, cy, cz = mjcf.CAMERA_POS
        pos = jnp.stack([x + c * cx - s * cy, y + s * cx + c * cy, jnp.full_like(x, cz)], -1)
        zero, one = jnp.zeros_like(c), jnp.ones_like(c)
        # columns: camera x = robot right, camera y = world up, camera z = robot backward
        mat = jnp.stack(
            [
                jnp.stack([s, zero, -c], -1),
                jnp.stack([-c, zero, -s], -1),
                jnp.stack([zero, one, zero], -1),
            ],
            -2,
        )
        return d.replace(cam_xpos=pos[:, None], cam_xmat=mat[:, None])

    def observe(self, state: EnvState) -> jax.Array:
        """uint8 [N,H,W,3]: the forward camera image of every world."""
        return self._render(state.fields, state.data)[0]

    def _render(self, fields, d):
        rgb, _, d = self._render_full(fields, d)
        return rgb, d

    def _render_full(self, fields, d):
        """(rgb uint8 [N,H,W,3], planar depth float32 [N,H,W] or None, data)."""
        m = self._model(fields)
        d = self._place_camera(d)
        d = self._vmap(mjx.refit_bvh, 0)(m, d, self._rcp)
        packed, depth, d = self._vmap(mjx.render, 0)(m, d, self._rcp)
        h, w = self.cfg.image_height, self.cfg.image_width
        packed = packed[:, self._rgb_adr : self._rgb_adr + h * w]
        rgb = jnp.stack([(packed >> 16) & 0xFF, (packed >> 8) & 0xFF, packed & 0xFF], -1)
        if self.cfg.render_depth:
            a = self._depth_adr
            depth = depth[:, a : a + h * w].astype(jnp.float32).reshape(-1, h, w)
        else:
            depth = None
        return rgb.astype(jnp.uint8).reshape(-1, h, w, 3), depth, d

    def depth_bearings(self) -> np.ndarray:
        """float32 [W]: bearing (rad, left positive) of each image column's centre-row ray, and
        float32 [W] cos of its angle to the optical axis (planar depth / cos = range)."""
        cfg = self.cfg
        u = np.arange(cfg.image_width) + 0.5 - cfg.image_width / 2
        if cfg.projection == "fisheye":
            theta = u / ((cfg.image_width / 2) / math.radians(cfg.fov_deg / 2))
        else:
            fx = (cfg.image_width / 2) / math.tan(math.radians(min(cfg.fov_deg, 175) / 2))
            theta = np.arctan(u / fx)
        return (-theta).astype(np.float32), np.cos(theta).astype(np.float32)

    # -- dynamics -----------------------------------------------------------------------------
    def reset(
        self, key: jax.Array, start_poses=None, fields: WorldFields | None = None
    ) -> EnvState:
        """Robots at start_poses [N,3] (default: the worlds' start poses), at rest.

        key perturbs nothing today (the start is exact) and is kept for API symmetry with
        policies that randomise starts; fields: a condition-modified WorldFields.
        """
        del key
        fields = self.default_fields if fields is None else fields
        poses = jnp.asarray(self.worlds.start if start_poses is None else start_poses, jnp.float32)
        d = self._d0.replace(mocap_pos=fields.mocap_pos, mocap_quat=fields.mocap_quat)
        d = d.replace(qpos=poses, qvel=jnp.zeros_like(poses), ctrl=jnp.zeros_like(poses))
        d = self._vmap(mjx.forward)(self._model(fields), d)
        n, w = self.cfg.num_worlds, self.cfg.stuck_window
        return EnvState(
            data=d,
            fields=fields,
            t=jnp.zeros(n, jnp.int32),
            trail=jnp.repeat(poses[:, None, :2], w + 1, axis=1),
            cmd_trail=jnp.zeros((n, w)),
        )

    def teleport(self, state: EnvState, poses) -> EnvState:
        """Move every robot to poses [N,3] at rest; history is cleared (t = 0)."""
        poses = jnp.asarray(poses, jnp.float32)
        d = state.data.replace(qpos=poses, qvel=jnp.zeros_like(poses))
        w = self.cfg.stuck_window
        return state.replace(
            data=d,
            t=jnp.zeros_like(state.t),
            trail=jnp.repeat(poses[:, None, :2], w + 1, axis=1),
            cmd_trail=jnp.zeros_like(state.cmd_trail),
        )

    def goal_images(self, state: EnvState | None, poses) -> jax.Array:
        """uint8 [N,H,W,3]: what the camera sees from poses [N,3] (goal photos)."""
        if state is None:
            state = self.reset(jax.random.key(0))
        return self.observe(self.teleport(state, poses))

    def clip_action(self, action):
        lim = jnp.array([self.cfg.max_linear, self.cfg.max_angular])
        return jnp.clip(jnp.asarray(action, jnp.float32), -lim, lim)

    def step(self, state: EnvState, action):
        """Apply commands action [N,2] (linear m/s, angular rad/s) for 1 / control_hz seconds.

        Returns (state, obs uint8 [N,H,W,3], info) with info "pose" [N,3] (x, y, yaw),
        "velocity" [N,2] measured (linear, angular), "collision" [N] (chassis contact force
        during the step), "stuck" [N] and "action" [N,2] (the clipped command).
        """
        cfg = self.cfg
        action = self.clip_action(action)
        m = self._model(state.fields)
        v, w = action[:, 0], action[:, 1]

        def substep(d, _):
            yaw = d.qpos[:, 2]
            d = d.replace(ctrl=jnp.stack([v * jnp.cos(yaw), v * jnp.sin(yaw), w], -1))
            d = self._vmap(mjx.step)(m, d)
            # The robot's only constraints are contacts: any constraint force on its planar
            # dofs means the chassis touches an obstacle.
            return d, jnp.abs(d.qfrc_constraint[:, :2]).sum(-1)

        d, force = jax.lax.scan(substep, state.data, None, length=cfg.substeps)
        collision = force.max(0) > cfg.contact_force_threshold
        xy, yaw = d.qpos[:, :2], d.qpos[:, 2]
        trail = jnp.concatenate([state.trail[:, 1:], xy[:, None]], 1)
        cmd_trail = jnp.concatenate([state.cmd_trail[:, 1:], jnp.abs(v)[:, None]], 1)
        t = state.t + 1
        want = cmd_trail.mean(1)
        moved = jnp.linalg.norm(trail[:, -1] - trail[:, 0], axis=-1)
        stuck = (
            (t >= cfg.stuck_window)
            & (want > 0.2)
            & (moved < cfg.stuck_ratio * want * cfg.stuck_window * cfg.dt)
        )
        obs, depth, d = self._render_full(state.fields, d)
        c, s = jnp.cos(yaw), jnp.sin(yaw)
        vel = jnp.stack([d.qvel[:, 0] * c + d.qvel[:, 1] * s, d.qvel[:, 2]], -1)
        info = {
            "pose": jnp.concatenate([xy, wrap_angle(yaw)[:, None]], -1),
            "velocity": vel,
            "collision": collision,
            "stuck": stuck,
            "action": action,
        }
        if depth is not None:
            info["depth"] = depth
        state = state.replace(data=d, t=t, trail=trail, cmd_trail=cmd_trail)
        return state, obs, info

    def pose(self, state: EnvState) -> jax.Array:
        """[N,3] ground-truth (x, y, yaw) for metrics and planners only."""
        q = state.data.qpos
        return jnp.concatenate([q[:, :2], wrap_angle(q[:, 2:3])], -1)
