"""Input-pipeline throughput: samples/s for 0, 1, 2 grain workers, with and without the cache.

    python experiments/bench_data.py [--dir DIR] [--batches 30] [--stored 640x480] [--model 160x120]

Without --dir it synthesises release-sized frames (640x480 JPEG, as the release stores) in a temp
folder. Prints one line per configuration: samples/s overall, per CPU core in use (workers +
the main process, capped at the machine's cores) and per CPU-second actually spent (the main
process, its grain read threads and the worker processes, from psutil over the timed batches):
the process count understates the cores used, since grain reads with 2 threads per process and
Pillow's decode releases the GIL, so samples per CPU-second is the per-core figure to trust.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import shutil
import tempfile
import time


def measure(data_dir, model_cfg, train_cfg, *, workers: int, use_cache: bool, batches: int):
    from recon_jax.data import pipeline

    it = pipeline.build_iterator(
        data_dir, model_cfg, train_cfg, seed=0, num_workers=workers, use_cache=use_cache
    )
    try:
        for _ in range(3):  # warm-up: worker start, file opens, first prefetch
            next(it)
        cpu0 = _cpu_seconds()
        start = time.perf_counter()
        for _ in range(batches):
            next(it)
        elapsed = time.perf_counter() - start
        cpu = _cpu_seconds() - cpu0
    finally:
        if hasattr(it, "close"):
            it.close()
    samples = batches * train_cfg.batch_size
    return samples / elapsed, (samples / cpu if cpu > 0 else float("nan"))


def _cpu_seconds() -> float:
    """User + system CPU seconds of this process and its live children (grain's workers)."""
    try:
        import psutil
    except ImportError:  # no psutil: the per-CPU-second figure is NaN
        return float("nan")
    me = psutil.Process()
    total = sum(me.cpu_times()[:2])
    for child in me.children(recursive=True):
        with contextlib.suppress(psutil.Error):  # a worker that exited meanwhile
            total += sum(child.cpu_times()[:2])
    return total


def main() -> None:
    from absl import flags

    flags.FLAGS.mark_as_parsed()  # grain workers read an absl flag (ecosystem.md 1)
    from recon_jax.config import ModelConfig, TrainConfig, parse_image_size
    from recon_jax.data import cache, synthetic

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dir", default=None)
    ap.add_argument("--batches", type=int, default=30)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--stored", default="640x480", help="WxH of synthesised JPEGs")
    ap.add_argument("--model", default="160x120", help="model resolution WxH")
    ap.add_argument("--workers", default="0,1,2")
    args = ap.parse_args()
    mw, mh = parse_image_size(args.model)
    model_cfg = ModelConfig(image_width=mw, image_height=mh)
    train_cfg = TrainConfig(batch_size=args.batch_size, val_fraction=0.1)
    tmp = None
    data_dir = args.dir
    if data_dir is None:
        tmp = tempfile.mkdtemp(prefix="bench_data_")
        sw, sh = (int(v) for v in args.stored.split("x"))
        synthetic.write_synthetic_dataset(
            tmp, sessions=4, files_per_session=3, num_steps=60, image_hw=(sh, sw)
        )
        data_dir = tmp
    cores = os.cpu_count() or 1
    try:
        for use_cache in (False, True):
            if use_cache:
                t = time.perf_counter()
                cache.write_cache(data_dir, (mh, mw))
                print(f"cache written in {time.perf_counter() - t:.1f} s")
            for workers in (int(w) for w in args.workers.split(",")):
                rate, per_cpu_s = measure(
                    data_dir,
                    model_cfg,
                    train_cfg,
                    workers=workers,
                    use_cache=use_cache,
                    batches=args.batches,
                )
                used = min(cores, workers + 1)
                print(
                    f"workers={workers} cache={'yes' if use_cache else 'no '} "
                    f"{rate:8.0f} samples/s  {rate / used:8.0f} samples/s/core ({used} core(s))  "
                    f"{per_cpu_s:8.0f} samples per CPU-second",
                    flush=True,
                )
    finally:
        if tmp:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
