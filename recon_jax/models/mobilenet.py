"""MobileNet v1 (Howard et al. 2017) in Flax NNX, NHWC.

The paper's encoder and decoder each use one MobileNet producing 1024-d features at width 1.0.
Depthwise convolutions are `nnx.Conv(feature_group_count=C)`; each conv is followed by
BatchNorm and ReLU6 (the Keras/TF reference form of v1).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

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

    def __call__(self, x):
        return jax.nn.relu6(self.bn(self.conv(x)))


class MobileNetV1(nnx.Module):
    """MobileNet v1 feature extractor: [B, H, W, C_in] float -> [B, features] (global mean pool)."""

    def __init__(self, in_channels: int, width: float = 1.0, *, rngs: nnx.Rngs, dtype=jnp.float32):
        c = scaled(STEM_CHANNELS, width)
        layers = [ConvBN(in_channels, c, 3, 2, rngs=rngs, dtype=dtype)]
        for cout_full, stride in MOBILENET_V1_BLOCKS:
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
