"""Train-step throughput of the latent goal model (samples/s), and of the input pipeline.

Paper config on an accelerator (160x120, width 1.0, batch 128 and larger, f32 and bf16):
    python experiments/bench_train.py --batch-sizes 128,256,512 --dtypes f32,bf16 --out bench.json
Small smoke run on CPU (~1 min on 2 cores):
    python experiments/bench_train.py --image-size 64x48 --width 0.25 --batch-sizes 8 --steps 3
Input pipeline (samples/s per CPU core of `recon_jax.data.pipeline`) when --data is given.
Side by side with the PyTorch reference (experiments/torch_reference.py: torch.compile,
channels_last, fused Adam, bf16 autocast) in the same run, on the same GPU, with --torch; the
ratio JAX / PyTorch is printed per (dtype, batch):
    python experiments/bench_train.py --batch-sizes 128,512 --dtypes f32,bf16 --torch

Random uint8 batches are placed on the devices once, so the step timing excludes input. Reported
time is the mean of --steps steps after --warmup steps (the first includes compilation), with the
state donated as in training. Prints jax.devices()[0].device_kind; --out writes the results JSON.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import platform
import time

# The model's forms a configuration picks: (row key, flag, environment variable the model
# reads when the step is traced, the flag's help after "comma-separated VARIABLE choices").
FORMS = (
    ("depthwise", "--depthwise", "RECON_DEPTHWISE",
     "auto (shift on CPU; elsewhere conv in f32; in bf16 pallas when training at batch >= 512 on "
     "one GPU, else mixed) | conv (grouped conv, cuDNN on GPU) | conv32 (the grouped conv in "
     "float32) | mixed (bf16 grouped conv, float32 weight gradient by cuDNN) | mixedtaps (its "
     "weight gradient as 9 tap sums in XLA) | mixedpallas (as a Pallas kernel) | pallas (the "
     "forward as a Pallas kernel too, with BatchNorm's sums) | shift (shifted slices)"),
    ("pointwise", "--pointwise", "RECON_POINTWISE",
     "auto (conv on CPU, dot elsewhere) | conv | dot (1x1 convs as matmuls)"),
    ("batchnorm", "--batchnorm", "RECON_BATCHNORM",
     "auto (pallas for bf16 on one GPU, else flax) | flax (nnx.BatchNorm + relu6, autodiff) | "
     "fused (recon_jax/models/fused_bn.py: hand-written gradient) | fuseddot (the same, channel "
     "sums as matmuls) | pallas (the same, channel sums as Pallas kernels: "
     "recon_jax/models/pallas_bn.py)"),
    ("stem", "--stem", "RECON_STEM",
     "auto | conv | pad8 (input channels padded to 8) | patches (im2col matmul); "
     "recon_jax/models/stem.py"),
    ("depthwise_dgrad", "--dw-dgrad", "RECON_DEPTHWISE_DGRAD",
     "auto | conv (cuDNN's transposed grouped conv) | dilated (zero-dilated dy in one XLA loop) "
     "| pallas (recon_jax/models/pallas_dgrad.py) for the strided depthwise layers' input "
     "gradient"),
)  # fmt: skip


def bench_step(model_cfg, batch, bf16, steps, warmup, forms=None, profile_steps=0):
    """forms: row key of FORMS -> its choice ("auto" where missing), set in the environment for
    this configuration; the model reads them when the step is traced, so each configuration
    compiles its own choice. profile_steps > 0: after the timing, trace that many more steps
    with jax.profiler and summarize the device's kernels (trace_summary.py)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from recon_jax import train_state as ts
    from recon_jax.config import TrainConfig
    from recon_jax.models import depthwise, stem

    forms = {key: (forms or {}).get(key, "auto") for key, *_ in FORMS}
    for key, _, variable, _ in FORMS:
        os.environ[variable] = forms[key]
    train_cfg = TrainConfig(batch_size=batch, bf16=bf16)
    mesh = ts.data_mesh()
    jitted = ts.make_train_step(train_cfg, mesh)
    state = ts.replicate_state(ts.init_train_state(model_cfg, train_cfg), mesh)
    rng = np.random.default_rng(0)
    h, w, _ = model_cfg.image_shape
    local = {
        "obs": rng.integers(0, 256, (batch, h, w, 3), dtype=np.uint8),
        "goal": rng.integers(0, 256, (batch, h, w, 3), dtype=np.uint8),
        "action": rng.normal(size=(batch, 2)).astype(np.float32),
        "distance": rng.integers(0, 20, batch).astype(np.float32),
    }
    data = ts.global_batch(local, mesh)
    beta = jnp.float32(1.0)
    trace = []  # every step's metrics, kept on the device (no sync inside the timed loop)
    t0 = time.perf_counter()
    # Compiled once, ahead of time, so XLA's own counts of the optimized program (FLOPs, bytes
    # accessed, buffer sizes) come with the same executable that is timed.
    step = jitted.lower(state, data, beta).compile()
    compile_s = time.perf_counter() - t0
    cost, memory = _program_stats(step)
    for _ in range(warmup):
        state, metrics = step(state, data, beta)
        trace.append(metrics)
    jax.block_until_ready(metrics)
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(steps):
        state, metrics = step(state, data, beta)
        trace.append(metrics)
    jax.block_until_ready((state, metrics))
    per_step = (time.perf_counter() - t0) / steps
    profile = None
    if profile_steps:
        import tempfile

        import trace_summary

        try:  # a profiler failure (e.g. no CUPTI) is recorded; the timing above is kept
            with tempfile.TemporaryDirectory() as log_dir:
                with jax.profiler.trace(log_dir):
                    t1 = time.perf_counter()
                    for _ in range(profile_steps):
                        state, metrics = step(state, data, beta)
                    jax.block_until_ready((state, metrics))
                    traced_s = time.perf_counter() - t1
                xspace = trace_summary.load(log_dir)
                profile = trace_summary.summarize(xspace, profile_steps, traced_s)
        except Exception as e:
            profile = {"error": f"{type(e).__name__}: {e}", "device_planes": 0}
    # Per-step scalars, to see when and in which term a non-finite value first appears.
    trace = {k: [float(m[k]) for m in trace] for k in trace[0] if np.ndim(trace[0][k]) == 0}
    bad = [i for i, v in enumerate(trace.get("loss", [])) if not np.isfinite(v)]
    return {
        "batch_size": batch,
        "dtype": "bf16" if bf16 else "f32",
        **forms,
        # what "auto" chose for the training step's depthwise layers at this batch
        "depthwise_resolved": depthwise.depthwise_mode(
            jnp.bfloat16 if bf16 else jnp.float32, batch, training=True
        ),
        "stem_resolved": stem.stem_mode(),
        "step_s": per_step,
        "samples_per_s": batch / per_step,
        "warmup_s": first,
        "compile_s": compile_s,
        "xla_flops": cost.get("flops"),
        "xla_bytes_accessed": cost.get("bytes accessed"),
        "achieved_tflops": _per_s(cost.get("flops"), per_step, 1e12),
        "achieved_tb_per_s": _per_s(cost.get("bytes accessed"), per_step, 1e12),
        **memory,
        "loss": float(metrics["loss"]),
        "first_nonfinite_step": bad[0] if bad else None,
        "trace": trace,
        "profile": profile,
    }


