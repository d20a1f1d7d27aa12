"""MobileNet v1 (Howard et al. 2017) in Flax NNX, NHWC.

The paper's encoder and decoder each use one MobileNet producing 1024-d features at width 1.0.
Depthwise convolutions are `nnx.Conv(feature_group_count=C)`; each conv is followed by
BatchNorm and ReLU6 (the Keras/TF reference form of v1).

Each layer's convolution has forms chosen by backend, dtype and batch, all from the same
`nnx.Conv` kernel (parameters, checkpoints and the ONNX export do not change):
- depthwise 3x3: CPU slices, cuDNN, mixed precision, Pallas kernels (depthwise.py);
- pointwise 1x1 (stride 1): matmuls ("dot") off the CPU, as fast as cuDNN's 1x1 conv without
  command buffers and 1.43x faster with them on an H100 (docs/BENCHMARKS.md runs 4-5: XLA
  captures GEMMs in its CUDA graphs, not cuDNN's custom calls); RECON_POINTWISE=conv|dot;
- the stem (the one full 3x3 conv): input channels padded to 8 on the GPU (stem.py).
BatchNorm + ReLU6 in training mode: flax's, differentiated by JAX, or with RECON_BATCHNORM=fused
a hand-written gradient with the same results (fused_bn.py; =pallas: its per-channel sums as
Pallas kernels, pallas_bn.py, the default for bfloat16 on a single GPU since run 15).
"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
from flax import nnx

from recon_jax.models import bn_fold, pallas_depthwise, stem
from recon_jax.models.depthwise import (
    MIXED_WEIGHT_GRADS,
    depthwise_mode,
    grouped_conv,
    mixed_depthwise,
    pallas_depthwise_with_sums,
    shifted_depthwise,
)
from recon_jax.models.fused_bn import (
    batchnorm_mode,
    batchnorm_relu6,
    batchnorm_relu6_from_sums,
    normalize_relu6,
    sums_mode,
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
        else:  # the stem, the one full convolution: stem.py's forms, or nnx.Conv's own
            mode = stem.stem_mode()
            if mode != "conv":
                kernel = conv.kernel[...].astype(dtype)
                return stem.stem_conv(x.astype(dtype), kernel, conv.strides, mode), None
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
            y = grouped_conv(
                x.astype(jnp.float32), conv.kernel[...].astype(jnp.float32), conv.strides
            )
            return y.astype(dtype), None
        return conv(x), None

    def __call__(self, x):
        return self._normalize(*self._convolve(x))

    def folds_into(self, after: ConvBN | None, x_shape) -> bool:
        """Whether this layer's BatchNorm + ReLU6 (of the input x_shape's output) can run in
        the read of `after`, the next layer (bn_fold.py): RECON_BN_FOLD=1, both in training,
        this a non-depthwise conv whose BatchNorm runs fused or pallas, `after` a Pallas
        depthwise layer (square stride, tiles that fit) of the same compute dtype."""
        if after is None or self.bn.use_running_average or after.bn.use_running_average:
            return False  # evaluation never folds (nor reads RECON_BN_FOLD)
        if not bn_fold.fold_enabled():
            return False
        mine, theirs = self.conv, after.conv
        dtype = mine.dtype or jnp.float32
        if mine.feature_group_count > 1 or theirs.feature_group_count == 1:
            return False
        if (theirs.dtype or jnp.float32) != dtype or batchnorm_mode(dtype) == "flax":
            return False
        if theirs.strides[0] != theirs.strides[1]:
            return False
        if depthwise_mode(dtype, x_shape[0], training=True) != "pallas":
            return False
        w = -(-x_shape[2] // mine.strides[1])
        wo = -(-w // theirs.strides[1])
        return pallas_depthwise.blocks(wo, mine.out_features) is not None

    def pre_activation(self, x):
        """(y, mean, var): the conv's output and its batch statistics (float32 [C], no
        gradient), the running averages updated; the BatchNorm + ReLU6 itself is left to the
        next layer's read (folds_into, then that layer's from_folded)."""
        y, _ = self._convolve(x)
        mean, var = bn_fold.batch_statistics(y, sums_mode(y.dtype))
        self._update_running(mean, var)
        return y, mean, var

    def from_folded(self, before: ConvBN, folded):
        """This depthwise layer on `before`'s pre_activation: the conv reads relu6(batchnorm(
        y)) with before's BatchNorm, folded into the Pallas kernel (bn_fold.py)."""
        y, mean, var = folded
        bn = before.bn
        out, total, total_sq = bn_fold.bn_relu6_depthwise(
            y, mean, var, bn.scale[...], bn.bias[...], jnp.asarray(bn.epsilon, jnp.float32),
            self.conv.kernel[...], self.conv.strides[0], sums_mode(y.dtype),
        )  # fmt: skip
        return self._normalize(out, (total, total_sq))

    def _update_running(self, mean, var):
        bn = self.bn
        bn.mean[...] = bn.momentum * bn.mean[...] + (1 - bn.momentum) * mean
        bn.var[...] = bn.momentum * bn.var[...] + (1 - bn.momentum) * var

    def _normalize(self, y, sums):
        """relu6(batchnorm(y)) (running averages in evaluation; batch statistics, updating
        them, in training; sums: (sum(y), sum(y^2)) where the conv computed them, or None)."""
        bn = self.bn
        if bn.use_running_average:
            # In float32 from the float32 statistics, whatever y's dtype: flax's BatchNorm
            # casts mean, var, scale and bias to its dtype, so a bfloat16 model normalised
            # wholly in bfloat16, unlike training (on the shipped model 4.4x the distance error
            # of bfloat16 association against float32: 0.41 against 0.09 steps on average).
            # Bit-identical to flax's in float32.
            rstd = jax.lax.rsqrt(bn.var[...] + bn.epsilon)
            return normalize_relu6(y, bn.mean[...], rstd, bn.scale[...], bn.bias[...])
        if batchnorm_mode(y.dtype) == "flax":
            return jax.nn.relu6(bn(y))
        if sums is None:
            out, mean, var = batchnorm_relu6(y, bn.scale[...], bn.bias[...], bn.epsilon)
        else:
            out, mean, var = batchnorm_relu6_from_sums(
                y, *sums, bn.scale[...], bn.bias[...], bn.epsilon
            )
        self._update_running(mean, var)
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
        layers = list(self.layers)
        folded = None  # a layer's pre-activation, its BatchNorm left to the next layer's read
        for i, layer in enumerate(layers):
            if folded is not None:
                x, folded = layer.from_folded(layers[i - 1], folded), None
                continue
            after = layers[i + 1] if i + 1 < len(layers) else None
            if layer.folds_into(after, x.shape):
                folded = layer.pre_activation(x)
            else:
                x = layer(x)
        return jnp.mean(x, axis=(1, 2))
