"""Batched MJX env on CPU (impl='warp'): kinematics, collisions, back-up, camera frames.

One env of 4 hand-built worlds (64x48) is compiled once for the module:
  0: open ground          -> drive straight
  1: open ground          -> turn in place
  2: a wall 1 m ahead     -> drive into it, detect, back up
  3: a red box 3 m ahead  -> frames show it
"""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from recon_jax.sim import robot, scenes
from recon_jax.sim.env import BatchedEnv, EnvConfig, fisheye_rays
from recon_jax.sim.slots import BOX

N, W, H, T = 4, 64, 48, 20


def _worlds():
    w = scenes.generate_worlds(N, family="farmland", seed=0)
    act = np.zeros_like(w.active)
    pos, size, rgba, yaw = w.pos.copy(), w.size.copy(), w.rgba.copy(), w.yaw.copy()
    quat = np.tile(np.array([1.0, 0, 0, 0], np.float32), w.quat.shape[:2] + (1,))
    b = w.pool.slots(BOX)[0]
    start = np.array([[0.0, 0.0, 0.0]] * N, np.float32)
    act[2, b], pos[2, b], size[2, b] = True, (1.0 + 0.254 + 0.2, 0.0, 1.0), (0.2, 3.0, 1.0)
    act[3, b], pos[3, b], size[3, b] = True, (3.5, 0.0, 1.0), (0.5, 0.8, 1.0)
    rgba[3, b] = (1.0, 0.0, 0.0, 1.0)
    yaw[:] = 0.0
    return w.replace(active=act, pos=pos, size=size, rgba=rgba, quat=quat, yaw=yaw, start=start)


@pytest.fixture(scope="module")
def env():
    return BatchedEnv(EnvConfig(num_worlds=N, image_width=W, image_height=H), _worlds())


@pytest.fixture(scope="module")
def rollout(env):
    """20 commands (5 s): world 0 forward 1 m/s, 1 turns at 1 rad/s, 2 drives into the wall
    then backs up (collision -> back-up manoeuvre), 3 stands still."""
    bcfg = robot.BackupConfig()

    @jax.jit
    def run(state):
        def body(carry, key):
            state, bs, hit = carry
            cruise = jnp.array([[1.0, 0.0], [0.0, 1.0], [1.0, 0.0], [0.0, 0.0]])
            a_bk, active, bs_next = robot.backup_action(bs, bcfg)
            action = jnp.where(active[:, None], a_bk, cruise)
            # world 2 stops once its back-up is done (so we can check it got free)
            done2 = hit & ~active
            action = action.at[2].set(jnp.where(done2[2], 0.0, action[2]))
            state, obs, info = env.step(state, action)
            bs_next = robot.backup_trigger(
                bs_next, info["collision"], jax.random.split(key, N), bcfg
            )
            hit = hit | info["collision"]
            return (state, bs_next, hit), (obs, info, active)

        keys = jax.random.split(jax.random.key(1), T)
        init = (state, robot.backup_init(N), jnp.zeros(N, bool))
        return jax.lax.scan(body, init, keys)

    s0 = jax.jit(env.reset)(jax.random.key(0))
    (_, _, _), (obs, info, active) = run(s0)
    return jax.jit(env.observe)(s0), jax.device_get((obs, info, active))


def test_forward_speed_and_heading(rollout, env):
    _, (obs, info, _) = rollout
    p = info["pose"][:, 0]
    speed = np.diff(p[:, 0]) * env.cfg.control_hz
    np.testing.assert_allclose(speed[2:], 1.0, rtol=0.05)  # after the ~0.1 s spin-up
    assert abs(p[-1, 1]) < 1e-3 and abs(p[-1, 2]) < 1e-3
    np.testing.assert_allclose(info["velocity"][-1, 0], [1.0, 0.0], atol=0.05)
    assert not info["collision"][:, 0].any() and not info["stuck"][:, 0].any()


def test_turn_rate(rollout, env):
    _, (_, info, _) = rollout
    yaw = np.unwrap(info["pose"][:, 1, 2])
    rate = np.diff(yaw) * env.cfg.control_hz
    np.testing.assert_allclose(rate[2:], 1.0, rtol=0.05)
    assert np.hypot(*info["pose"][-1, 1, :2]) < 1e-3  # turning in place


def test_wall_collision_and_backup_frees(rollout):
    _, (_, info, active) = rollout
    col = info["collision"][:, 2]
    first = int(np.argmax(col))
    assert col.any() and 3 <= first <= 5  # the wall is 1 m ahead at 1 m/s
    x = info["pose"][:, 2, 0]
    assert x.max() < 1.0 + 0.05  # the chassis front stops at the wall face
    assert active[first + 1 : first + 9, 2].all()  # 8 back-up commands follow
    assert not col[first + 2 :].any()  # freed: no contact after reversing
    assert x[-1] < x[first] - 0.4  # 4 x 0.25 s at 0.5 m/s = 0.5 m back
    assert abs(info["pose"][-1, 2, 2]) > 1.0  # and turned away (1.5 rad/s for 1 s)


