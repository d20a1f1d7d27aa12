"""The depthwise 3x3 convolutions of MobileNet v1: their forms, and which one runs.

Depthwise convolutions on CPU: XLA:CPU's grouped convolution (and above all its gradient) is
slow: fwd+bwd of one 3x3 depthwise layer at batch 64 took 160-470 ms as a grouped conv and
14-71 ms as the sum of 9 shifted, strided slices times the kernel taps (measured on the 2-core
CI-sized CPU; same result within 1e-4). So on the CPU backend the depthwise layers compute that
sum from the very same `nnx.Conv` kernel; on GPU/TPU they call the grouped conv (cuDNN).
Parameters, checkpoints and the ONNX export are identical either way.

Choices off the CPU, measured on an H100 (docs/BENCHMARKS.md runs 4-5, jax 0.11.2):
- Depthwise in bf16 runs "mixed" (the default since session 26): the grouped conv and its input
  gradient in bf16, only the weight gradient in float32 (`mixed_depthwise`), the one place
  where cuDNN's bf16 path turned the step NaN (its long reduction over batch x pixels; the plain
  bf16 grouped conv went NaN at its third step, run 5). Measured (runs 12-13): 1.22x "conv32"
  (grouped conv wholly in float32) at batch 512 and 1.08x at 128; finite for 1,500 steps at both
  batch sizes, with a slightly slower fall of the loss on a fixed batch (-6.70 against -7.26
  after 1,500 steps at batch 512, -7.13 against -7.25 at 128). float16 keeps "conv32" (not
  measured). In float32 the grouped conv runs as it is ("conv").
- "mixedtaps" and "mixedpallas" (issue #7, session 35) keep mixed's bf16 forward and input
  gradient and accumulate the weight gradient in float32 straight from the bf16 tensors, as 9
  tap sums in XLA or as a Pallas kernel (pallas_depthwise.py), instead of cuDNN's f32 wgrad over
  f32 copies (~3.9 ms of run 18's 25.3 ms kernel time on an H200 at batch 512).
- "pallas" (session 35): mixedpallas with the forward as a Pallas kernel too, which also sums
  sum(y) and sum(y^2) for the BatchNorm after it (fused_bn.batchnorm_relu6_from_sums), so that
  BatchNorm's statistics pass over y is skipped, and the input gradient of the stride-1 layers
  as the same kernel (cuDNN's at stride 2).
  "pallas" is the bf16 default when training at batch >= 512 on a single GPU: 1.10-1.15x
  "mixed" at batch 512 on an H100, 0.66-0.94x at 128 (docs/BENCHMARKS.md run 20); "mixedtaps" and
  "mixedpallas" are opt-in (slower than "pallas" and "mixed" there). Like RECON_BATCHNORM=pallas
  they are for one device (XLA's partitioner cannot split a Pallas call, so a data-parallel
  step would gather the activations onto every device).
RECON_DEPTHWISE=conv|shift|conv32|mixed|mixedtaps|mixedpallas|pallas overrides these;
RECON_DEPTHWISE_DGRAD=conv|dilated|pallas picks how the mixed and pallas forms take the strided
layers' input gradient (dgrad_mode; "pallas": pallas_dgrad.py, session 42).
"""

from __future__ import annotations

import functools
import os

import jax
import jax.numpy as jnp
from jax import lax

from recon_jax.models import pallas_depthwise, pallas_dgrad
from recon_jax.models.fused_bn import single_gpu

DEPTHWISE_MODES = ("conv", "shift", "conv32", "mixed", "mixedtaps", "mixedpallas", "pallas")


# From this batch (per device) up, "auto" trains bf16 on one GPU with the "pallas" depthwise:
# 1.10x "mixed" at batch 512 on an H100 (17.7k against 16.1k samples/s; 1.15x over 1,500 steps
# on another, docs/BENCHMARKS.md run 20) but 0.66-0.94x at batch 128, where the GPU waits
# between kernels rather than on bytes.
PALLAS_MIN_BATCH = 512
# The strided layers' input gradient in the mixed and pallas forms (dgrad_mode). "dilated" was
# 0.87x "conv" in the bf16 step at batch 512 on an H100 (15.6k against 18.0k samples/s,
# docs/BENCHMARKS.md run 21): kept opt-in, as measured.
DEFAULT_DGRAD = "conv"


def depthwise_mode(dtype=jnp.float32, batch: int | None = None, training: bool = False) -> str:
    """One of DEPTHWISE_MODES: RECON_DEPTHWISE, else ("auto") by backend, compute dtype and
    work: shift on CPU; elsewhere, for bfloat16, pallas when training at batch >=
    PALLAS_MIN_BATCH on a single GPU and mixed otherwise; conv32 for float16, conv for float32
    (module doc)."""
    choice = os.environ.get("RECON_DEPTHWISE", "auto")
    if choice in DEPTHWISE_MODES:
        return choice
    if choice != "auto":
        raise ValueError(
            f"RECON_DEPTHWISE must be auto or one of {DEPTHWISE_MODES}, not {choice!r}"
        )
    if jax.default_backend() == "cpu":
        return "shift"
    if jnp.dtype(dtype) == jnp.bfloat16:
        large = batch is not None and batch >= PALLAS_MIN_BATCH
        return "pallas" if training and single_gpu() and large else "mixed"
    return "conv32" if jnp.dtype(dtype).itemsize < 4 else "conv"


