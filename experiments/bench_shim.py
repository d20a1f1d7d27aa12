"""Shim latency on this CPU: onnxruntime (1 thread, all cores) beside JAX jit, same batches.

    python experiments/bench_shim.py [--size 160x120] [--width 1.0] [--nodes 64 256] [--reps 5]

Measures, with random weights (latency does not depend on their values):
  decoder      one control step: decoder_features(o_t) + decoder_head(z)  (batch 1)
  assoc N      AssociateToVertex against N map nodes: encoder on N (o_t, node) pairs + the head
               on N rows with o_t's features computed once
  nav.step N   a whole Navigator.step in explore mode at a decision point with N nodes: goal
               check, association, and ExpandGraph (N more encoder pairs for incoming edges)
JAX runs the same computation jitted (model.decode; encode + decode_features over the batch).
Expect ~2-4 minutes on 2 cores at the defaults; the machine is shared, so medians are reported.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import tempfile
import time

import numpy as np


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def timeit(fn, reps: int) -> float:
    fn()  # warm-up (ORT allocations, JAX compile)
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times) * 1e3


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--size", default="160x120")
    p.add_argument("--width", type=float, default=1.0)
    p.add_argument("--nodes", type=int, nargs="+", default=[64, 256])
    p.add_argument("--reps", type=int, default=5)
    p.add_argument("--no-jax", action="store_true")
    args = p.parse_args()

    import jax
    import jax.numpy as jnp
    from flax import nnx

    from recon_jax.config import ModelConfig, parse_image_size
    from recon_jax.export import export_model
    from recon_jax.models.goal_model import LatentGoalModel
    from recon_jax.robot import ExportedModel, Navigator, TopoMap

    w, h = parse_image_size(args.size)
    cfg = ModelConfig(image_width=w, image_height=h, width=args.width)
    model = LatentGoalModel(cfg, rngs=nnx.Rngs(0))
    # A fresh model predicts distance ~0 (goal "reached" at once, no association work): bias the
    # distance output to ~10 steps so every Navigator decision associates and expands the map.
    bias = model.decoder_head.bias
    bias.set_value(bias.get_value().at[2].set(1.0))
    cores = os.cpu_count()
    import onnxruntime

    print(
        f"cpu: {cpu_model()} ({cores} logical cores); onnxruntime {onnxruntime.__version__}, "
        f"jax {jax.__version__}"
    )
    print(f"model: {w}x{h}, width {args.width}, latent {cfg.latent_dim}; median of {args.reps}")
    rng = np.random.default_rng(0)
    obs = rng.integers(0, 256, (1, h, w, 3), dtype=np.uint8)
    z = rng.standard_normal((1, cfg.latent_dim)).astype(np.float32)
    nodes = {n: rng.integers(0, 256, (n, h, w, 3), dtype=np.uint8) for n in args.nodes}
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        export_model(model, cfg, tmp)
        print(f"export + parity check: {time.perf_counter() - t:.1f} s")
        for threads, label in ((1, "ort 1 thread"), (None, f"ort {cores} threads")):
            m = ExportedModel(tmp, threads=threads, max_batch=64)
            feats = m.features(obs)
            r = {"decoder": timeit(lambda m=m, f=feats: (m.features(obs), m.head(z, f)), args.reps)}
            for n, nd in nodes.items():
                r[f"assoc {n}"] = timeit(
                    lambda m=m, nd=nd, f=feats: m.distances(obs[0], f, nd), max(1, args.reps // 2)
                )
                topo = TopoMap(n + 8, (h, w, 3))
                for img in nd:
                    topo.add_node(img)
                nav = Navigator(m, topomap=topo, seed=0)
                nav.set_goal(nd[0])

                def nav_step(nav=nav, n=n):
                    nav._steps_left = 0  # force a decision point (association + maybe expand)
                    nav.map.mask[n:] = False  # keep the map at n nodes across repetitions
                    nav.step(obs[0], now=0.0)

                r[f"nav.step {n}"] = timeit(nav_step, max(1, args.reps // 2))
            rows.append((label, r))
    if not args.no_jax:
        graphdef, state = nnx.split(model)  # eval mode (export_model set it)

        @jax.jit
        def decode(state, z, obs):
            return nnx.merge(graphdef, state).decode(z, obs)

        @jax.jit
        def assoc(state, obs, goals):
            m = nnx.merge(graphdef, state)
            n = goals.shape[0]
            mean, _ = m.encode(jnp.broadcast_to(obs, goals.shape), goals)
            feats = jnp.broadcast_to(m.obs_features(obs), (n, m.decoder_net.features))
            return m.decode_features(mean, feats)[0][:, 2]

        r = {"decoder": timeit(lambda: jax.block_until_ready(decode(state, z, obs)), args.reps)}
        for n, nd in nodes.items():
            r[f"assoc {n}"] = timeit(
                lambda nd=nd: jax.block_until_ready(assoc(state, obs, nd)), max(1, args.reps // 2)
            )
        rows.append((f"jax jit ({jax.devices()[0].platform})", r))
    keys = list(rows[0][1])
    print(f"{'ms per call':<18s}" + "".join(f"{k:>14s}" for k in keys))
    for label, r in rows:
        print(
            f"{label:<18s}" + "".join(f"{r[k]:>14.1f}" if k in r else f"{'-':>14s}" for k in keys)
        )


if __name__ == "__main__":
    main()
