"""MJCF of the shared scene: floor, sky dome, sun, the obstacle pool and the Jackal-like robot.

One model serves every world: per-world layouts live in batched model fields (geom size, colour,
material, bounding volumes, light) and in the mocap poses of the pool bodies (see env.py).

Robot (Clearpath Jackal: 0.51 x 0.43 x 0.25 m, 17 kg): planar joints (slide x, slide y, hinge
yaw) driven by velocity actuators (world-frame x/y velocity along the heading, and yaw rate), so
no wheel contacts are needed (reference/simulation.md 7.3). The x/y servos lag (kv 200 on 17 kg:
~0.085 s), so while turning the velocity trails the heading: measured 2026-12-24 on the 2-core
CPU (one train world from its start, BatchedEnv at 16x12, 12 commands of 1.5 m/s and w; the
angle between each step's displacement and its mid-step heading over the last 4 steps) at 1.5
m/s, 6 degrees of side-slip at 1 rad/s and 12 at 2 rad/s, and the first command from rest
covers 0.26 m instead of 0.375. Stiffer servos remove it (kv 2000, force range x10: 1 degree,
0.36 m) but push the chassis 15 cm into a wall on impact (8 cm at kv 800); a force range near
the needed force makes the implicit servo oscillate. Kept as is: the collected data and the
shipped models were made with it. Its box chassis collides with obstacles only
(contype/conaffinity bits: robot 1/2, obstacles 2/1, so obstacles never collide with each other).
Robot geoms sit in geom group 3, which the camera does not render.
"""

from __future__ import annotations

from recon_jax.sim.slots import CYL, SPH, PoolSpec

CHASSIS_HALF = (0.254, 0.215, 0.12)
CHASSIS_Z = 0.2
CAMERA_POS = (0.22, 0.0, 0.42)
ROBOT_MASS = 17.0
PARK_Z = -50.0  # unused pool bodies wait here, under the floor and out of view

# Material order fixes the material ids used in slots.py (MAT_*): plain, checker, noise,
# lines, then the emissive sky.
MAT_SKY = 4

_DEFAULT_SIZE = {0: "0.5 0.5 0.5", CYL: "0.3 0.5", SPH: "0.5"}
_TYPE = {0: "box", CYL: "cylinder", SPH: "sphere"}


def scene_xml(
    pool: PoolSpec,
    *,
    size_m: float,
    timestep: float,
    fovy_deg: float,
    image_width: int,
    image_height: int,
) -> str:
    """The MJCF text. fovy_deg is MuJoCo's vertical field of view (used by pinhole cameras;
    the fisheye camera replaces the render context's rays, see env.py)."""
    sky_r = 2.0 * size_m
    slots = []
    for s, t in enumerate(pool.slot_type):
        slots.append(
            f'  <body name="slot{s}" mocap="true" pos="0 0 {PARK_Z}">'
            f'<geom name="g{s}" type="{_TYPE[int(t)]}" size="{_DEFAULT_SIZE[int(t)]}" '
            f'material="plain" rgba="0.6 0.6 0.6 1" contype="2" conaffinity="1" group="0"/></body>'
        )
    hx, hy, hz = CHASSIS_HALF
    cx, cy, cz = CAMERA_POS
    return f"""<mujoco model="recon_world">
 <compiler angle="radian"/>
 <option timestep="{timestep}" integrator="implicitfast" iterations="4" ls_iterations="6">
  <flag gravity="disable" eulerdamp="disable"/>
 </option>
 <visual><headlight active="0"/><map znear="0.0001" zfar="3"/></visual>
 <statistic extent="{sky_r}" center="0 0 0"/>
 <asset>
  <texture name="t_checker" type="2d" builtin="checker" rgb1="1 1 1" rgb2="0.12 0.12 0.12"
   width="64" height="64"/>
  <texture name="t_noise" type="2d" builtin="flat" rgb1="1 1 1" mark="random" random="0.35"
   markrgb="0.55 0.55 0.55" width="128" height="128"/>
  <texture name="t_lines" type="2d" builtin="flat" rgb1="0.6 0.6 0.6" mark="edge"
   markrgb="1 1 1" width="64" height="64"/>
  <material name="plain" specular="0.1"/>
  <material name="checker" texture="t_checker" texrepeat="2 2" specular="0.1"/>
  <material name="noise" texture="t_noise" texrepeat="0.5 0.5" texuniform="true" specular="0"/>
  <material name="lines" texture="t_lines" texrepeat="0.35 0.2" texuniform="true" specular="0"/>
  <material name="sky" emission="1" specular="0"/>
 </asset>
 <worldbody>
  <light name="sun" directional="true" pos="0 0 100" dir="0.4 0.3 -1" diffuse="0.75 0.72 0.65"
   ambient="0.35 0.35 0.38" specular="0.1 0.1 0.1" castshadow="false"/>
  <geom name="floor" type="plane" size="{sky_r} {sky_r} 0.1" material="noise"
   rgba="0.3 0.5 0.2 1" contype="0" conaffinity="0" group="0"/>
  <geom name="sky" type="sphere" size="{sky_r}" material="sky" rgba="0.6 0.75 0.95 1"
   contype="0" conaffinity="0" group="0"/>
{chr(10).join(slots)}
  <body name="robot" pos="0 0 0">
   <joint name="x" type="slide" axis="1 0 0"/>
   <joint name="y" type="slide" axis="0 1 0"/>
   <joint name="yaw" type="hinge" axis="0 0 1"/>
   <geom name="chassis" type="box" size="{hx} {hy} {hz}" pos="0 0 {CHASSIS_Z}" mass="{ROBOT_MASS}"
    rgba="0.9 0.75 0.1 1" contype="1" conaffinity="2" group="3"/>
   <camera name="front" pos="{cx} {cy} {cz}" xyaxes="0 -1 0 0 0 1" fovy="{fovy_deg}"
    resolution="{image_width} {image_height}"/>
  </body>
 </worldbody>
 <actuator>
  <velocity name="vx" joint="x" kv="200" forcerange="-400 400"/>
  <velocity name="vy" joint="y" kv="200" forcerange="-400 400"/>
  <velocity name="wz" joint="yaw" kv="6" forcerange="-60 60"/>
 </actuator>
</mujoco>
"""
