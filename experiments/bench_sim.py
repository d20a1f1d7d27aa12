"""Env throughput: steps/s (physics + camera) of BatchedEnv for several world counts.

    python experiments/bench_sim.py --worlds 4,16 --sizes 64x48,160x120 --steps 8
    python experiments/bench_sim.py --worlds 1024,4096,16384 --steps 32   # on a GPU

Each figure: one jitted lax.scan of T env steps (5 physics substeps + one render each), timed
after a warm-up call; steps/s = worlds * T / seconds. Every frame's pixels are summed, so the
uint8 frames are really produced (runs before 2026-12-24 summed one pixel: XLA skipped the rest).
"""

from __future__ import annotations

import argparse
import time


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--worlds", default="4,16")
    ap.add_argument("--sizes", default="64x48,160x120")
    ap.add_argument("--steps", type=int, default=8)
    ap.add_argument("--family", default="parking_lot")
    args = ap.parse_args()

    import jax
    import jax.numpy as jnp

    from recon_jax.sim.env import BatchedEnv, EnvConfig
    from recon_jax.sim.scenes import generate_worlds

    print(f"device: {jax.devices()[0].device_kind} ({jax.default_backend()})", flush=True)
    for size in args.sizes.split(","):
        w, h = (int(v) for v in size.split("x"))
        for n in (int(v) for v in args.worlds.split(",")):
            base = generate_worlds(min(n, 64), family=args.family, seed=0)
            worlds = base.take([i % base.num_worlds for i in range(n)])
            env = BatchedEnv(EnvConfig(num_worlds=n, image_width=w, image_height=h), worlds)
            action = jnp.tile(jnp.array([[1.0, 0.3]]), (n, 1))

            @jax.jit
            def run(state, env=env, action=action):
                def body(s, _):
                    s, obs, info = env.step(s, action)
                    # every pixel enters the sum: with one pixel read XLA dropped the unpacking
                    # of the rest into uint8 frames (the time a policy's input costs)
                    return s, obs.astype(jnp.uint32).sum() + info["collision"].sum()

                return jax.lax.scan(body, state, None, length=args.steps)

            t = time.perf_counter()
            state = jax.jit(env.reset)(jax.random.key(0))
            jax.block_until_ready(run(state))
            first = time.perf_counter() - t  # compile (XLA and Warp kernels) + one run
            t = time.perf_counter()
            jax.block_until_ready(run(state))
            sec = time.perf_counter() - t
            print(
                f"{size:>8} worlds={n:>6} T={args.steps}: {sec / args.steps * 1e3:8.1f} ms/step "
                f"{n * args.steps / sec:10.0f} env steps/s (frames/s), first call {first:.1f} s",
                flush=True,
            )


if __name__ == "__main__":
    main()
