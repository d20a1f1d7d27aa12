"""The 13 depthwise 3x3 layers of one paper-size MobileNet alone: forward and backward, and the
weight gradient alone, for each way the bf16 step can compute them (issue #7).

Why: on an H200 at batch 512 the depthwise layers' cuDNN kernels were ~6.3 ms of 25.3 ms of
kernel time in the bf16 train step, the float32 weight gradient and the copies it needs ~3.9 ms
of that (docs/BENCHMARKS.md run 18). This times just those layers, at their shapes in one
MobileNet at 160x120 (the train step has two MobileNets, 26 layers):

  full      y = depthwise(x, k) and (dx, dk) from a cotangent, per RECON_DEPTHWISE mode
            (mixed: cuDNN's float32 wgrad over float32 copies; mixedtaps: 9 tap sums in XLA;
            mixedpallas: the Pallas kernel of recon_jax/models/pallas_depthwise.py; pallas: the
            forward as a kernel too, which also sums y for BatchNorm (work the others skip
            here); conv32: all float32), outputs and both gradients returned
  wgrad     the weight gradient alone from bf16 x and dy: conv32 (cuDNN, converting first),
            taps, pallas
  forward   y and BatchNorm's per-channel sum(y), sum(y^2): cudnn (the bf16 grouped conv,
            then pallas_bn.channel_stats reading y again) against pallas (one kernel,
            pallas_depthwise.pallas_depthwise_forward)

and reports milliseconds and bandwidth against a floor: for `full` one read of x and one write
of y forward, one read of dy and of x and one write of dx backward (5 passes); for `wgrad` one
read of x and of dy (2 passes); for `forward` one read of x and one write of y. Each form is
checked against the first of its part (cuDNN's): the largest difference relative to the
largest entry, printed.

    python experiments/bench_depthwise.py --batch-sizes 512 --out depthwise.json
"""

from __future__ import annotations

import argparse
import json
import os
import time

FULL_MODES = ("mixed", "mixedtaps", "mixedpallas", "pallas", "conv32")
WEIGHT_GRADS = ("conv32", "taps", "pallas")
FORWARDS = ("cudnn", "pallas")


