"""BatchNorm's per-channel sums as Pallas kernels (issue #7; RECON_BATCHNORM=pallas).

Why: on the H100 the train step's reductions took 4.46 of 11.9 ms of kernel time at batch 128
(docs/BENCHMARKS.md run 5: `input_reduce_select_fusion_*`, BatchNorm's statistics and its
gradient behind ReLU6's mask), and the 27 BN + ReLU6 layers alone reached 1.2-1.7 TB/s against
an 8-pass floor (run 12), about half the card's 3.0 TB/s copy rate. Their inputs are written to
memory anyway (each is a convolution's output or its input gradient, and XLA does not fuse a
reduction into cuDNN's convolutions or cuBLAS's GEMMs), so a kernel that reads them once at
full bandwidth loses no fusion that XLA had: what it replaces is XLA's column reduction over
N * H * W rows of C channels, which for the narrow layers (C = 32 over 614k rows at 160x120,
batch 128) is a shape it tiles poorly.

The two kernels, each over a grid of (row blocks, channel blocks) of a [R, C] view of NHWC:

  channel_stats       x               -> sum(x), sum(x^2)               (BatchNorm's forward)
  channel_grad_sums   g, x, mean, ... -> sum(dz), sum(dz * xhat)        (its backward: dbias,
                      dz = g where 0 < xhat * scale + bias < 6, else 0   dscale)

Each program reads one [block_rows, block_channels] tile in its own dtype, accumulates in
float32 and writes one row of partial sums; XLA adds the R / block_rows partials (a reduction
block_rows times smaller than the input). The elementwise parts around them (normalising,
ReLU6, the input gradient) stay in XLA, which fuses them with their neighbours.

Tiles: block_channels = min(C, 128) and block_rows the largest power of two that divides R with
block_rows * block_channels <= 8,192 elements (Triton wants power-of-two blocks; a divisor needs
no masking). Where C is not a power of two or R has no such divisor of at least 8, the sums fall
back to jnp (same values). Off the GPU the kernels run in Pallas's interpreter (what the CPU
tests check); that is slow, so use RECON_BATCHNORM=pallas only on a GPU.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl

MAX_TILE_ELEMENTS = 8192
MAX_BLOCK_CHANNELS = 128
MIN_BLOCK_ROWS = 8


def tiles(rows: int, channels: int) -> tuple[int, int] | None:
    """(block_rows, block_channels) for a [rows, channels] array, or None (use jnp)."""
    if channels & (channels - 1):
        return None
    block_c = min(channels, MAX_BLOCK_CHANNELS)
    block_r = 1
    while rows % (2 * block_r) == 0 and 2 * block_r * block_c <= MAX_TILE_ELEMENTS:
        block_r *= 2
    return (block_r, block_c) if block_r >= MIN_BLOCK_ROWS else None


def _interpret() -> bool:
    return jax.default_backend() != "gpu"


def _stats_kernel(x_ref, total_ref, total_sq_ref):
    x = x_ref[...].astype(jnp.float32)
    total_ref[...] = jnp.sum(x, axis=0, keepdims=True)
    total_sq_ref[...] = jnp.sum(x * x, axis=0, keepdims=True)


def _grad_kernel(g_ref, x_ref, mean_ref, rstd_ref, scale_ref, bias_ref, dbias_ref, dscale_ref):
    g = g_ref[...].astype(jnp.float32)
    xhat = (x_ref[...].astype(jnp.float32) - mean_ref[...]) * rstd_ref[...]
    z = xhat * scale_ref[...] + bias_ref[...]
    dz = jnp.where((z > 0.0) & (z < 6.0), g, 0.0)
    dbias_ref[...] = jnp.sum(dz, axis=0, keepdims=True)
    dscale_ref[...] = jnp.sum(dz * xhat, axis=0, keepdims=True)


def _call(kernel, arrays, vectors, rows, channels, tile):
    """Runs kernel over [rows, channels] arrays and [1, channels] float32 vectors; returns two
    [channels] float32 sums."""
    block_r, block_c = tile
    grid = (rows // block_r, channels // block_c)
    array_spec = pl.BlockSpec((block_r, block_c), lambda i, j: (i, j))
    vector_spec = pl.BlockSpec((1, block_c), lambda i, j: (0, j))
    partial = jax.ShapeDtypeStruct((grid[0], channels), jnp.float32)
    out_spec = pl.BlockSpec((1, block_c), lambda i, j: (i, j))
    first, second = pl.pallas_call(
        kernel,
        out_shape=(partial, partial),
        grid=grid,
        in_specs=[array_spec] * len(arrays) + [vector_spec] * len(vectors),
        out_specs=(out_spec, out_spec),
        interpret=_interpret(),
    )(*arrays, *vectors)
    return jnp.sum(first, axis=0), jnp.sum(second, axis=0)


def channel_stats(x):
    """(sum(x), sum(x^2)) over all axes but the last, float32 [C] each; x: [..., C]."""
    channels = x.shape[-1]
    rows = x.size // channels
    tile = tiles(rows, channels)
    if tile is None:
        x32 = x.astype(jnp.float32)
        axes = tuple(range(x.ndim - 1))
        return jnp.sum(x32, axes), jnp.sum(x32 * x32, axes)
    return _call(_stats_kernel, [x.reshape(rows, channels)], [], rows, channels, tile)


def channel_grad_sums(g, x, mean, rstd, scale, bias):
    """(sum(dz), sum(dz * xhat)) over all axes but the last, float32 [C] each, where
    xhat = (x - mean) * rstd and dz = g where 0 < xhat * scale + bias < 6, else 0.

    g, x: [..., C] (any float dtypes); mean, rstd, scale, bias: [C]."""
    channels = x.shape[-1]
    rows = x.size // channels
    vectors = [v.astype(jnp.float32).reshape(1, channels) for v in (mean, rstd, scale, bias)]
    tile = tiles(rows, channels)
    if tile is None:
        return _grad_sums_jnp(g, x, *vectors)
    arrays = [g.reshape(rows, channels), x.reshape(rows, channels)]
    return _call(_grad_kernel, arrays, vectors, rows, channels, tile)


def _grad_sums_jnp(g, x, mean, rstd, scale, bias):
    axes = tuple(range(x.ndim - 1))
    xhat = (x.astype(jnp.float32) - mean[0]) * rstd[0]
    z = xhat * scale[0] + bias[0]
    dz = jnp.where((z > 0.0) & (z < 6.0), g.astype(jnp.float32), 0.0)
    return jnp.sum(dz, axes), jnp.sum(dz * xhat, axes)
