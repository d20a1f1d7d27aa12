"""Where a jitted step's device time goes: a per-kernel summary of a `jax.profiler` trace.

    with jax.profiler.trace(log_dir):
        ... run `steps` steps, then block ...
    summary = trace_summary.summarize(trace_summary.load(log_dir), steps, wall_s)

Reads the XSpace the profiler wrote (`jax.profiler.ProfileData`, no TensorBoard needed) and
sums the kernels on the device's stream lines: time per kernel name and per class (cuDNN
convolution, GEMM, XLA fusion, copy), kernels per step, and how busy the device was. Busy time
is the union of kernel intervals over all streams, so wall minus busy is the time the GPU sat
idle between kernels: launch and host overhead, which is what CUDA graphs remove. On a CPU
trace there are no device planes and the summary says so (`device_planes` 0).
"""

from __future__ import annotations

import glob
import os
from collections import defaultdict

# Substrings of kernel names, first match wins; lower-cased names are matched.
KERNEL_CLASSES = (
    ("copy", ("memcpy", "memset", "copy")),
    # cuDNN convolutions are often "implicit_gemm" kernels: test them before GEMMs.
    ("convolution", ("conv", "fprop", "dgrad", "wgrad", "cudnn", "implicit")),
    ("gemm", ("gemm", "nvjet", "cublas", "cutlass", "triton", "xmma")),
    ("reduction", ("reduce", "reduction")),
    ("fusion", ("fusion", "loop_", "input_", "elementwise")),
)


# XLA's own kernels are named after their fusion (loop_convert_pad_fusion_7, input_reduce_...):
# classed by that before the library substrings, or "convert" would read as a convolution
# (it did until session 34: run 18's first summary counted two convert + pad fusions as such).
XLA_FUSION_PREFIXES = ("loop_", "input_", "fusion", "wrapped_")
# Pallas kernels are named after their Python function (models/pallas_bn.py,
# models/pallas_depthwise.py).
PALLAS_KERNELS = (
    "_stats_kernel",
    "_grad_kernel",
    "_depthwise_grad_kernel",
    "_depthwise_forward_kernel",
)


def kernel_class(name: str) -> str:
    low = name.lower()
    if low.startswith(XLA_FUSION_PREFIXES):
        return "reduction" if "reduce" in low else "fusion"
    if low.startswith(PALLAS_KERNELS):
        return "pallas"
    for cls, keys in KERNEL_CLASSES:
        if any(k in low for k in keys):
            return cls
    return "other"


def load(log_dir: str):
    """The newest .xplane.pb under log_dir as a jax.profiler.ProfileData."""
    from jax.profiler import ProfileData

    paths = sorted(glob.glob(os.path.join(log_dir, "**", "*.xplane.pb"), recursive=True))
    if not paths:
        raise FileNotFoundError(f"{log_dir}: no .xplane.pb written by jax.profiler.trace")
    return ProfileData.from_file(max(paths, key=os.path.getmtime))


def _union_ns(intervals):
    total, end = 0.0, None
    for start, stop in sorted(intervals):
        if end is None or start > end:
            total += stop - start
            end = stop
        elif stop > end:
            total += stop - end
            end = stop
    return total


def summarize(profile, steps: int, wall_s: float | None = None, top: int = 15) -> dict:
    """Kernel time per step by name and class. profile: ProfileData; steps: the steps traced;
    wall_s: their wall time (for the busy fraction)."""
    by_name = defaultdict(lambda: [0.0, 0])  # name -> [ns, count]
    intervals = []
    planes = 0
    for plane in profile.planes:
        if not plane.name.startswith("/device:"):
            continue
        planes += 1
        for line in plane.lines:
            # Kernels sit on "Stream #N" lines; "XLA Ops" / "XLA Modules" repeat them by HLO op.
            if not line.name.startswith("Stream"):
                continue
            for ev in line.events:
                entry = by_name[ev.name]
                entry[0] += ev.duration_ns
                entry[1] += 1
                intervals.append((ev.start_ns, ev.start_ns + ev.duration_ns))
    kernel_ns = sum(ns for ns, _ in by_name.values())
    by_class = defaultdict(float)
    for name, (ns, _) in by_name.items():
        by_class[kernel_class(name)] += ns
    per_step_ms = 1e-6 / steps
    busy_ms = _union_ns(intervals) * per_step_ms
    wall_ms = None if wall_s is None else 1e3 * wall_s / steps
    ranked = sorted(by_name.items(), key=lambda kv: -kv[1][0])[:top]
    return {
        "device_planes": planes,
        "steps": steps,
        "wall_ms_per_step": wall_ms,
        "kernel_ms_per_step": kernel_ns * per_step_ms,
        "busy_ms_per_step": busy_ms,
        "busy_fraction": None if not wall_ms else busy_ms / wall_ms,
        "kernels_per_step": sum(c for _, c in by_name.values()) / steps,
        "by_class_ms_per_step": {k: v * per_step_ms for k, v in sorted(by_class.items())},
        "top_kernels": [
            {
                "name": name[:160],
                "class": kernel_class(name),
                "ms_per_step": ns * per_step_ms,
                "calls_per_step": count / steps,
                "share": ns / kernel_ns if kernel_ns else 0.0,
            }
            for name, (ns, count) in ranked
        ],
    }


def format_summary(s: dict) -> str:
    if "error" in s:
        return f"profile failed: {s['error']}"
    if not s["device_planes"]:
        return "profile: no device planes in the trace (a CPU run has none)"
    wall = s["wall_ms_per_step"]
    lines = [
        f"profile: {s['kernels_per_step']:.0f} kernels/step, kernel time "
        f"{s['kernel_ms_per_step']:.2f} ms, device busy {s['busy_ms_per_step']:.2f} ms"
        + (f" of {wall:.2f} ms wall ({100 * s['busy_fraction']:.0f}%)" if wall else ""),
        "  by class (ms/step): "
        + ", ".join(f"{k} {v:.2f}" for k, v in s["by_class_ms_per_step"].items()),
    ]
    for k in s["top_kernels"][:10]:
        lines.append(
            f"  {k['ms_per_step']:7.3f} ms {100 * k['share']:5.1f}% x{k['calls_per_step']:<5.0f}"
            f" {k['class']:11s} {k['name'][:90]}"
        )
    return "\n".join(lines)
