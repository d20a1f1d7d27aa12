"""Closed loop through the robot shim: MJX worlds render frames, recon_jax.robot turns them into
commands, the commands drive the simulated robots (issue 6 part 3).

    python experiments/shim_closed_loop.py [--export DIR] [--worlds 4] [--size 64x48]
        [--steps 80] [--family farmland] [--goal-distance 6] [--seed 0]

Each world gets its own Navigator (explore mode, Alg. 1), its goal photo rendered from the world's
goal pose. The shim sees only uint8 frames and returns (linear, angular); it never touches JAX
(the simulator does). Without --export a random-weight model is exported at the frame size: that
checks the plumbing (frames in, bounded commands out, maps grow), not navigation quality.
A trained export at 160x120 with --size 160x120 gives the real closed loop; expect minutes on CPU.
Prints, per world: reached (the shim's own goal test), steps, map nodes, collisions, and the final
true distance to the goal pose.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np


def run(
    export_dir, *, worlds=4, size=(64, 48), steps=80, family="farmland", goal_distance=6.0, seed=0
) -> dict:
    import jax

    from recon_jax.robot import Navigator
    from recon_jax.sim import scenes
    from recon_jax.sim.env import BatchedEnv, EnvConfig

    w, h = size
    wb = scenes.generate_worlds(worlds, family=family, seed=seed, goal_distance_m=goal_distance)
    cfg = EnvConfig(num_worlds=worlds, image_width=w, image_height=h)
    env = BatchedEnv(cfg, wb)
    step = jax.jit(env.step)
    state = jax.jit(env.reset)(jax.random.key(seed))
    goals = np.asarray(jax.jit(env.goal_images)(state, wb.goal))
    obs = np.asarray(jax.jit(env.observe)(state))
    navs = [
        Navigator(
            export_dir,
            mode="explore",
            seed=seed + i,
            max_linear=cfg.max_linear,
            max_angular=cfg.max_angular,
        )
        for i in range(worlds)
    ]
    for nav, g in zip(navs, goals, strict=True):
        nav.set_goal(g)
    collisions = np.zeros(worlds, int)
    reached_at = np.full(worlds, -1)
    shim_s = 0.0
    pose = np.asarray(wb.start)
    for t in range(steps):
        now = t * cfg.dt
        t0 = time.perf_counter()
        actions = np.array([nav.step(o, now=now) for nav, o in zip(navs, obs, strict=True)])
        shim_s += time.perf_counter() - t0
        for i, nav in enumerate(navs):
            if nav.status == "reached" and reached_at[i] < 0:
                reached_at[i] = t
        if (reached_at >= 0).all():
            break
        state, obs_j, info = step(state, actions.astype(np.float32))
        obs = np.asarray(obs_j)
        collisions += np.asarray(info["collision"]).astype(int)
        pose = np.asarray(info["pose"])
    goal_dist = np.linalg.norm(pose[:, :2] - np.asarray(wb.goal)[:, :2], axis=1)
    return {
        "reached_at": reached_at.tolist(),
        "map_nodes": [nav.map.size for nav in navs],
        "collisions": collisions.tolist(),
        "goal_distance_m": goal_dist.round(2).tolist(),
        "moved_m": np.linalg.norm(pose[:, :2] - np.asarray(wb.start)[:, :2], axis=1)
        .round(2)
        .tolist(),
        "shim_ms_per_frame": 1e3 * shim_s / max(1, (t + 1) * worlds),
        "steps": t + 1,
    }


def random_export(out_dir: Path, size, exploration: dict | None = None) -> Path:
    """A random-weight export at the frame size, distance output biased to ~10 steps so the
    goal test does not fire at once."""
    from flax import nnx

    from recon_jax.config import ModelConfig
    from recon_jax.export import export_model
    from recon_jax.models.goal_model import LatentGoalModel

    cfg = ModelConfig(image_width=size[0], image_height=size[1], width=0.25)
    model = LatentGoalModel(cfg, rngs=nnx.Rngs(0))
    bias = model.decoder_head.bias
    bias.set_value(bias.get_value().at[0].set(0.5).at[2].set(1.0))  # drive forward at 0.5 m/s
    export_model(model, cfg, out_dir, exploration={"map_capacity": 64, **(exploration or {})})
    return out_dir


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--export", default=None)
    p.add_argument("--worlds", type=int, default=4)
    p.add_argument("--size", default="64x48")
    p.add_argument("--steps", type=int, default=80)
    p.add_argument("--family", default="farmland")
    p.add_argument("--goal-distance", type=float, default=6.0)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    from recon_jax.config import parse_image_size

    size = parse_image_size(args.size)
    with tempfile.TemporaryDirectory() as tmp:
        export_dir = args.export or random_export(Path(tmp) / "export", size)
        res = run(
            export_dir,
            worlds=args.worlds,
            size=size,
            steps=args.steps,
            family=args.family,
            goal_distance=args.goal_distance,
            seed=args.seed,
        )
    for k, v in res.items():
        print(f"{k:>18s}: {v}")


if __name__ == "__main__":
    main()