def _per_s(amount, seconds, unit):
    return None if amount is None else amount / seconds / unit


def _program_stats(compiled):
    """(XLA cost analysis dict, {buffer sizes in bytes}) of a compiled executable. The cost
    analysis is XLA's static estimate over the optimized HLO: FLOPs of every op (convolutions
    and dots dominate) and the bytes each fusion reads and writes, so bytes / step time is the
    bandwidth the program would need if nothing stayed in cache."""
    try:
        cost = compiled.cost_analysis()
        cost = (cost[0] if cost else {}) if isinstance(cost, (list, tuple)) else dict(cost or {})
    except Exception:  # not every backend implements it
        cost = {}
    memory = {}
    try:
        m = compiled.memory_analysis()
        for name in ("argument", "output", "temp", "alias", "generated_code"):
            memory[f"{name}_bytes"] = int(getattr(m, f"{name}_size_in_bytes"))
    except Exception:
        pass
    return cost, memory


def measure_ceilings():
    """Device-to-device copy bandwidth (bytes read + written) and a large matmul's FLOP/s, bf16
    and f32, on this device: the two roofs the train step is compared against."""
    import jax
    import jax.numpy as jnp

    def timed(fn, *args, reps=10):
        jax.block_until_ready(fn(*args))
        t0 = time.perf_counter()
        for _ in range(reps):
            out = fn(*args)
        jax.block_until_ready(out)
        return (time.perf_counter() - t0) / reps

    on_cpu = jax.default_backend() == "cpu"
    n_copy = (1 << 24) if on_cpu else (1 << 30)  # 64 MiB / 4 GiB of float32
    # Donated and chained, so each call reuses its input's buffer: an undonated copy allocates a
    # fresh 4 GiB output per call, which measured allocation, not bandwidth (0.55 TB/s on an
    # H100, BENCHMARKS.md run 4).
    scale = jax.jit(lambda a: a * 1.0001, donate_argnums=0)
    x = jax.block_until_ready(scale(jax.random.normal(jax.random.key(0), (n_copy,), jnp.float32)))
    reps = 10
    t0 = time.perf_counter()
    for _ in range(reps):
        x = scale(x)
    jax.block_until_ready(x)
    out = {"copy_tb_per_s": 2 * 4 * n_copy * reps / (time.perf_counter() - t0) / 1e12}
    n = 1024 if on_cpu else 8192
    for name, dt in (("bf16", jnp.bfloat16), ("f32", jnp.float32)):
        a = jax.random.normal(jax.random.key(1), (n, n), dt)
        b = jax.random.normal(jax.random.key(2), (n, n), dt)
        t = timed(jax.jit(lambda a, b: a @ b), a, b)
        out[f"matmul_{name}_tflops"] = 2 * n**3 / t / 1e12
    return out


