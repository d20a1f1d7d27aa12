"""MobileNet v1 (Howard et al. 2017) in Flax NNX, NHWC.

The paper's encoder and decoder each use one MobileNet producing 1024-d features at width 1.0.
Depthwise convolutions are `nnx.Conv(feature_group_count=C)`; each conv is followed by
BatchNorm and ReLU6 (the Keras/TF reference form of v1).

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
- Pointwise (1x1, stride 1) convolutions run as matmuls ("dot"): as fast as cuDNN's 1x1 conv
  without command buffers and 1.43x faster with them (XLA captures GEMMs in its CUDA graphs,
  not cuDNN's custom calls).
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
RECON_DEPTHWISE=conv|shift|conv32|mixed|mixedtaps|mixedpallas|pallas and
RECON_POINTWISE=conv|dot override these; RECON_DEPTHWISE_DGRAD=conv|dilated picks how the mixed
and pallas forms take the strided layers' input gradient (dgrad_mode), and RECON_STEM the form
of the first, full convolution (stem.py: its input channels padded to 8 on the GPU).
BatchNorm + ReLU6 in training mode: flax's, differentiated by JAX, or with RECON_BATCHNORM=fused
a hand-written gradient with the same results (fused_bn.py; =pallas: its per-channel sums as
Pallas kernels, pallas_bn.py, the default for bfloat16 on a single GPU since run 15).
"""

from __future__ import annotations

import functools
import os

import jax
import jax.numpy as jnp
from flax import nnx
from jax import lax

from recon_jax.models import pallas_depthwise, stem
from recon_jax.models.fused_bn import (
    batchnorm_mode,
    batchnorm_relu6,
    batchnorm_relu6_from_sums,
    single_gpu,
)

# (output channels at width 1.0, stride) of the 13 depthwise-separable blocks.
MOBILENET_V1_BLOCKS = (
    (64, 1),
    (128, 2),
    (128, 1),
    (256, 2),
    (256, 1),
    (512, 2),
    (512, 1),
    (512, 1),
    (512, 1),
    (512, 1),
    (512, 1),
    (1024, 2),
    (1024, 1),
)
STEM_CHANNELS = 32