def depthwise_shapes(height: int, width_px: int, width: float = 1.0):
    """(H, W, C, stride) of the input of every depthwise layer of one MobileNet v1."""
    from recon_jax.models.mobilenet import MOBILENET_V1_BLOCKS, STEM_CHANNELS, scaled

    c = scaled(STEM_CHANNELS, width)
    h, w = -(-height // 2), -(-width_px // 2)
    shapes = []
    for cout_full, stride in MOBILENET_V1_BLOCKS:
        shapes.append((h, w, c, stride))
        h, w = -(-h // stride), -(-w // stride)
        c = scaled(cout_full, width)
    return shapes


def _arrays(batch, shapes):
    import jax
    import jax.numpy as jnp

    keys = jax.random.split(jax.random.key(0), 3 * len(shapes))
    xs, ks, dys = [], [], []
    for i, (h, w, c, s) in enumerate(shapes):
        xs.append(jax.random.normal(keys[3 * i], (batch, h, w, c), jnp.bfloat16))
        ks.append(0.3 * jax.random.normal(keys[3 * i + 1], (3, 3, 1, c)))
        dys.append(
            jax.random.normal(keys[3 * i + 2], (batch, -(-h // s), -(-w // s), c), jnp.bfloat16)
        )
    return xs, ks, dys


def make_full(mode: str, shapes):
    import jax
    import jax.numpy as jnp

    from recon_jax.models import depthwise

    def layer(x, k, s):
        if mode == "conv32":
            y = depthwise.grouped_conv(x.astype(jnp.float32), k, (s, s))
            return y.astype(x.dtype)
        if mode == "pallas":
            # y only: the sums' cotangents are zero here (BatchNorm is not in this benchmark)
            return depthwise.pallas_depthwise_with_sums(x, k, s)[0]
        return depthwise.mixed_depthwise(x, k, (s, s), depthwise.MIXED_WEIGHT_GRADS[mode])

    def forward(xs, ks):
        return [layer(x, k, s) for x, k, (*_, s) in zip(xs, ks, shapes, strict=True)]

    def step(xs, ks, dys):
        outs, vjp = jax.vjp(forward, xs, ks)
        return outs, vjp(dys)

    return jax.jit(step)


def make_wgrad(kind: str, shapes):
    import jax
    import jax.numpy as jnp

    from recon_jax.models import depthwise, pallas_depthwise

    def one(x, dy, s):
        if kind == "conv32":
            zero = jnp.zeros((3, 3, 1, x.shape[-1]), jnp.float32)
            _, vjp = jax.vjp(
                lambda k: depthwise.grouped_conv(x.astype(jnp.float32), k, (s, s)), zero
            )
            return vjp(dy.astype(jnp.float32))[0]
        if kind == "pallas" and pallas_depthwise.blocks(dy.shape[2], x.shape[-1]) is not None:
            return pallas_depthwise.pallas_weight_grad(x, dy, (3, 3), s)
        return pallas_depthwise.tap_sums_weight_grad(x, dy, (3, 3), s)

    def grads(xs, dys):
        return [one(x, dy, s) for x, dy, (*_, s) in zip(xs, dys, shapes, strict=True)]

    return jax.jit(grads)


def make_forward(kind: str, shapes):
    import jax

    from recon_jax.models import depthwise, pallas_bn, pallas_depthwise

    def one(x, k, s):
        out_width = -(-x.shape[2] // s)
        if kind == "pallas" and pallas_depthwise.blocks(out_width, x.shape[-1]) is not None:
            return pallas_depthwise.pallas_depthwise_forward(x, k, s)
        y = depthwise.grouped_conv(x, k.astype(x.dtype), (s, s))
        return (y, *pallas_bn.channel_stats(y))

    def forward(xs, ks):
        return [one(x, k, s) for x, k, (*_, s) in zip(xs, ks, shapes, strict=True)]

    return jax.jit(forward)


def _time(fn, args, steps):
    import jax

    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(steps):
        out = fn(*args)
    jax.block_until_ready(out)
    return (time.perf_counter() - t0) / steps * 1e3, compile_s, out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--batch-sizes", default="128,512")
    ap.add_argument("--image-size", default="160x120")
    ap.add_argument("--width", type=float, default=1.0)
    ap.add_argument(
        "--layers", default="", help="indices of the layers to time, e.g. 0,1,11 (default all)"
    )
    ap.add_argument("--full-modes", default=",".join(FULL_MODES))
    ap.add_argument("--weight-grads", default=",".join(WEIGHT_GRADS))
    ap.add_argument("--forwards", default=",".join(FORWARDS))
    ap.add_argument(
        "--tiles", default="",
        help="semicolon-separated RECON_PALLAS_DW_TILES values (C,R,W[,K]: channels a tile, output "
        "rows a program, warps, columns a tile or 0 for whole rows) to time each Pallas form "
        "with; empty: the defaults",
    )  # fmt: skip
    ap.add_argument(
        "--walks", default="",
        help="comma-separated RECON_PALLAS_DW_WALK values (rows, stream) to time each Pallas "
        "form and tiling with; empty: the default",
    )  # fmt: skip
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--out", help="write the rows as JSON here")
    args = ap.parse_args(argv)
    import jax
    import jax.numpy as jnp

    from recon_jax.config import parse_image_size

    w, h = parse_image_size(args.image_size)
    dev = jax.devices()[0]
    kind = getattr(dev, "device_kind", dev.platform)
    print(f"device: {dev.platform} {kind}  jax {jax.__version__}", flush=True)
    shapes = depthwise_shapes(h, w, args.width)
    if args.layers:
        shapes = [shapes[int(i)] for i in args.layers.split(",")]
    rows = []

    def record(row):
        row["device"] = kind
        rows.append(row)
        if args.out:
            with open(args.out, "w") as f:
                json.dump(rows, f, indent=1)

    tile_choices = [t for t in args.tiles.split(";") if t] or [""]
    walk_choices = [w for w in args.walks.split(",") if w] or [""]

    def variants(names):
        """(label, name) per form, the Pallas ones once per walk and tiling (set in the
        environment, read when the form is traced)."""
        for name in [m for m in names.split(",") if m]:
            pallas = name == "pallas"
            for walk in walk_choices if pallas else [""]:
                for tiles in tile_choices if pallas else [""]:
                    for key, value in (("RECON_PALLAS_DW_TILES", tiles),
                                       ("RECON_PALLAS_DW_WALK", walk)):  # fmt: skip
                        if value:
                            os.environ[key] = value
                        else:
                            os.environ.pop(key, None)
                    label = name + (f"/{walk}" if walk else "") + (f"@{tiles}" if tiles else "")
                    yield label, name

    def rel_diff(out, reference):
        """Largest |out - reference| over each array's largest |reference| entry."""
        return max(
            float(jnp.max(jnp.abs(a.astype(jnp.float32) - b.astype(jnp.float32)))
                  / jnp.max(jnp.abs(b.astype(jnp.float32))))
            for a, b in zip(jax.tree.leaves(out), jax.tree.leaves(reference), strict=True)
        )  # fmt: skip

    def time_part(part, forms, make, arrays, batch, floor, what, check=True):
        """Times each (label, form) of one part, records its row and prints it; with check,
        each result is compared with the part's first."""
        reference = None
        for label, form in forms:
            ms, compile_s, out = _time(make(form, shapes), arrays, args.steps)
            bandwidth = floor / (ms * 1e-3) / 1e12
            row = {"part": part, "mode": label, "batch": batch, "ms": ms,
                   "compile_s": compile_s, "floor_bytes": floor,
                   "floor_bandwidth_tbs": bandwidth}  # fmt: skip
            diff = ""
            if check:
                reference = out if reference is None else reference
                row["max_rel_diff_vs_first"] = rel_diff(out, reference)
                diff = f", rel. diff {row['max_rel_diff_vs_first']:.1e}"
            record(row)
            print(
                f"batch {batch:4d} {part:7s} {label:11s}: {ms:7.2f} ms for {len(shapes)} "
                f"layers {what}, {bandwidth:.3f} TB/s of the floor{diff} (compile "
                f"{compile_s:.1f} s)",
                flush=True,
            )

    def full_modes():
        os.environ.pop("RECON_PALLAS_DW_TILES", None)
        os.environ.pop("RECON_PALLAS_DW_WALK", None)
        for mode in [m for m in args.full_modes.split(",") if m]:
            os.environ["RECON_DEPTHWISE"] = mode
            yield mode, mode

    for batch in [int(b) for b in args.batch_sizes.split(",")]:
        xs, ks, dys = _arrays(batch, shapes)
        x_bytes = sum(x.size * 2 for x in xs)
        y_bytes = sum(dy.size * 2 for dy in dys)
        two_pass, five_pass = x_bytes + y_bytes, 3 * x_bytes + 2 * y_bytes
        time_part("wgrad", variants(args.weight_grads), make_wgrad, (xs, dys), batch, two_pass,
                  "(weight gradient, 2-pass floor)")  # fmt: skip
        time_part("forward", variants(args.forwards), make_forward, (xs, ks), batch, two_pass,
                  "with BN sums (2-pass floor)")  # fmt: skip
        time_part("full", full_modes(), make_full, (xs, ks, dys), batch, five_pass,
                  "fwd+bwd (5-pass floor)", check=False)  # fmt: skip
    return rows


if __name__ == "__main__":
    main()
