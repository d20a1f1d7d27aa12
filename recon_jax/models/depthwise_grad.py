"""The depthwise convolution's weight gradient without float32 copies (issue #7).

Why: in the bf16 train step ("mixed" depthwise, mobilenet.py) the weight gradient of the 26
depthwise layers runs as cuDNN's float32 wgrad, after XLA has converted the bf16 input and
output gradient to float32 and padded them: on an H200 at batch 512 those kernels took ~3.9 ms
of 25.3 ms of kernel time (docs/BENCHMARKS.md run 18), for a gradient of 9 x C numbers per
layer. Its floor is one read of x and of dy in bf16.

    dk[i, j, c] = sum over b, h, w of  x[b, s*h + i - pt, s*w + j - pl, c] * dy[b, h, w, c]

(SAME padding: pt, pl as XLA pads; taps outside the image read zero). Two forms, both
accumulating in float32 from inputs read in their own dtype:

  tap_sums_weight_grad     the 9 sums written in jnp over strided slices (XLA fuses the
                           converts into its reductions); the reference and the CPU path
  pallas_weight_grad       a Pallas (Triton) kernel: one program per (group of images,
                           channel block, block of output rows) walks 32 output rows (of
                           one image, or of several where an image has fewer), loads each
                           dy row once and the kh x kw shifted x rows (neighbouring taps hit
                           the cache), and keeps the 9 per-channel sums in registers; XLA
                           then adds the [programs, 9, C] partial sums

The kernel indexes the unpadded arrays and masks what lies outside the image, so nothing is
copied on the GPU. Pallas's interpreter (the CPU tests) cannot read out of bounds, so there
the wrapper pads x and dy first and the kernel is told where the image starts (the same
masks, the same arithmetic).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plgpu

MAX_BLOCK_CHANNELS = 64
MAX_TILE_ELEMENTS = 4096
ROW_ITERATIONS = 32  # output rows (of one or more images) one program sums


def same_pads(size: int, kernel: int, stride: int) -> tuple[int, int, int]:
    """(low pad, high pad, output size) of XLA's SAME padding along one axis."""
    out = -(-size // stride)
    total = max((out - 1) * stride + kernel - size, 0)
    return total // 2, total - total // 2, out


def tap_sums_weight_grad(x, dy, kernel_hw: tuple[int, int], stride: int):
    """dk [kh, kw, 1, C] float32 of a SAME depthwise conv, as kh*kw sums in jnp.

    x: [B, H, W, C]; dy: [B, Ho, Wo, C] (any float dtypes)."""
    b, h, w, c = x.shape
    kh, kw = kernel_hw
    pt, pb, ho = same_pads(h, kh, stride)
    pleft, pright, wo = same_pads(w, kw, stride)
    xp = jnp.pad(x, ((0, 0), (pt, pb), (pleft, pright), (0, 0)))
    dy32 = dy.astype(jnp.float32)
    rows = []
    for i in range(kh):
        taps = []
        for j in range(kw):
            tap = lax.slice(
                xp,
                (0, i, j, 0),
                (b, i + (ho - 1) * stride + 1, j + (wo - 1) * stride + 1, c),
                (1, stride, stride, 1),
            )
            taps.append(jnp.sum(tap.astype(jnp.float32) * dy32, axis=(0, 1, 2)))
        rows.append(jnp.stack(taps))
    return jnp.stack(rows)[:, :, None, :]


def _next_pow2(n: int) -> int:
    return 1 << max(n - 1, 0).bit_length()


def blocks(out_width: int, channels: int) -> tuple[int, int] | None:
    """(block_w, block_c) of the kernel's [columns, channels] tiles, or None where Triton's
    power-of-two blocks cannot cover the layer (C not divisible by one, or an output row too
    wide for a tile of at least 8 channels): use tap_sums_weight_grad there."""
    block_w = _next_pow2(out_width)
    largest_pow2_divisor = channels & -channels
    block_c = min(largest_pow2_divisor, MAX_BLOCK_CHANNELS, max(MAX_TILE_ELEMENTS // block_w, 1))
    if block_c < min(8, channels):
        return None
    return block_w, block_c


def _kernel(x_ref, dy_ref, out_ref, *, geometry):
    """x_ref: [B', H', W / s, s * C] (columns split into s phases, so a strided tap is a
    contiguous load), dy_ref: [B', Ho', Wo', C], out_ref: [programs, kh * kw, C] float32.
    Program (g, channel block, r) sums images g * images_per_program ... and output rows
    r * rows_per_program ...; rows past Ho and images past B are masked."""
    (kh, kw, stride, pt, pleft, b, h, w, c, ho, wo, block_w, block_c, rows, images, origin) = (
        geometry
    )
    group, channel_block, row_block = pl.program_id(0), pl.program_id(1), pl.program_id(2)
    c0 = channel_block * block_c
    cols = jnp.arange(block_w)
    out_col_ok = cols < wo
    # Tap j reads column s*w + j - pleft = s*(w + shift) + phase of output column w.
    shifts = [(j - pleft) // stride for j in range(kw)]
    phases = [(j - pleft) % stride for j in range(kw)]
    in_cols = [cols * stride + j - pleft for j in range(kw)]
    in_col_ok = [(col >= 0) & (col < w) for col in in_cols]
    # Column starts as traced values: Pallas checks static slices against the array's bounds,
    # and these may start before column 0 or end past the last (the mask covers both).
    traced_zero = group * 0

    def row_step(n, sums):
        image = group * images + n // rows
        out_row = row_block * rows + n % rows
        row_ok = (out_row < ho) & (image < b)
        dy = plgpu.load(
            dy_ref.at[image, out_row, pl.ds(traced_zero, block_w), pl.ds(c0, block_c)],
            mask=(out_col_ok & row_ok)[:, None],
            other=0.0,
        ).astype(jnp.float32)
        new = []
        for i in range(kh):
            in_row = out_row * stride + (i - pt)
            in_row_ok = row_ok & (in_row >= 0) & (in_row < h)
            for j in range(kw):
                tap = plgpu.load(
                    x_ref.at[
                        image,
                        in_row + origin[0],
                        pl.ds(traced_zero + (shifts[j] + origin[1]), block_w),
                        pl.ds(c0 + phases[j] * c, block_c),
                    ],
                    mask=(in_col_ok[j] & in_row_ok)[:, None],
                    other=0.0,
                ).astype(jnp.float32)
                new.append(sums[i * kw + j] + jnp.sum(tap * dy, axis=0))
        return tuple(new)

    zeros = tuple(jnp.zeros((block_c,), jnp.float32) for _ in range(kh * kw))
    sums = lax.fori_loop(0, images * rows, row_step, zeros)
    program = group * pl.num_programs(2) + row_block
    for t in range(kh * kw):
        out_ref[program, t, pl.ds(c0, block_c)] = sums[t]


def _interpret() -> bool:
    return jax.default_backend() != "gpu"


def work_split(batch: int, out_rows: int, rows_per_program: int | None = None):
    """(rows, images) a program sums: ROW_ITERATIONS output rows, from several images where
    one has fewer rows, so that the [programs, 9, C] partial sums stay small beside x."""
    rows = min(rows_per_program or ROW_ITERATIONS, out_rows)
    images = 1 if rows < out_rows else max(1, min(batch, ROW_ITERATIONS // out_rows))
    return rows, images


@functools.partial(jax.jit, static_argnames=("kernel_hw", "stride", "rows_per_program"))
def pallas_weight_grad(x, dy, kernel_hw: tuple[int, int], stride: int, rows_per_program=None):
    """dk [kh, kw, 1, C] float32 of a SAME depthwise conv, as a Pallas kernel (module doc).

    x: [B, H, W, C]; dy: [B, Ho, Wo, C]; `blocks(Wo, C)` not None."""
    b, h, w, c = x.shape
    kh, kw = kernel_hw
    pt, _, ho = same_pads(h, kh, stride)
    pleft, _, wo = same_pads(w, kw, stride)
    if dy.shape != (b, ho, wo, c):
        raise ValueError(f"dy shape {dy.shape} is not the SAME output {(b, ho, wo, c)}")
    tiles = blocks(wo, c)
    if tiles is None:
        raise ValueError(f"{c} channels, {wo} output columns: no tile fits (see blocks)")
    block_w, block_c = tiles
    rows, images = work_split(b, ho, rows_per_program)
    row_blocks, groups = -(-ho // rows), -(-b // images)
    if w % stride:  # the phase view needs whole column groups (a copy, for odd widths only)
        x = jnp.pad(x, ((0, 0), (0, 0), (0, stride - w % stride), (0, 0)))
    phased = x.reshape(b, h, x.shape[2] // stride, stride * c)
    origin = (0, 0)
    if _interpret():
        # The interpreter clamps out-of-bounds reads: pad so every read lies inside.
        low = -((0 - pleft) // stride)  # columns (in phase groups) before the first
        rows_needed = (row_blocks * rows - 1) * stride + kh
        groups_needed = block_w + (kw - 1 - pleft) // stride + low
        extra_images = groups * images - b
        phased = jnp.pad(
            phased,
            (
                (0, extra_images),
                (pt, max(rows_needed - pt - h, 0)),
                (low, max(groups_needed - low - phased.shape[2], 0)),
                (0, 0),
            ),
        )
        dy = jnp.pad(
            dy, ((0, extra_images), (0, row_blocks * rows - ho), (0, block_w - wo), (0, 0))
        )
        origin = (pt, low)
    geometry = (kh, kw, stride, pt, pleft, b, h, w, c, ho, wo, block_w, block_c, rows, images,
                origin)  # fmt: skip
    partial = pl.pallas_call(
        functools.partial(_kernel, geometry=geometry),
        out_shape=jax.ShapeDtypeStruct((groups * row_blocks, kh * kw, c), jnp.float32),
        grid=(groups, c // block_c, row_blocks),
        interpret=_interpret(),
    )(phased, dy)
    return jnp.sum(partial, axis=0).reshape(kh, kw, 1, c)