def bench_pipeline(data_dir, model_cfg, batch, num_workers, batches):
    """Samples/s of the grain pipeline (decode + resize + relabel) and per CPU core used."""
    from recon_jax.config import TrainConfig
    from recon_jax.data import pipeline

    train_cfg = TrainConfig(batch_size=batch, num_workers=num_workers)
    out = pipeline.build_iterator(data_dir, model_cfg, train_cfg, num_workers=num_workers)
    it = out[0] if isinstance(out, tuple) else out
    next(it)  # opening files, starting workers
    t0 = time.perf_counter()
    for _ in range(batches):
        next(it)
    elapsed = time.perf_counter() - t0
    if hasattr(it, "close"):
        it.close()
    cores = max(1, num_workers) if num_workers else 1
    sps = batches * batch / elapsed
    return {
        "batch_size": batch,
        "num_workers": num_workers,
        "samples_per_s": sps,
        "samples_per_s_per_core": sps / cores,
    }


def _bench_in_subprocess(args, dtype: str, batch: int, forms: dict) -> dict:
    """bench_step's row for one configuration, timed by this script in a fresh process."""
    import subprocess
    import sys
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "row.json")
        argv = [
            sys.executable, "-u", os.path.abspath(__file__), "--batch-sizes", str(batch),
            "--dtypes", dtype, "--steps", str(args.steps), "--warmup", str(args.warmup),
            "--image-size", args.image_size, "--width", str(args.width),
            "--blocks", str(args.blocks), "--profile-steps", str(args.profile_steps),
            "--out", out,
        ]  # fmt: skip
        for key, flag, *_ in FORMS:
            argv += [flag, forms[key]]
        done = subprocess.run(argv, stdout=subprocess.DEVNULL)
        if done.returncode != 0 or not os.path.exists(out):
            raise SystemExit(f"bench_train: the isolated run of {forms} failed ({done.returncode})")
        with open(out) as f:
            return json.load(f)["train_step"][0]


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batch-sizes", default="128,256,512")
    p.add_argument("--dtypes", default="f32,bf16")
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--image-size", default="160x120")
    p.add_argument("--width", type=float, default=1.0)
    p.add_argument(
        "--blocks", type=int, default=13,
        help="MobileNet blocks kept (ModelConfig.blocks; 13 = the paper's, which --torch needs)",
    )  # fmt: skip
    p.add_argument("--data", help="also time the input pipeline over this RECON-layout dir")
    p.add_argument("--workers", default="0", help="grain worker counts for --data, e.g. 0,4,8")
    p.add_argument("--pipeline-batches", type=int, default=20)
    p.add_argument("--out", help="write results JSON here")
    p.add_argument("--torch", action="store_true", help="also run the PyTorch reference (CUDA)")
    p.add_argument(
        "--torch-modes", default="default",
        help="torch.compile modes for the reference, e.g. default,reduce-overhead (CUDA graphs); "
        "the fastest is the reference the ratio is taken against",
    )  # fmt: skip
    for key, flag, variable, choices in FORMS:
        p.add_argument(
            flag, dest=key, default="auto", help=f"comma-separated {variable} choices: {choices}"
        )
    p.add_argument(
        "--profile-steps", type=int, default=0,
        help="trace this many extra steps per configuration and print where device time goes",
    )  # fmt: skip
    p.add_argument(
        "--isolate", action="store_true",
        help="time each configuration in a process of its own (at batch 128 on one H100 the "
        "first configuration of a process ran 1.3x the later ones, whatever it was: run 21)",
    )  # fmt: skip
    p.add_argument("--ceilings", action="store_true", help="also measure copy and matmul roofs")
    args = p.parse_args(argv)

    import jax

    from recon_jax.config import ModelConfig, parse_image_size
    from recon_jax.models.goal_model import count_params

    w, h = parse_image_size(args.image_size)
    if args.torch and args.blocks != 13:
        raise SystemExit("bench_train: --torch times the paper's 13-block model; drop --blocks")
    model_cfg = ModelConfig(image_width=w, image_height=h, width=args.width, blocks=args.blocks)
    kind = jax.devices()[0].device_kind
    print(f"device: {kind} x{jax.device_count()}  jax {jax.__version__}  {args.image_size}")
    from flax import nnx

    from recon_jax.models.goal_model import LatentGoalModel

    n_params = count_params(nnx.eval_shape(lambda: LatentGoalModel(model_cfg, rngs=nnx.Rngs(0))))
    from recon_jax.models.mobilenet import multiply_adds

    # Analytic FLOPs of one training sample: forward of both MobileNets (encoder on the
    # 6-channel pair, decoder on o_t) x 3 (backward = input and weight gradients).
    flop_per_sample = 3 * 2 * sum(multiply_adds(c, h, w, args.width, args.blocks) for c in (6, 3))
    results = {
        "device_kind": kind,
        "device_count": jax.device_count(),
        "jax": jax.__version__,
        "host": platform.node(),
        "cpu_count": os.cpu_count(),
        # XLA's own options change what the same program compiles to (gpu_benchmarks.sh xlafusion)
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "bn_fold": os.environ.get("RECON_BN_FOLD", "0"),  # models/bn_fold.py
        # the Pallas depthwise kernels' tiles (models/pallas_depthwise.py tiling)
        "pallas_dw_tiles": os.environ.get("RECON_PALLAS_DW_TILES", ""),
        "pallas_dw_cols": os.environ.get("RECON_PALLAS_DW_COLS", ""),
        "pallas_dw_walk": os.environ.get("RECON_PALLAS_DW_WALK", ""),
        "image_size": args.image_size,
        "width": args.width,
        "blocks": args.blocks,
        "params": n_params,
        "train_gflop_per_sample": flop_per_sample / 1e9,
        "train_step": [],
        "pipeline": [],
    }

    def save():  # after every configuration, so a run cut by a time limit keeps what it measured
        if args.out:
            with open(args.out, "w") as f:
                json.dump(results, f, indent=2)

    if args.ceilings:
        results["ceilings"] = measure_ceilings()
        c = results["ceilings"]
        mm = f"{c['matmul_bf16_tflops']:.0f} / f32 {c['matmul_f32_tflops']:.0f}"
        print(f"ceilings: copy {c['copy_tb_per_s']:.2f} TB/s, matmul bf16 {mm} TFLOP/s")
        save()
    for dtype in args.dtypes.split(","):
        for batch in (int(b) for b in args.batch_sizes.split(",")):
            group = []
            keys = [key for key, *_ in FORMS]
            for values in itertools.product(*(getattr(args, key).split(",") for key in keys)):
                forms = dict(zip(keys, values, strict=True))
                if args.isolate:
                    r = _bench_in_subprocess(args, dtype, batch, forms)
                else:
                    r = bench_step(
                        model_cfg, batch, dtype == "bf16", args.steps, args.warmup, forms,
                        args.profile_steps,
                    )  # fmt: skip
                r["analytic_tflops"] = r["samples_per_s"] * flop_per_sample / 1e12
                results["train_step"].append(r)
                group.append(r)
                save()
                bad = r["first_nonfinite_step"]
                roof = ""
                if r["achieved_tflops"] is not None:
                    roof = (f", XLA counts {r['achieved_tflops']:.3g} TFLOP/s "
                            f"{r['achieved_tb_per_s']:.3g} TB/s")  # fmt: skip
                print(
                    f"train {r['dtype']:4s} batch {batch:5d} depthwise {forms['depthwise']:6s} "
                    + (f"(= {r['depthwise_resolved']}) " if forms["depthwise"] == "auto" else "")
                    + f"pointwise {forms['pointwise']:4s} bn {forms['batchnorm']:5s} "
                    f"stem {forms['stem']} dgrad {forms['depthwise_dgrad']}: "
                    f"{r['samples_per_s']:10.1f} samples/s ({1e3 * r['step_s']:.2f} ms/step, "
                    f"compile {r['compile_s']:.1f} s, {r['analytic_tflops']:.3g} TFLOP/s{roof}); "
                    f"loss {r['loss']:.3g}"
                    + (f", NON-FINITE from step {bad}" if bad is not None else ""),
                    flush=True,
                )
                if r["profile"] is not None:
                    import trace_summary

                    print(trace_summary.format_summary(r["profile"]), flush=True)
            if args.torch:
                import sys

                sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
                import torch_reference

                torch_runs = {}
                for mode in args.torch_modes.split(","):
                    try:
                        torch_runs[mode] = torch_reference.benchmark(
                            batch, h, w, width=args.width, bf16=dtype == "bf16",
                            steps=args.steps, mode=None if mode == "default" else mode,
                        )  # fmt: skip
                    except Exception as e:  # a mode that fails to compile is recorded, not fatal
                        torch_runs[mode] = None
                        print(f"      torch mode {mode} failed: {type(e).__name__}: {e}")
                    if torch_runs[mode]:
                        print(f"      torch {dtype:4s} batch {batch:5d} mode {mode}: "
                              f"{torch_runs[mode]:10.1f} samples/s", flush=True)  # fmt: skip
                ok = {m: t for m, t in torch_runs.items() if t}
                if ok:
                    best = max(ok, key=ok.get)
                    for r in group:
                        r["torch_samples_per_s_by_mode"] = torch_runs
                        r["torch_samples_per_s"] = ok[best]
                        r["torch_mode"] = best
                        r["jax_over_torch"] = r["samples_per_s"] / ok[best]
                        name = "/".join(r[key] for key, *_ in FORMS)
                        print(f"      JAX {name} / PyTorch ({best}) = "
                              f"{r['jax_over_torch']:.2f}x")  # fmt: skip
                save()
    if args.data:
        batch = int(args.batch_sizes.split(",")[0])
        for workers in (int(x) for x in args.workers.split(",")):
            r = bench_pipeline(args.data, model_cfg, batch, workers, args.pipeline_batches)
            results["pipeline"].append(r)
            print(
                f"pipeline workers {workers}: {r['samples_per_s']:.1f} samples/s, "
                f"{r['samples_per_s_per_core']:.1f} per core"
            )
    save()
    return results


if __name__ == "__main__":
    main()
