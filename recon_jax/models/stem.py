"""The MobileNet stem: the one full 3x3 stride-2 convolution, over 3 or 6 input channels.

Why its own forms (issue #7): with so few input channels cuDNN picks a slow kernel for it in
bf16 (`convolve_common_engine_float_NHWC<bf16, ...>`: 0.92 ms for the two stems of a 28.3 ms
train step at batch 512 on an H100, docs/BENCHMARKS.md run 21), far from the bytes it moves.
Two rewrites of the same function, from the same `nnx.Conv` kernel (checkpoints unchanged):

  pad8     the input's channels and the kernel's input rows padded with zeros to a multiple
           of 8, the size tensor-core convolution kernels want; the zero rows add nothing to
           the result and get a zero gradient, which the pad's transpose drops.
  patches  im2col as a matmul: the kh*kw strided slices of the padded input side by side
           ([B, Ho, Wo, kh*kw*Cin]) times the kernel as a [kh*kw*Cin, Cout] matrix; its
           weight gradient is one matmul over batch x pixels. Costs the patch tensor in memory
           (kh*kw*Cin values a pixel, saved for the backward pass).

RECON_STEM=conv|pad8|patches picks one; "auto" is DEFAULT_STEM off the CPU and "conv" on it.
Measured (run 21, bf16 train step, the other defaults, one H100 80GB HBM3, command buffers on):
pad8 1.036x conv at batch 512 (18,664 against 18,009 samples/s; patches 18,612) and 1.020x at
1,024 (19,884 against 19,491); at 128 the step waited on the host there (device busy 30-45% of
its wall time, the same configuration 8.1k or 6.0k samples/s by its place in the run), but its
kernel time fell from 9.64 to 9.43 ms. Inference (the explorer's association) is not measured.
On the CPU XLA's own convolution takes any channel count, so conv stays.
"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
from jax import lax

from recon_jax.models import pallas_depthwise

STEM_MODES = ("conv", "pad8", "patches")
DEFAULT_STEM = "pad8"


def stem_mode() -> str:
    """One of STEM_MODES: RECON_STEM, else ("auto") conv on CPU and DEFAULT_STEM elsewhere."""
    choice = os.environ.get("RECON_STEM", "auto")
    if choice == "auto":
        return "conv" if jax.default_backend() == "cpu" else DEFAULT_STEM
    if choice not in STEM_MODES:
        raise ValueError(f"RECON_STEM must be auto or one of {STEM_MODES}, not {choice!r}")
    return choice


def _conv(x, kernel, strides):
    return lax.conv_general_dilated(
        x, kernel, strides, "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC")
    )


def stem_conv(x, kernel, strides: tuple[int, int], mode: str = "conv"):
    """SAME convolution (no groups, no bias) of x [B, H, W, Cin] by kernel [kh, kw, Cin, Cout]
    (HWIO, both already in the compute dtype) -> [B, ceil(H/s), ceil(W/s), Cout], in `mode`."""
    if mode == "conv":
        return _conv(x, kernel, strides)
    if mode == "pad8":
        extra = -x.shape[-1] % 8
        x = jnp.pad(x, ((0, 0), (0, 0), (0, 0), (0, extra)))
        return _conv(x, jnp.pad(kernel, ((0, 0), (0, 0), (0, extra), (0, 0))), strides)
    if mode == "patches":
        if strides[0] != strides[1]:
            raise ValueError(f"the patches stem needs equal strides, not {strides}")
        kh, kw, cin, cout = kernel.shape
        # (i, j, c) order on the last axis, the order of kernel.reshape's rows.
        taps = [tap for _, _, tap in pallas_depthwise.same_taps(x, (kh, kw), strides[0])]
        patches = jnp.concatenate(taps, axis=-1)
        return jnp.dot(patches, kernel.reshape(kh * kw * cin, cout))
    raise ValueError(f"unknown stem mode {mode!r}")
