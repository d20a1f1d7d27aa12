"""BatchNorm + ReLU6 forward and backward alone, over every BN layer of the paper-size MobileNet.

Why: on the H100 the train step's reductions (BatchNorm's statistics and gradients) took 4.46 of
11.9 ms of kernel time at batch 128 (docs/BENCHMARKS.md run 5). This times just those layers,
at their shapes in one MobileNet at 160x120, in bf16, for each RECON_BATCHNORM form:

  flax      the statistics and normalisation written out and differentiated by JAX (what
            nnx.BatchNorm + relu6 computes in training mode)
  fused     the hand-written gradient (recon_jax/models/fused_bn.py)
  fuseddot  the same with every per-channel sum as a ones-vector matmul
  pallas    the same with the per-channel sums as Pallas kernels (recon_jax/models/pallas_bn.py)

and reports milliseconds and the bandwidth of a floor of 8 passes over each activation (forward:
read x twice, write the output; backward: read the cotangent and x twice each, write dx), so
the achieved fraction of the GPU's bandwidth says how far each form is from a fused kernel.
Each step returns the layers' outputs and their gradients (since 2026-12-24: runs 12 and 15
timed gradients alone, which let fused and pallas skip writing their outputs).

    python experiments/bench_bn.py --batch-sizes 128,512 --modes flax,fused,pallas --out bn.json
"""

from __future__ import annotations

import argparse
import json
import os
import time


def layer_shapes(height: int, width_px: int, width: float = 1.0):
    """(H, W, C) of every BatchNorm input of one MobileNet v1 (stem, then depthwise and
    pointwise of each block), SAME padding."""
    from recon_jax.models.mobilenet import MOBILENET_V1_BLOCKS, STEM_CHANNELS, scaled

    c = scaled(STEM_CHANNELS, width)
    h, w = -(-height // 2), -(-width_px // 2)
    shapes = [(h, w, c)]
    for cout_full, stride in MOBILENET_V1_BLOCKS:
        h, w = -(-h // stride), -(-w // stride)
        shapes.append((h, w, c))
        c = scaled(cout_full, width)
        shapes.append((h, w, c))
    return shapes


def autodiff_bn_relu6(x, scale, bias, epsilon=1e-5):
    """relu6(batch norm) as flax computes it in training mode (statistics in float32,
    E[x^2] - E[x]^2), for JAX to differentiate."""
    import jax
    import jax.numpy as jnp

    x32 = x.astype(jnp.float32)
    axes = tuple(range(x.ndim - 1))
    mean = jnp.mean(x32, axes)
    var = jnp.maximum(0.0, jnp.mean(jnp.square(x32), axes) - jnp.square(mean))
    y = (x32 - mean) * jax.lax.rsqrt(var + epsilon) * scale + bias
    return jnp.clip(y, 0.0, 6.0).astype(x.dtype)


def make_step(mode: str, batch: int, shapes):
    """The jitted forward+backward over every BN+ReLU6 layer, and its arguments (xs, params, gs)."""
    import jax
    import jax.numpy as jnp

    from recon_jax.models import fused_bn

    os.environ["RECON_BATCHNORM"] = "fused" if mode == "flax" else mode
    if mode == "flax":
        layer = autodiff_bn_relu6
    else:
        layer = lambda x, s, b: fused_bn.batchnorm_relu6(x, s, b)[0]  # noqa: E731
    keys = jax.random.split(jax.random.key(0), 2 * len(shapes))
    xs = [
        (1.0 + jax.random.normal(keys[2 * i], (batch, *s))).astype(jnp.bfloat16)
        for i, s in enumerate(shapes)
    ]
    gs = [
        jax.random.normal(keys[2 * i + 1], (batch, *s), jnp.bfloat16) for i, s in enumerate(shapes)
    ]
    params = [(jnp.ones(s[-1]), jnp.full(s[-1], 0.5)) for s in shapes]

    # The cotangents are an argument, not closed over: a closed-over array is baked into the
    # executable as a constant (batch 512: 2.9 GB, which JAX's persistent cache refused to
    # write in run 12, "GpuExecutableProto ... must be smaller than 2GiB").
    def forward(xs, params):
        return [layer(x, sc, b) for x, (sc, b) in zip(xs, params, strict=True)]

    # The outputs are returned with the gradients, as in a train step where they feed the next
    # layer. Gradients alone (jax.grad of a dot with the cotangents, runs 12 and 15) let XLA drop
    # the normalise + ReLU6 + output write of fused and pallas, whose hand-written backward does
    # not read the output: their forward was the statistics pass alone, flax's was whole.
    def step(xs, params, gs):
        outs, vjp = jax.vjp(forward, xs, params)
        return outs, vjp(gs)

    return jax.jit(step), (xs, params, gs)


def measure(mode: str, batch: int, shapes, steps: int):
    import jax

    step, (xs, params, gs) = make_step(mode, batch, shapes)
    t0 = time.perf_counter()
    jax.block_until_ready(step(xs, params, gs))
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(steps):
        out = step(xs, params, gs)
    jax.block_until_ready(out)
    ms = (time.perf_counter() - t0) / steps * 1e3
    elements = sum(batch * h * w * c for h, w, c in shapes)
    floor_bytes = 8 * 2 * elements  # 8 passes over bf16 activations (module doc)
    return {
        "mode": mode,
        "batch": batch,
        "layers": len(shapes),
        "ms": ms,
        "compile_s": compile_s,
        "floor_bytes": floor_bytes,
        "floor_bandwidth_tbs": floor_bytes / (ms * 1e-3) / 1e12,
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--batch-sizes", default="128,512")
    ap.add_argument("--modes", default="flax,fused,fuseddot")
    ap.add_argument("--image-size", default="160x120")
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--out", help="write the rows as JSON here")
    args = ap.parse_args(argv)
    import jax

    from recon_jax.config import parse_image_size

    w, h = parse_image_size(args.image_size)
    dev = jax.devices()[0]
    print(f"device: {dev.platform} {getattr(dev, 'device_kind', '')}  jax {jax.__version__}")
    shapes = layer_shapes(h, w)
    rows = []
    for batch in [int(b) for b in args.batch_sizes.split(",")]:
        for mode in args.modes.split(","):
            r = measure(mode, batch, shapes, args.steps)
            r["device"] = getattr(dev, "device_kind", dev.platform)
            rows.append(r)
            print(
                f"batch {batch:4d} {mode:9s}: {r['ms']:8.2f} ms for {r['layers']} BN+ReLU6 layers "
                f"fwd+bwd, {r['floor_bandwidth_tbs']:.3f} TB/s of the 8-pass floor "
                f"(compile {r['compile_s']:.1f} s)",
                flush=True,
            )
            if args.out:
                with open(args.out, "w") as f:
                    json.dump(rows, f, indent=1)
    return rows


if __name__ == "__main__":
    main()
