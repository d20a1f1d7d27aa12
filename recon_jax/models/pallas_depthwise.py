"""The depthwise convolution as Pallas kernels: its weight gradient without float32 copies, and
its forward with BatchNorm's channel sums (issue #7).

Why: in the bf16 train step ("mixed" depthwise, depthwise.py) the weight gradient of the 26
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
                           channel block, block of output rows) walks 16 output rows (8
                           below batch 512; of one image, or of several where an image has
                           fewer), loads each dy row once and the kh x kw shifted x rows
                           (neighbouring taps hit the cache), and keeps the 9 per-channel
                           sums in registers; XLA then adds the [programs, 9, C] partial sums

  pallas_depthwise_forward the forward y = depthwise(x, k) in x's dtype (float32 products and
                           sums, as cuDNN's bf16 kernel), with the per-channel sum(y) and
                           sum(y^2) of the rounded y that training-mode BatchNorm reads
                           next, in the same pass (pallas_bn.channel_stats reads y again)

The kernels index the unpadded arrays and mask what lies outside the image, so nothing is
copied on the GPU. Pallas's interpreter (the CPU tests) cannot read out of bounds, so there
the wrapper pads x and dy first and the kernel is told where the image starts (the same
masks, the same arithmetic).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plgpu

from recon_jax.models import depthwise_stream, pallas_walk
from recon_jax.models.pallas_tiling import (  # noqa: F401 (re-exported: the kernels' API)
    FORWARD_TILES,
    GRAD_TILES,
    MAX_TILE_ELEMENTS,
    ROW_ITERATIONS,
    SMALL_BATCH,
    SMALL_BATCH_TILES,
    WALKS,
    blocks,
    column_block,
    column_cap,
    tiling,
    walk_mode,
    work_split,
)


def same_pads(size: int, kernel: int, stride: int) -> tuple[int, int, int]:
    """(low pad, high pad, output size) of XLA's SAME padding along one axis."""
    out = -(-size // stride)
    total = max((out - 1) * stride + kernel - size, 0)
    return total // 2, total - total // 2, out


def same_taps(x, kernel_hw: tuple[int, int], stride: int):
    """Yields (i, j, tap) for each kernel tap of a SAME conv: tap [B, Ho, Wo, C] is x (padded
    as XLA pads) at the input positions under tap (i, j) of every output position."""
    b, h, w, c = x.shape
    kh, kw = kernel_hw
    pt, pb, ho = same_pads(h, kh, stride)
    pleft, pright, wo = same_pads(w, kw, stride)
    xp = jnp.pad(x, ((0, 0), (pt, pb), (pleft, pright), (0, 0)))
    for i in range(kh):
        for j in range(kw):
            end = (b, i + (ho - 1) * stride + 1, j + (wo - 1) * stride + 1, c)
            yield i, j, lax.slice(xp, (0, i, j, 0), end, (1, stride, stride, 1))


def tap_sums_weight_grad(x, dy, kernel_hw: tuple[int, int], stride: int):
    """dk [kh, kw, 1, C] float32 of a SAME depthwise conv, as kh*kw sums in jnp.

    x: [B, H, W, C]; dy: [B, Ho, Wo, C] (any float dtypes)."""
    kh, kw = kernel_hw
    dy32 = dy.astype(jnp.float32)
    sums = [
        jnp.sum(tap.astype(jnp.float32) * dy32, axis=(0, 1, 2))
        for _, _, tap in same_taps(x, kernel_hw, stride)
    ]
    return jnp.stack(sums).reshape(kh, kw, 1, -1)


class Layout(NamedTuple):
    """How one SAME depthwise layer is cut into programs (all static ints)."""

    kh: int
    kw: int
    stride: int
    pt: int  # SAME's top and left pads
    pleft: int
    b: int
    h: int
    w: int
    c: int
    ho: int
    wo: int
    block_w: int  # output columns a tile (a power of two: >= wo, or col_blocks of them)
    block_c: int
    col_blocks: int  # column blocks a row (walked in the program's loop)
    rows: int  # output rows and images one program walks
    images: int
    row_blocks: int
    groups: int
    origin: tuple[int, int]  # where the image starts in the padded arrays (interpreter only)
    num_warps: int
    stream: bool  # the "stream" walk (depthwise_stream.py) instead of the "rows" walk


def layout(x_shape, kernel_hw, stride: int, rows_per_program=None, tiles=None, walk=None) -> Layout:
    """tiles: (channels a tile at most, output rows a program, warps, columns a tile at most
    or 0), tiling("grad", B)'s by default (a 3-tuple: whole rows); walk: "rows" or "stream",
    walk_mode()'s by default."""
    b, h, w, c = x_shape
    kh, kw = kernel_hw
    max_channels, iterations, num_warps, max_cols = (*(tiles or tiling("grad", b)), 0)[:4]
    pt, _, ho = same_pads(h, kh, stride)
    pleft, _, wo = same_pads(w, kw, stride)
    if blocks(wo, c, max_channels) is None:
        raise ValueError(f"{c} channels, {wo} output columns: no tile fits (see blocks)")
    block_w = column_block(wo, max_cols)
    largest_pow2_divisor = c & -c
    block_c = min(largest_pow2_divisor, max_channels, max(MAX_TILE_ELEMENTS // block_w, 1))
    rows, images = work_split(b, ho, rows_per_program, iterations)
    row_blocks, groups = -(-ho // rows), -(-b // images)
    origin = (pt, -((0 - pleft) // stride)) if _interpret() else (0, 0)
    return Layout(kh, kw, stride, pt, pleft, b, h, w, c, ho, wo, block_w, block_c,
                  -(-wo // block_w), rows, images, row_blocks, groups, origin,
                  num_warps, (walk or walk_mode()) == "stream")  # fmt: skip


def _phased_input(x, lay: Layout):
    """x as [B', H', W' / s, s * C]: columns split into s phases, so that a strided tap is a
    contiguous load (a free reshape; odd widths are padded to whole groups). In the
    interpreter, which clamps out-of-bounds reads, padded so every read lies inside."""
    s = lay.stride
    if lay.w % s:
        x = jnp.pad(x, ((0, 0), (0, 0), (0, s - lay.w % s), (0, 0)))
    phased = x.reshape(lay.b, lay.h, x.shape[2] // s, s * lay.c)
    if not _interpret():
        return phased
    rows_needed = (lay.row_blocks * lay.rows - 1) * s + lay.kh
    low = lay.origin[1]  # phase groups before column 0
    groups_needed = lay.col_blocks * lay.block_w + (lay.kw - 1 - lay.pleft) // s + low
    return jnp.pad(
        phased,
        (
            (0, lay.groups * lay.images - lay.b),
            (lay.pt, max(rows_needed - lay.pt - lay.h, 0)),
            (low, max(groups_needed - low - phased.shape[2], 0)),
            (0, 0),
        ),
    )


def _output_padding(lay: Layout):
    """Pads of an output-shaped array [B, Ho, Wo, C] to whole programs (interpreter only)."""
    return (
        (0, lay.groups * lay.images - lay.b),
        (0, lay.row_blocks * lay.rows - lay.ho),
        (0, lay.col_blocks * lay.block_w - lay.wo),
        (0, 0),
    )


def _walk(lay: Layout, x_ref, step, carry, affine_refs=None):
    """Folds step over the program's output rows, each in col_blocks column blocks:
    step(carry, out_tile, out_mask, load_tap) -> carry, where out_tile indexes the [block_w,
    block_c] tile of an output-shaped array
    ([B, Ho, Wo, C]: dy or y), out_mask marks its columns and rows inside the output, and
    load_tap(i, j) is the float32 tile of x under tap (i, j) of each output column (zero
    outside the image). With affine_refs (mean, a, bias: [C] float32 refs) the tile is the
    folded BatchNorm + ReLU6 of x instead (fold_input). Returns (carry, the program's first
    channel)."""
    group, channel_block, row_block = pl.program_id(0), pl.program_id(1), pl.program_id(2)
    c0 = channel_block * lay.block_c
    fold = _fold(lay, affine_refs)

    def row_step(n, carry):
        image, row, col0, cols = pallas_walk.loop_position(lay, n, lay.rows, group)
        out_row = row_block * lay.rows + row
        row_ok = (out_row < lay.ho) & (image < lay.b)

        def load_tap(i, j):
            in_row = out_row * lay.stride + (i - lay.pt)
            ok = row_ok & (in_row >= 0) & (in_row < lay.h)
            return pallas_walk.load_input_tile(
                lay, x_ref, image, in_row + lay.origin[0], ok, cols, col0, c0, j, fold
            )

        out_tile = (image, out_row, pl.ds(col0, lay.block_w), pl.ds(c0, lay.block_c))
        out_mask = ((cols < lay.wo) & row_ok)[:, None]
        return step(carry, out_tile, out_mask, load_tap)

    steps = lay.images * lay.rows * lay.col_blocks
    return lax.fori_loop(0, steps, row_step, carry), c0


def fold_input(x, mean, a, bias):
    """relu6((x - mean) * a + bias) computed in float32 and rounded to x's dtype, as float32:
    the folded BatchNorm + ReLU6 before the conv (a = rstd * scale), the same arithmetic as
    fused_bn.normalize_relu6 writing its bf16 output for the conv to read."""
    z = (x.astype(jnp.float32) - mean) * a + bias
    return jnp.clip(z, 0.0, 6.0).astype(x.dtype).astype(jnp.float32)


def _depthwise_grad_kernel(x_ref, dy_ref, *refs, lay: Layout, folded: bool):
    """out_ref [programs, kh * kw, C] float32: each program's 9 per-channel sums of x * dy
    (of fold_input(x) * dy where folded: refs then start with mean, a, bias)."""
    affine_refs, out_ref = (refs[:3], refs[3]) if folded else (None, refs[0])
    taps = [(i, j) for i in range(lay.kh) for j in range(lay.kw)]
    zeros = tuple(jnp.zeros((lay.block_c,), jnp.float32) for _ in taps)
    if lay.stream:
        step, state0 = depthwise_stream.grad_step(lay, dy_ref)
        sums, c0 = depthwise_stream.walk(
            lay, x_ref, step, zeros, state0, _interpret(), _fold(lay, affine_refs)
        )
    else:

        def step(sums, out_tile, out_mask, load_tap):
            dy = plgpu.load(dy_ref.at[out_tile], mask=out_mask, other=0.0).astype(jnp.float32)
            return tuple(
                total + jnp.sum(load_tap(i, j) * dy, axis=0)
                for total, (i, j) in zip(sums, taps, strict=True)
            )

        sums, c0 = _walk(lay, x_ref, step, zeros, affine_refs)
    for t in range(len(taps)):
        out_ref[_program(), t, pl.ds(c0, lay.block_c)] = sums[t]


def _depthwise_forward_kernel(x_ref, k_ref, *refs, lay: Layout, folded: bool):
    """y_ref: the output; stats_ref [programs, 2, C] float32: each program's sum(y), sum(y^2).
    Where folded, refs start with mean, a, bias and the conv reads fold_input(x)."""
    affine_refs, (y_ref, stats_ref) = (refs[:3], refs[3:]) if folded else (None, refs)
    c0 = pl.program_id(1) * lay.block_c
    taps = [(i, j) for i in range(lay.kh) for j in range(lay.kw)]
    weights = [k_ref[t, pl.ds(c0, lay.block_c)].astype(jnp.float32) for t in range(len(taps))]
    zeros = (jnp.zeros((lay.block_c,), jnp.float32),) * 2
    if lay.stream:
        step, state0 = depthwise_stream.forward_step(lay, weights, y_ref)
        (total, total_sq), c0 = depthwise_stream.walk(
            lay, x_ref, step, zeros, state0, _interpret(), _fold(lay, affine_refs)
        )
    else:

        def step(sums, out_tile, out_mask, load_tap):
            acc = None
            for weight, (i, j) in zip(weights, taps, strict=True):
                term = load_tap(i, j) * weight[None, :]
                acc = term if acc is None else acc + term
            y = acc.astype(y_ref.dtype)
            plgpu.store(y_ref.at[out_tile], y, mask=out_mask)
            # Columns past Wo still see the image's last columns: keep them out of the sums.
            y32 = jnp.where(out_mask, y.astype(jnp.float32), 0.0)
            return sums[0] + jnp.sum(y32, axis=0), sums[1] + jnp.sum(y32 * y32, axis=0)

        (total, total_sq), c0 = _walk(lay, x_ref, step, zeros, affine_refs)
    stats_ref[_program(), 0, pl.ds(c0, lay.block_c)] = total
    stats_ref[_program(), 1, pl.ds(c0, lay.block_c)] = total_sq


def _program():
    """This program's row of the [programs, ...] partial sums: (image group, row block)."""
    return pl.program_id(0) * pl.num_programs(2) + pl.program_id(2)


def _fold(lay: Layout, affine_refs):
    """tile -> fold_input(tile, mean, a, bias) of this program's channels, or None."""
    if affine_refs is None:
        return None
    c0 = pl.program_id(1) * lay.block_c
    affine = [ref[pl.ds(c0, lay.block_c)][None, :] for ref in affine_refs]
    return lambda tile: fold_input(tile, *affine)


def _interpret() -> bool:
    return jax.default_backend() != "gpu"


def _compiler_params(lay: Layout):
    return None if _interpret() else plgpu.CompilerParams(num_warps=lay.num_warps)


def _grid(lay: Layout):
    return (lay.groups, lay.c // lay.block_c, lay.row_blocks)


def _affine_args(affine, channels: int):
    """The fold's (mean, a, bias) as float32 [C] arrays, or () without a fold."""
    if affine is None:
        return ()
    return tuple(jnp.broadcast_to(v.astype(jnp.float32), (channels,)) for v in affine)


def pallas_weight_grad(
    x, dy, kernel_hw: tuple[int, int], stride: int, rows_per_program=None, affine=None
):
    """dk [kh, kw, 1, C] float32 of a SAME depthwise conv, as a Pallas kernel (module doc).

    x: [B, H, W, C]; dy: [B, Ho, Wo, C]; `blocks(Wo, C)` not None. affine: None, or (mean, a,
    bias) [C]: the conv's input is fold_input(x, mean, a, bias) (bn_fold.py)."""
    tiles = tiling("grad", x.shape[0])
    args = _affine_args(affine, x.shape[-1])
    walk = walk_mode()  # a static argument: the jit cache must tell the walks apart
    return _weight_grad(x, dy, tuple(kernel_hw), stride, rows_per_program, tiles, walk, *args)


@functools.partial(jax.jit, static_argnums=(2, 3, 4, 5, 6))
def _weight_grad(x, dy, kernel_hw, stride, rows_per_program, tiles, walk, *affine):
    lay = layout(x.shape, kernel_hw, stride, rows_per_program, tiles, walk)
    if dy.shape != (lay.b, lay.ho, lay.wo, lay.c):
        raise ValueError(
            f"dy shape {dy.shape} is not the SAME output {(lay.b, lay.ho, lay.wo, lay.c)}"
        )
    if _interpret():
        dy = jnp.pad(dy, _output_padding(lay))
    programs = lay.groups * lay.row_blocks
    partial = pl.pallas_call(
        functools.partial(_depthwise_grad_kernel, lay=lay, folded=bool(affine)),
        out_shape=jax.ShapeDtypeStruct((programs, lay.kh * lay.kw, lay.c), jnp.float32),
        grid=_grid(lay),
        interpret=_interpret(),
        compiler_params=_compiler_params(lay),
    )(_phased_input(x, lay), dy, *affine)
    return jnp.sum(partial, axis=0).reshape(lay.kh, lay.kw, 1, lay.c)


def pallas_depthwise_forward(x, kernel, stride: int, rows_per_program=None, affine=None):
    """(y [B, Ho, Wo, C] in x's dtype, sum(y) [C], sum(y^2) [C] float32) of a SAME depthwise
    conv with kernel [kh, kw, 1, C], as a Pallas kernel (module doc); `blocks(Wo, C)` not None.
    affine: None, or (mean, a, bias) [C]: convolve fold_input(x, mean, a, bias) (bn_fold.py)."""
    args = _affine_args(affine, x.shape[-1])
    tiles = tiling("forward", x.shape[0])
    return _forward(x, kernel, stride, rows_per_program, tiles, walk_mode(), *args)


@functools.partial(jax.jit, static_argnums=(2, 3, 4, 5))
def _forward(x, kernel, stride, rows_per_program, tiles, walk, *affine):
    lay = layout(x.shape, kernel.shape[:2], stride, rows_per_program, tiles, walk)
    programs = lay.groups * lay.row_blocks
    y_shape = (lay.b, lay.ho, lay.wo, lay.c)
    if _interpret():
        padded = [
            n + low + high for n, (low, high) in zip(y_shape, _output_padding(lay), strict=True)
        ]
        y_shape = tuple(padded)
    y, stats = pl.pallas_call(
        functools.partial(_depthwise_forward_kernel, lay=lay, folded=bool(affine)),
        out_shape=(
            jax.ShapeDtypeStruct(y_shape, x.dtype),
            jax.ShapeDtypeStruct((programs, 2, lay.c), jnp.float32),
        ),
        grid=_grid(lay),
        interpret=_interpret(),
        compiler_params=_compiler_params(lay),
    )(_phased_input(x, lay), kernel.reshape(lay.kh * lay.kw, lay.c).astype(jnp.float32), *affine)
    totals = jnp.sum(stats, axis=0)
    return y[: lay.b, : lay.ho, : lay.wo], totals[0], totals[1]
