"""A pure-JAX stand-in for recon_jax.sim.env.BatchedEnv (same interface), for fast CPU tests.

N unicycle robots in a square walled arena [-L, L]^2. The "camera" is a column raycaster: each
image column looks along one bearing of a 90 deg field of view, the wall it hits is drawn with a
height ~ 1 / distance and a colour that varies along the walls, so images change smoothly with
pose. Row 0 additionally carries the exact pose as 16-bit codes (pixel (0, 0) = x, (0, 1) = y,
(0, 2) = yaw), which only the test's oracle model reads.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import nnx, struct

from recon_jax.config import ModelConfig


@struct.dataclass
class ToyState:
    pose: jax.Array  # [N, 3]
    t: jax.Array  # [N] int32


CODE_RANGE = 10.0  # |x|, |y| encoded in [-10, 10] m


def _code(v, lo, hi):
    q = jnp.clip(jnp.round((v - lo) / (hi - lo) * 65535.0), 0, 65535).astype(jnp.int32)
    return jnp.stack([q // 256, q % 256, jnp.zeros_like(q)], -1).astype(jnp.uint8)


def decode_pose(img):
    """uint8 [..., H, W, 3] -> [..., 3] pose from the row-0 codes."""
    px = img[..., 0, :3, :2].astype(jnp.float32)
    q = (px[..., 0] * 256.0 + px[..., 1]) / 65535.0  # [..., 3]
    lo = jnp.array([-CODE_RANGE, -CODE_RANGE, -math.pi])
    hi = jnp.array([CODE_RANGE, CODE_RANGE, math.pi])
    return lo + q * (hi - lo)


class ToyEnv:
    def __init__(self, n, hw=(48, 64), half_size=6.0, dt=0.25, v_max=1.0, w_max=1.0):
        self.n, self.hw, self.half, self.dt = n, hw, half_size, dt
        self.v_max, self.w_max = v_max, w_max

    def reset(self, key, start_poses=None):
        if start_poses is None:
            xy = jax.random.uniform(key, (self.n, 2), minval=-0.8, maxval=0.8) * self.half
            yaw = jax.random.uniform(jax.random.fold_in(key, 1), (self.n, 1), minval=-3, maxval=3)
            start_poses = jnp.concatenate([xy, yaw], -1)
        return ToyState(jnp.asarray(start_poses, jnp.float32), jnp.zeros(self.n, jnp.int32))

    def render(self, pose):
        h, w = self.hw
        half = self.half
        fov = math.pi / 2
        ang = pose[:, 2:3] + fov * (0.5 - (jnp.arange(w) + 0.5) / w)  # [N, W]
        dx, dy = jnp.cos(ang), jnp.sin(ang)
        x, y = pose[:, 0:1], pose[:, 1:2]
        big = 1e6
        tx = jnp.where(
            dx > 0, (half - x) / jnp.maximum(dx, 1e-9), (-half - x) / jnp.minimum(dx, -1e-9)
        )
        ty = jnp.where(
            dy > 0, (half - y) / jnp.maximum(dy, 1e-9), (-half - y) / jnp.minimum(dy, -1e-9)
        )
        tx, ty = jnp.where(jnp.abs(dx) < 1e-9, big, tx), jnp.where(jnp.abs(dy) < 1e-9, big, ty)
        t = jnp.minimum(tx, ty)
        hx, hy = x + t * dx, y + t * dy
        along = jnp.where(tx < ty, hy, hx)  # coordinate along the hit wall
        wall_id = jnp.where(tx < ty, jnp.where(dx > 0, 0, 1), jnp.where(dy > 0, 2, 3))
        phase = wall_id * 1.7
        col = jnp.stack(
            [
                0.5 + 0.5 * jnp.sin(along * 1.3 + phase),
                0.5 + 0.5 * jnp.cos(along * 0.9 + phase),
                0.2 + 0.2 * wall_id,
            ],
            -1,
        )  # [N, W, 3]
        depth = jnp.maximum(t * jnp.cos(ang - pose[:, 2:3]), 0.05)
        half_h = jnp.minimum(h / 2, 0.8 * h / depth)  # [N, W]
        rows = jnp.abs(jnp.arange(h) + 0.5 - h / 2)[None, :, None]
        is_wall = rows < half_h[:, None, :]
        sky = jnp.array([0.5, 0.7, 1.0])
        floor = jnp.array([0.35, 0.3, 0.25])
        below = (jnp.arange(h) >= h / 2)[None, :, None, None]
        bg = jnp.where(below, floor, sky)
        img = jnp.where(is_wall[..., None], col[:, None], bg)
        img = (jnp.clip(img, 0, 1) * 255).astype(jnp.uint8)
        code = jnp.stack(
            [
                _code(pose[:, 0], -CODE_RANGE, CODE_RANGE),
                _code(pose[:, 1], -CODE_RANGE, CODE_RANGE),
                _code(jnp.mod(pose[:, 2] + math.pi, 2 * math.pi) - math.pi, -math.pi, math.pi),
            ],
            1,
        )  # [N, 3, 3]
        return img.at[:, 0, :3].set(code)

    def observe(self, state):
        return self.render(state.pose)

    def goal_images(self, state, poses):
        return self.render(jnp.asarray(poses, jnp.float32))

    def step(self, state, action):
        v = jnp.clip(action[:, 0], -self.v_max, self.v_max)
        w = jnp.clip(action[:, 1], -self.w_max, self.w_max)
        yaw = state.pose[:, 2] + w * self.dt
        x = state.pose[:, 0] + v * jnp.cos(yaw) * self.dt
        y = state.pose[:, 1] + v * jnp.sin(yaw) * self.dt
        lim = self.half - 0.3
        collision = (jnp.abs(x) > lim) | (jnp.abs(y) > lim)
        x, y = jnp.clip(x, -lim, lim), jnp.clip(y, -lim, lim)
        pose = jnp.stack([x, y, yaw], -1)
        new = ToyState(pose, state.t + 1)
        info = {"pose": pose, "collision": collision, "stuck": collision}
        return new, self.render(pose), info

    def occupancy(self, resolution=0.1):
        """True map for the planner: the arena's walls (a 1-cell rim) on [-L, L]^2."""
        g = int(round(2 * self.half / resolution))
        occ = jnp.zeros((g, g), bool)
        occ = occ.at[0].set(True).at[-1].set(True).at[:, 0].set(True).at[:, -1].set(True)
        return occ, (-self.half, -self.half), resolution