def shifted_depthwise(x, kernel, stride: int):
    """3x3 (any k) depthwise conv with SAME padding as a sum of strided slices.

    x: [B, H, W, C]; kernel: [kh, kw, 1, C] (nnx.Conv layout) -> [B, ceil(H/s), ceil(W/s), C].
    """
    acc = None
    for i, j, tap in pallas_depthwise.same_taps(x, kernel.shape[:2], stride):
        term = tap * kernel[i, j, 0].astype(x.dtype)
        acc = term if acc is None else acc + term
    return acc


def grouped_conv(x, kernel, strides):
    """SAME grouped conv, one group a channel (NHWC, HWIO kernel [kh, kw, 1, C])."""
    return lax.conv_general_dilated(
        x,
        kernel,
        strides,
        "SAME",
        dimension_numbers=("NHWC", "HWIO", "NHWC"),
        feature_group_count=x.shape[-1],
    )


DGRAD_MODES = ("conv", "dilated", "pallas")


def dgrad_mode() -> str:
    """How the mixed and pallas depthwise forms compute the input gradient of strided layers:
    "conv" (the transposed grouped conv: cuDNN on the GPU), "dilated" (dilated_input_grad:
    one XLA loop over zero-dilated copies of dy) or "pallas" (pallas_dgrad.py, where it fits;
    "conv" elsewhere). RECON_DEPTHWISE_DGRAD, else ("auto") DEFAULT_DGRAD (module doc)."""
    choice = os.environ.get("RECON_DEPTHWISE_DGRAD", "auto")
    if choice == "auto":
        return DEFAULT_DGRAD
    if choice not in DGRAD_MODES:
        raise ValueError(
            f"RECON_DEPTHWISE_DGRAD must be auto, conv, dilated or pallas, not {choice!r}"
        )
    return choice


def dilated_input_grad(dy, kernel, input_hw: tuple[int, int], stride: int):
    """dx [B, H, W, C] (dy's dtype) of a SAME depthwise conv, as kh*kw zero-dilated copies of dy.

    dy: [B, Ho, Wo, C]; kernel: [kh, kw, 1, C]. Tap (i, j) sent x[o*s + i - top] to y[o], so it
    sends dy[o] * k[i, j] back there: lax.pad with interior padding s - 1 places dy[o] at
    o*s, and a low pad of i - top (negative: a crop) shifts it. XLA fuses the kh*kw pads and
    their float32 sum into one loop that reads dy and writes dx once. Why (issue #7): at stride
    2 cuDNN's transposed grouped conv (`conv2d_c1_k1_nhwc_specialized`) took 1.14 ms of a
    28.3 ms bf16 step at batch 512 on an H100 for 8 layers (docs/BENCHMARKS.md run 21)."""
    h, w = input_hw
    kh, kw = kernel.shape[:2]
    top, _, ho = pallas_depthwise.same_pads(h, kh, stride)
    left, _, wo = pallas_depthwise.same_pads(w, kw, stride)
    dy32 = dy.astype(jnp.float32)
    k32 = kernel.astype(jnp.float32)
    zero = jnp.zeros((), jnp.float32)
    acc = None
    for i in range(kh):
        for j in range(kw):
            low_h, low_w = i - top, j - left
            high_h = h - low_h - ((ho - 1) * stride + 1)
            high_w = w - low_w - ((wo - 1) * stride + 1)
            config = (
                (0, 0, 0),
                (low_h, high_h, stride - 1),
                (low_w, high_w, stride - 1),
                (0, 0, 0),
            )
            term = lax.pad(dy32 * k32[i, j, 0], zero, config)
            acc = term if acc is None else acc + term
    return acc.astype(dy.dtype)


def _strided_input_grad(x, kernel, dy, strides):
    """dx (x's dtype) of the SAME grouped conv of x by kernel, for the cotangent dy."""
    mode, square = dgrad_mode(), strides[0] == strides[1] and strides[0] > 1
    if mode == "dilated" and square:
        return dilated_input_grad(dy, kernel, x.shape[1:3], strides[0])
    if mode == "pallas" and square and pallas_dgrad.fits(x.shape[1:3], x.shape[-1], strides[0]):
        return pallas_dgrad.pallas_strided_input_grad(
            dy.astype(x.dtype), kernel.astype(x.dtype), x.shape[1:3], strides[0]
        )
    _, input_vjp = jax.vjp(lambda a: grouped_conv(a, kernel.astype(x.dtype), strides), x)
    return input_vjp(dy.astype(x.dtype))[0]


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3))
def _mixed_depthwise(x, kernel, strides, weight_grad):
    return grouped_conv(x, kernel.astype(x.dtype), strides)


