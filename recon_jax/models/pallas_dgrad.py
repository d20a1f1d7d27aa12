"""The input gradient of a strided SAME depthwise convolution as a Pallas kernel (issue #7,
session 42; RECON_DEPTHWISE_DGRAD=pallas).

Why: at stride 2 the "pallas" depthwise form took its input gradient from cuDNN's transposed
grouped convolution (`conv2d_c1_k1_nhwc_specialized`), 2.20 ms of the 51.2 ms bf16 step at
batch 1,024 on an H100 for the 8 strided layers (docs/BENCHMARKS.md run 24's profile) where
one read of dy and one write of dx move ~3 GB (~1 ms at the copy rate).

    dx[r, c] = sum of k[i, j] * dy[o, w] over o*s + i - pt = r, w*s + j - pl = c

For an input row r = s*q + e and column c = s*g + p the taps that reach it are fixed by the
phases (e, p): i = e + pt - s*(o - q), j = p + pl - s*(w - g), so dy's row and column are q and
g shifted by static offsets. A program walks q over a block of output rows (each q gives the s
input rows s*q .. s*q + s - 1) and g over column blocks, loads each distinct shifted dy tile
once an iteration (4 at stride 2 for the 3 x 3 kernel) and writes the s x s phase tiles of dx,
stored as [B, H, W / s, s * C] (columns split into phases, a free reshape of [B, H, W, C]).
Products and sums in float32, dx rounded once to dy's dtype, as cuDNN's bf16 kernel.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plgpu

from recon_jax.models import pallas_depthwise as pd
from recon_jax.models import pallas_walk


def fits(input_hw: tuple[int, int], channels: int, stride: int) -> bool:
    """Whether the kernel covers this layer: whole phase groups of columns (W % s == 0, so
    that the phased dx is a reshape) and a tile of at least 8 channels (pd.blocks)."""
    _, w = input_hw
    wo = -(-w // stride)
    return stride > 1 and w % stride == 0 and pd.blocks(wo, channels) is not None


def _taps(lay, e: int, p: int):
    """(i, j, row offset, column offset) of the taps reaching input phase (e, p): dy[q + dq,
    g + dg] * k[i, j] adds to dx[s*q + e, s*g + p]."""
    out = []
    for i in range(lay.kh):
        if (e + lay.pt - i) % lay.stride:
            continue
        for j in range(lay.kw):
            if (p + lay.pleft - j) % lay.stride:
                continue
            out.append((i, j, (e + lay.pt - i) // lay.stride, (p + lay.pleft - j) // lay.stride))
    return out


def _dgrad_kernel(dy_ref, k_ref, dx_ref, *, lay, interpret: bool, pad: int):
    group, channel_block, row_block = pl.program_id(0), pl.program_id(1), pl.program_id(2)
    c0 = channel_block * lay.block_c
    s = lay.stride
    weights = [k_ref[t, pl.ds(c0, lay.block_c)].astype(jnp.float32) for t in range(lay.kh * lay.kw)]
    phases = [(e, p, _taps(lay, e, p)) for e in range(s) for p in range(s)]

    def step(n, carry):
        image, row_in_block, g0, groups = pallas_walk.loop_position(lay, n, lay.rows, group)
        q = row_block * lay.rows + row_in_block
        ok = (q < lay.ho) & (image < lay.b)
        loaded = {}

        def dy_tile(dq, dg):
            if (dq, dg) not in loaded:
                row, cols = q + dq, groups + dg
                mask = (ok & (row >= 0) & (row < lay.ho))[None] & (cols >= 0) & (cols < lay.wo)
                loaded[dq, dg] = plgpu.load(
                    dy_ref.at[image, row + pad, pl.ds(g0 + dg + pad, lay.block_w),
                              pl.ds(c0, lay.block_c)],
                    mask=mask[:, None], other=0.0,
                ).astype(jnp.float32)  # fmt: skip
            return loaded[dq, dg]

        for e, p, taps in phases:
            acc = None
            for i, j, dq, dg in taps:
                term = dy_tile(dq, dg) * weights[i * lay.kw + j][None, :]
                acc = term if acc is None else acc + term
            row = q * s + e
            mask = (ok & (row < lay.h))[None] & (groups * s + p < lay.w)
            if acc is None:
                acc = jnp.zeros((lay.block_w, lay.block_c), jnp.float32)
            if interpret:
                row = jnp.minimum(row, dx_ref.shape[1] - 1)
            plgpu.store(
                dx_ref.at[image, row, pl.ds(g0, lay.block_w), pl.ds(p * lay.c + c0, lay.block_c)],
                acc.astype(dx_ref.dtype), mask=mask[:, None],
            )  # fmt: skip
        return carry

    lax.fori_loop(0, lay.images * lay.rows * lay.col_blocks, step, 0)


def pallas_strided_input_grad(dy, kernel, input_hw: tuple[int, int], stride: int):
    """dx [B, H, W, C] in dy's dtype of a SAME depthwise conv with kernel [kh, kw, 1, C] at
    `stride` > 1, for the cotangent dy [B, Ho, Wo, C]; needs fits(input_hw, C, stride). Tiles
    as the forward kernel's (pd.tiling("forward", B), column blocks included)."""
    return _dgrad(dy, kernel, tuple(input_hw), stride, pd.tiling("forward", dy.shape[0]))


@functools.partial(jax.jit, static_argnums=(2, 3, 4))
def _dgrad(dy, kernel, input_hw, stride, tiles):
    b, _, _, c = dy.shape
    h, w = input_hw
    if not fits(input_hw, c, stride):
        raise ValueError(f"{input_hw} at stride {stride}, {c} channels: the kernel does not fit")
    lay = pd.layout((b, h, w, c), kernel.shape[:2], stride, None, tiles)
    if dy.shape != (b, lay.ho, lay.wo, c):
        raise ValueError(f"dy shape {dy.shape} is not the SAME output {(b, lay.ho, lay.wo, c)}")
    interpret = pd._interpret()
    pad = 0
    rows_out = h
    if interpret:  # the interpreter reads and writes only inside the arrays: pad them
        pad = max(lay.kh, lay.kw)
        extra_images = lay.groups * lay.images - b
        dy = jnp.pad(dy, ((0, extra_images), (pad, pad + lay.row_blocks * lay.rows - lay.ho),
                          (pad, pad + lay.col_blocks * lay.block_w - lay.wo), (0, 0)))  # fmt: skip
        rows_out = lay.row_blocks * lay.rows * stride
    groups_out = lay.col_blocks * lay.block_w if interpret else w // stride
    images_out = lay.groups * lay.images if interpret else b
    dx = pl.pallas_call(
        functools.partial(_dgrad_kernel, lay=lay, interpret=interpret, pad=pad),
        out_shape=jax.ShapeDtypeStruct((images_out, rows_out, groups_out, stride * c), dy.dtype),
        grid=(lay.groups, c // lay.block_c, lay.row_blocks),
        interpret=interpret,
        compiler_params=None if interpret else plgpu.CompilerParams(num_warps=lay.num_warps),
    )(dy, kernel.reshape(lay.kh * lay.kw, c).astype(jnp.float32))
    dx = dx[:b, :h, : w // stride]
    return dx.reshape(b, h, w, c)