class OracleModel(nnx.Module):
    """A hand-built 'latent goal model' for the toy world: it reads poses from the row-0 codes.

    z = (x_g, y_g) / 10 of the goal (then zeros): an in-distribution latent (||z|| small, so the
    feasibility test passes). The decoder turns z and the current pose into a heading controller
    and predicts the distance in steps as (range / (v_max dt)). This isolates the algorithm from
    learning: with it, Alg. 1 and Alg. 2 must drive straight to a goal in view.
    """

    def __init__(self, cfg: ModelConfig, v_max=1.0, dt=0.25, w_max=1.0):
        self.cfg = cfg
        self.v_max, self.dt, self.w_max = v_max, dt, w_max
        self.dummy = nnx.Param(jnp.zeros(()))

    def encode(self, obs, goal):
        g = decode_pose(goal)
        mean = jnp.zeros((obs.shape[0], self.cfg.latent_dim)).at[:, :2].set(g[:, :2] / 10.0)
        return mean, jnp.full_like(mean, -9.0)

    def obs_features(self, obs):
        return decode_pose(obs)

    def decode_features(self, z, features):
        goal = z[:, :2] * 10.0
        rel = goal - features[:, :2]
        rng = jnp.hypot(rel[:, 0], rel[:, 1])
        err = jnp.arctan2(rel[:, 1], rel[:, 0]) - features[:, 2]
        err = jnp.mod(err + math.pi, 2 * math.pi) - math.pi
        w = jnp.clip(2.0 * err, -self.w_max, self.w_max)
        v = self.v_max * jnp.clip(jnp.cos(err), 0.0, 1.0) * jnp.clip(rng / 0.5, 0.0, 1.0)
        d = rng / (self.v_max * self.dt) / self.cfg.distance_scale
        mean = jnp.stack([v, w, d], -1)
        return mean, jnp.full_like(mean, -3.0)

    def decode(self, z, obs):
        return self.decode_features(z, self.obs_features(obs))


def stamp_pose(images, poses):
    """Writes the row-0 pose codes of `poses` [N, 3] into images [N, H, W, 3] (uint8)."""
    poses = jnp.asarray(poses, jnp.float32)
    code = jnp.stack(
        [
            _code(poses[:, 0], -CODE_RANGE, CODE_RANGE),
            _code(poses[:, 1], -CODE_RANGE, CODE_RANGE),
            _code(jnp.mod(poses[:, 2] + math.pi, 2 * math.pi) - math.pi, -math.pi, math.pi),
        ],
        1,
    )
    return images.at[:, 0, :3].set(code)


class PoseStampedEnv:
    """Wraps the real sim BatchedEnv so its frames carry the ground-truth pose codes that
    OracleModel reads (the rest of each frame is the real MJX-Warp render). Test-only: it hands
    the oracle ground truth to check the exploration loop, not perception."""

    def __init__(self, env):
        self.env, self.cfg = env, env.cfg

    def reset(self, key, start_poses=None, fields=None):
        return self.env.reset(key, start_poses, fields=fields)

    def observe(self, state):
        return stamp_pose(self.env.observe(state), self.env.pose(state))

    def goal_images(self, state, poses):
        return stamp_pose(self.env.goal_images(state, poses), poses)

    def step(self, state, action):
        state, obs, info = self.env.step(state, action)
        return state, stamp_pose(obs, info["pose"]), info