def _mixed_fwd(x, kernel, strides, weight_grad):
    return _mixed_depthwise(x, kernel, strides, weight_grad), (x, kernel)


def _mixed_bwd(strides, weight_grad, residuals, dy):
    x, kernel = residuals
    # Input gradient in the compute dtype: the transposed grouped conv, as conv would run it.
    dx = _strided_input_grad(x, kernel, dy.astype(x.dtype), strides)
    # Weight gradient accumulated in float32: a sum over batch x pixels per tap and channel.
    kernel_hw, stride = kernel.shape[:2], strides[0]
    ho, wo = dy.shape[1:3]
    if weight_grad == "pallas" and strides[0] == strides[1]:
        if pallas_depthwise.blocks(wo, x.shape[-1]) is not None:
            dk = pallas_depthwise.pallas_weight_grad(x, dy, kernel_hw, stride)
            return dx, dk.astype(kernel.dtype)
        weight_grad = "taps"
    if weight_grad == "taps" and strides[0] == strides[1]:
        dk = pallas_depthwise.tap_sums_weight_grad(x, dy, kernel_hw, stride)
        return dx, dk.astype(kernel.dtype)
    # cuDNN's float32 wgrad, from float32 copies of x and dy ("mixed").
    _, kernel_vjp = jax.vjp(
        lambda k: grouped_conv(x.astype(jnp.float32), k, strides), kernel.astype(jnp.float32)
    )
    (dk,) = kernel_vjp(dy.astype(jnp.float32))
    return dx, dk.astype(kernel.dtype)


_mixed_depthwise.defvjp(_mixed_fwd, _mixed_bwd)

# RECON_DEPTHWISE mode -> how the mixed forms compute the weight gradient.
MIXED_WEIGHT_GRADS = {"mixed": "conv32", "mixedtaps": "taps", "mixedpallas": "pallas"}


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def pallas_depthwise_with_sums(x, kernel, stride: int):
    """(y, sum(y), sum(y^2)) of a SAME depthwise conv (kernel [kh, kw, 1, C]) in x's dtype, as
    Pallas kernels ("pallas" mode): the forward with BatchNorm's channel sums in one pass, the
    input gradient by the same kernel at stride 1 (by cuDNN in x's dtype at stride 2), the
    weight gradient by the Pallas kernel. The sums
    carry no gradient (BatchNorm's backward accounts for them). Needs
    pallas_depthwise.blocks(Wo, C)."""
    # The kernel rounded to x's dtype, as every other bf16 form convolves (mixed, cuDNN): the
    # same function in training as in evaluation; its gradient stays float32.
    return pallas_depthwise.pallas_depthwise_forward(x, kernel.astype(x.dtype), stride)


def _pallas_with_sums_fwd(x, kernel, stride):
    return pallas_depthwise_with_sums(x, kernel, stride), (x, kernel)


def pallas_input_grad(x, kernel, dy, stride: int):
    """dx (x's dtype) of the SAME depthwise conv of x by kernel for the cotangent dy (in x's
    dtype), as the "pallas" forms take it. The map is linear in dy: x gives shape and dtype."""
    kh, kw = kernel.shape[:2]
    if stride == 1 and kh % 2 and kw % 2:
        # Stride 1, odd taps: SAME pads both sides alike, so the input gradient is the same
        # depthwise conv of dy with the kernel turned by 180 degrees (its sums unused).
        dx, _, _ = pallas_depthwise.pallas_depthwise_forward(
            dy, kernel[::-1, ::-1].astype(x.dtype), 1
        )
        return dx
    return _strided_input_grad(x, kernel, dy, (stride, stride))  # cuDNN's transposed conv


def _pallas_with_sums_bwd(stride, residuals, cotangents):
    x, kernel = residuals
    dy = cotangents[0].astype(x.dtype)
    dx = pallas_input_grad(x, kernel, dy, stride)
    dk = pallas_depthwise.pallas_weight_grad(x, dy, kernel.shape[:2], stride)
    return dx, dk.astype(kernel.dtype)


pallas_depthwise_with_sums.defvjp(_pallas_with_sums_fwd, _pallas_with_sums_bwd)


def mixed_depthwise(x, kernel, strides: tuple[int, int], weight_grad: str = "conv32"):
    """Depthwise conv (SAME, NHWC; kernel [kh, kw, 1, C]) in x's dtype, whose weight gradient
    is accumulated in float32 ("mixed" modes, module doc) by cuDNN from float32 copies
    ("conv32"), by 9 tap sums in XLA ("taps") or by a Pallas kernel reading x and dy once
    ("pallas", pallas_depthwise.py). Same values as the plain grouped conv."""
    return _mixed_depthwise(x, kernel, tuple(strides), weight_grad)