def test_stuck_when_pushing(env):
    # push into the wall for 3 s: no collision-triggered back-up, so it must read as stuck
    s = jax.jit(env.reset)(jax.random.key(0))
    step = jax.jit(env.step)
    a = jnp.tile(jnp.array([[1.0, 0.0]]), (N, 1))
    stuck = []
    for _ in range(12):
        s, _, info = step(s, a)
        stuck.append(np.asarray(info["stuck"]))
    stuck = np.stack(stuck)
    assert stuck[-4:, 2].all() and not stuck[:, 0].any()


def test_frames_show_obstacles_and_change(rollout):
    obs0, (obs, _, _) = rollout
    assert obs.dtype == np.uint8 and obs.shape == (T, N, H, W, 3)
    center = (slice(H // 3, 2 * H // 3), slice(W // 3, 2 * W // 3))
    red = obs0[3][center].astype(float)
    open_ = obs0[0][center].astype(float)
    assert (red[..., 0] - red[..., 1]).mean() > 60  # the red box fills the centre
    assert abs((open_[..., 0] - open_[..., 1]).mean()) < 40
    # the turning robot's view changes; the parked robot's view does not
    assert np.abs(obs[-1, 1].astype(int) - obs0[1].astype(int)).mean() > 1.0
    np.testing.assert_array_equal(obs[-1, 3], obs0[3])
    # the top of the frame is sky, the bottom is ground: they differ
    assert np.abs(obs0[0][:4].astype(int).mean((0, 1)) - obs0[0][-4:].mean((0, 1))).sum() > 30


def test_goal_images_match_observation_at_pose(env):
    s = jax.jit(env.reset)(jax.random.key(0))
    poses = jnp.array([[0.0, 0.0, 0.0], [0.0, 0.0, np.pi], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    g = np.asarray(env.goal_images(s, poses))
    o = np.asarray(env.observe(s))
    np.testing.assert_array_equal(g[0], o[0])
    assert np.abs(g[2].astype(int) - o[2]).mean() > 1.0  # closer to the wall


def test_camera_pose_matches_mujoco(env):
    mjm = env.mj_model
    d = mujoco.MjData(mjm)
    q = np.array([1.5, -2.0, 0.7])
    d.qpos[:] = q
    mujoco.mj_forward(mjm, d)
    s = env.reset(jax.random.key(0), start_poses=jnp.tile(jnp.asarray(q, jnp.float32), (N, 1)))
    dd = env._place_camera(s.data)
    np.testing.assert_allclose(np.asarray(dd.cam_xpos[0, 0]), d.cam_xpos[0], atol=1e-5)
    np.testing.assert_allclose(np.asarray(dd.cam_xmat[0, 0]).ravel(), d.cam_xmat[0], atol=1e-5)


def test_fisheye_rays():
    r = fisheye_rays(64, 48, 170.0)
    np.testing.assert_allclose(np.linalg.norm(r, axis=-1), 1.0, atol=1e-5)
    edge = r.reshape(48, 64, 3)[24, 0]  # left edge pixel centre, half a pixel inside
    angle = np.degrees(np.arccos(-edge[2]))
    assert abs(angle - 85.0 * (31.5 / 32)) < 0.1 and edge[0] < 0


def test_only_the_solver_iteration_warnings_are_silenced(env):
    # The low iteration limits are deliberate (mjcf.py); buffer overflows must still be printed.
    from mujoco.mjx.third_party.mujoco_warp._src.types import OverflowType

    mask = int(env.m.opt._impl.warn_overflow)
    assert mask & int(OverflowType.ITERATIONS) == 0
    assert mask & int(OverflowType.LS_ITERATIONS) == 0
    quiet = int(OverflowType.ITERATIONS | OverflowType.LS_ITERATIONS)
    assert mask == int(OverflowType.ALL) & ~quiet
    for kept in (OverflowType.NEFC, OverflowType.NARROWPHASE, OverflowType.BROADPHASE):
        assert mask & int(kept)


def test_building_an_env_prints_nothing_on_stdout():
    # Warp logs at info by default (~45 lines on stdout before a command's own output); a
    # fresh process, so no kernel module is already loaded. RECON_WARP_LOG=info keeps them.
    import os
    import subprocess
    import sys

    code = (
        "import jax; from recon_jax.sim import scenes; "
        "from recon_jax.sim.env import BatchedEnv, EnvConfig; "
        "w = scenes.generate_worlds(1, split='heldout', seed=0, size_m=30.0, goal_distance_m=4.0); "
        "env = BatchedEnv(EnvConfig(num_worlds=1, image_width=32, image_height=24), w); "
        "env.reset(jax.random.key(0), jax.numpy.asarray(w.start))"
    )
    env = {k: v for k, v in os.environ.items() if k != "RECON_WARP_LOG"}
    quiet = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                           env={**env, "JAX_PLATFORMS": "cpu"}, timeout=300)  # fmt: skip
    assert quiet.returncode == 0, quiet.stderr[-2000:]
    assert quiet.stdout == "", quiet.stdout[:2000]
    loud = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env={**env, "JAX_PLATFORMS": "cpu", "RECON_WARP_LOG": "info"},
                          timeout=300)  # fmt: skip
    assert "Warp" in loud.stdout  # the switch is what silences it