def scaled(channels: int, width: float) -> int:
    """Channel count at a width multiplier, rounded to a multiple of 8 (at least 8)."""
    return max(8, int(channels * width + 4) // 8 * 8)


def multiply_adds(
    in_channels: int, height: int, width_px: int, width: float = 1.0, blocks: int = 13
) -> int:
    """Multiply-adds of one forward pass of the conv layers (SAME padding, ceil(n / stride)).

    The analytic count: XLA's cost analysis misses cuDNN convolutions on GPU (custom calls) and
    over-counts grouped-convolution gradients on CPU. Batch norm, ReLU6 and the pool are
    elementwise and not counted. At 224x224x3, width 1: 567.7M, the MobileNet paper's 569M
    (which adds the 1M of its 1000-way classifier)."""
    c = scaled(STEM_CHANNELS, width)
    h, w = -(-height // 2), -(-width_px // 2)
    total = h * w * c * 9 * in_channels
    for cout_full, stride in MOBILENET_V1_BLOCKS[:blocks]:
        cout = scaled(cout_full, width)
        h, w = -(-h // stride), -(-w // stride)
        total += h * w * c * 9 + h * w * c * cout  # depthwise 3x3, pointwise 1x1
        c = cout
    return total


DEPTHWISE_MODES = ("conv", "shift", "conv32", "mixed", "mixedtaps", "mixedpallas", "pallas")


# From this batch (per device) up, "auto" trains bf16 on one GPU with the "pallas" depthwise:
# 1.10x "mixed" at batch 512 on an H100 (17.7k against 16.1k samples/s; 1.15x over 1,500 steps
# on another, docs/BENCHMARKS.md run 20) but 0.66-0.94x at batch 128, where the GPU waits
# between kernels rather than on bytes.
PALLAS_MIN_BATCH = 512
# The strided layers' input gradient in the mixed and pallas forms (dgrad_mode). "dilated" was
# 0.87x "conv" in the bf16 step at batch 512 on an H100 (15.6k against 18.0k samples/s) and
# 0.81x at 128 (docs/BENCHMARKS.md run 21): kept opt-in, as measured.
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


def pointwise_mode() -> str:
    """ "conv" | "dot": RECON_POINTWISE, else ("auto") conv on CPU and dot elsewhere. "dot"
    computes the 1x1 convolutions as a matmul over pixels from the same nnx.Conv kernel. Why: on
    the GPU XLA hands convolutions to cuDNN as custom calls, which its command buffers (CUDA
    graphs) do not capture, while dots become GEMMs that they do (module doc)."""
    choice = os.environ.get("RECON_POINTWISE", "auto")
    if choice == "auto":
        return "conv" if jax.default_backend() == "cpu" else "dot"
    if choice not in ("conv", "dot"):
        raise ValueError(f"RECON_POINTWISE must be auto, conv or dot, not {choice!r}")
    return choice


def shifted_depthwise(x, kernel, stride: int):
    """3x3 (any k) depthwise conv with SAME padding as a sum of strided slices.

    x: [B, H, W, C]; kernel: [kh, kw, 1, C] (nnx.Conv layout) -> [B, ceil(H/s), ceil(W/s), C].
    """
    acc = None
    for i, j, tap in pallas_depthwise.same_taps(x, kernel.shape[:2], stride):
        term = tap * kernel[i, j, 0].astype(x.dtype)
        acc = term if acc is None else acc + term
    return acc


def _grouped_conv(x, kernel, strides):
    return lax.conv_general_dilated(
        x,
        kernel,
        strides,
        "SAME",
        dimension_numbers=("NHWC", "HWIO", "NHWC"),
        feature_group_count=x.shape[-1],
    )


DGRAD_MODES = ("conv", "dilated")


def dgrad_mode() -> str:
    """How the mixed and pallas depthwise forms compute the input gradient of strided layers:
    "conv" (the transposed grouped conv: cuDNN on the GPU) or "dilated"
    (pallas_depthwise.dilated_input_grad: one XLA loop over zero-dilated copies of dy).
    RECON_DEPTHWISE_DGRAD, else ("auto") DEFAULT_DGRAD (module doc)."""
    choice = os.environ.get("RECON_DEPTHWISE_DGRAD", "auto")
    if choice == "auto":
        return DEFAULT_DGRAD
    if choice not in DGRAD_MODES:
        raise ValueError(f"RECON_DEPTHWISE_DGRAD must be auto, conv or dilated, not {choice!r}")
    return choice


def _strided_input_grad(x, kernel, dy, strides):
    """dx (x's dtype) of the SAME grouped conv of x by kernel, for the cotangent dy."""
    if dgrad_mode() == "dilated" and strides[0] == strides[1] and strides[0] > 1:
        return pallas_depthwise.dilated_input_grad(dy, kernel, x.shape[1:3], strides[0])
    _, input_vjp = jax.vjp(lambda a: _grouped_conv(a, kernel.astype(x.dtype), strides), x)
    return input_vjp(dy.astype(x.dtype))[0]


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3))
def _mixed_depthwise(x, kernel, strides, weight_grad):
    return _grouped_conv(x, kernel.astype(x.dtype), strides)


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
        lambda k: _grouped_conv(x.astype(jnp.float32), k, strides), kernel.astype(jnp.float32)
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
    return pallas_depthwise.pallas_depthwise_forward(x, kernel, stride)


def _pallas_with_sums_fwd(x, kernel, stride):
    return pallas_depthwise_with_sums(x, kernel, stride), (x, kernel)


def _pallas_with_sums_bwd(stride, residuals, cotangents):
    x, kernel = residuals
    dy = cotangents[0].astype(x.dtype)
    kh, kw = kernel.shape[:2]
    if stride == 1 and kh % 2 and kw % 2:
        # Stride 1, odd taps: SAME pads both sides alike, so the input gradient is the same
        # depthwise conv of dy with the kernel turned by 180 degrees (its sums unused).
        dx, _, _ = pallas_depthwise.pallas_depthwise_forward(dy, kernel[::-1, ::-1], 1)
    else:
        dx = _strided_input_grad(x, kernel, dy, (stride, stride))
    dk = pallas_depthwise.pallas_weight_grad(x, dy, (kh, kw), stride)
    return dx, dk.astype(kernel.dtype)


pallas_depthwise_with_sums.defvjp(_pallas_with_sums_fwd, _pallas_with_sums_bwd)


def mixed_depthwise(x, kernel, strides: tuple[int, int], weight_grad: str = "conv32"):
    """Depthwise conv (SAME, NHWC; kernel [kh, kw, 1, C]) in x's dtype, whose weight gradient
    is accumulated in float32 ("mixed" modes, module doc) by cuDNN from float32 copies
    ("conv32"), by 9 tap sums in XLA ("taps") or by a Pallas kernel reading x and dy once
    ("pallas", pallas_depthwise.py). Same values as the plain grouped conv."""
    return _mixed_depthwise(x, kernel, tuple(strides), weight_grad)


class ConvBN(nnx.Module):
    """Conv -> BatchNorm -> ReLU6."""

    def __init__(self, cin, cout, kernel, stride, *, groups=1, rngs, dtype=jnp.float32):
        self.conv = nnx.Conv(
            cin,
            cout,
            (kernel, kernel),
            strides=(stride, stride),
            padding="SAME",
            feature_group_count=groups,
            use_bias=False,
            dtype=dtype,
            rngs=rngs,
        )
        # Flax momentum 0.9 == PyTorch momentum 0.1 (the usual MobileNet setting).
        self.bn = nnx.BatchNorm(cout, momentum=0.9, epsilon=1e-5, dtype=dtype, rngs=rngs)

    def _convolve(self, x):
        """(y, (sum(y), sum(y^2)) where the convolution computed them, else None)."""
        conv = self.conv
        dtype = conv.dtype or x.dtype
        if conv.feature_group_count > 1:
            training = not self.bn.use_running_average
            mode = depthwise_mode(dtype, x.shape[0], training)
        elif conv.kernel_size == (1, 1) and conv.strides == (1, 1):
            mode = pointwise_mode()
        else:
            mode = "stem"
        if mode == "stem":
            form = stem.stem_mode()
            if form != "conv":
                kernel = conv.kernel[...].astype(dtype)
                return stem.stem_conv(x.astype(dtype), kernel, conv.strides, form), None
            mode = "conv"
        if mode == "pallas":
            wo = -(-x.shape[2] // conv.strides[1])
            square = conv.strides[0] == conv.strides[1]
            if square and pallas_depthwise.blocks(wo, x.shape[-1]) is not None:
                y, total, total_sq = pallas_depthwise_with_sums(
                    x.astype(dtype), conv.kernel[...], conv.strides[0]
                )
                return y, (total, total_sq)
            mode = "mixedpallas"  # the weight gradient's kernel, or its tap-sum fallback
        if mode == "dot":
            return jnp.dot(x.astype(dtype), conv.kernel[0, 0].astype(dtype)), None
        if mode == "shift":
            return shifted_depthwise(x.astype(conv.dtype), conv.kernel[...], conv.strides[0]), None
        if mode in MIXED_WEIGHT_GRADS:
            weight_grad = MIXED_WEIGHT_GRADS[mode]
            return mixed_depthwise(
                x.astype(dtype), conv.kernel[...], conv.strides, weight_grad
            ), None
        if mode == "conv32":
            y = _grouped_conv(
                x.astype(jnp.float32), conv.kernel[...].astype(jnp.float32), conv.strides
            )
            return y.astype(dtype), None
        return conv(x), None

    def __call__(self, x):
        y, sums = self._convolve(x)
        bn = self.bn
        if bn.use_running_average or batchnorm_mode(y.dtype) == "flax":
            return jax.nn.relu6(bn(y))
        if sums is None:
            out, mean, var = batchnorm_relu6(y, bn.scale[...], bn.bias[...], bn.epsilon)
        else:
            out, mean, var = batchnorm_relu6_from_sums(
                y, *sums, bn.scale[...], bn.bias[...], bn.epsilon
            )
        bn.mean[...] = bn.momentum * bn.mean[...] + (1 - bn.momentum) * mean
        bn.var[...] = bn.momentum * bn.var[...] + (1 - bn.momentum) * var
        return out


class MobileNetV1(nnx.Module):
    """MobileNet v1 feature extractor: [B, H, W, C_in] float -> [B, features] (global mean pool)."""

    def __init__(
        self,
        in_channels: int,
        width: float = 1.0,
        *,
        rngs: nnx.Rngs,
        dtype=jnp.float32,
        blocks: int = 13,
    ):
        c = scaled(STEM_CHANNELS, width)
        layers = [ConvBN(in_channels, c, 3, 2, rngs=rngs, dtype=dtype)]
        for cout_full, stride in MOBILENET_V1_BLOCKS[:blocks]:  # the first `blocks` of 13
            cout = scaled(cout_full, width)
            layers.append(ConvBN(c, c, 3, stride, groups=c, rngs=rngs, dtype=dtype))  # depthwise
            layers.append(ConvBN(c, cout, 1, 1, rngs=rngs, dtype=dtype))  # pointwise
            c = cout
        self.layers = nnx.List(layers)
        self.features = c

    def __call__(self, x):
        for layer in self.layers:
            x = layer(x)
        return jnp.mean(x, axis=(1, 2))
