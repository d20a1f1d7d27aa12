"""Traced pieces shared by the Pallas depthwise kernels' loops (pallas_depthwise._walk,
depthwise_stream.walk, pallas_dgrad): where step n of a program's loop is, and one masked load
of a shifted input tile. `lay` is a pallas_depthwise.Layout."""

from __future__ import annotations

import jax.numpy as jnp
from jax import lax
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plgpu


def loop_position(lay, n, rows: int, group):
    """(image, row within the program's block, first column, columns [block_w]) of step n of a
    loop over (image, `rows` rows, column block), the column block fastest so that the next
    block's taps find this one's rows in the cache (rows=1: a loop over images and column
    blocks). group: pl.program_id(0), read outside the loop (Pallas's interpreter has no
    program_id inside a loop body). lax's div/rem (n >= 0): Triton's lowering of jnp's floor
    // and % failed on the GPU (jax 0.11.2: "_mod: i32 vs i1")."""
    if lay.col_blocks == 1:  # whole rows: the loop as it was measured before column blocks
        col_block, n_row = group * 0, n  # traced, so that slices starting at -1 pass
    else:
        col_block = lax.rem(n, jnp.int32(lay.col_blocks))
        n_row = lax.div(n, jnp.int32(lay.col_blocks))
    if rows == 1:
        image, row = group * lay.images + n_row, n_row * 0
    else:
        image = group * lay.images + lax.div(n_row, jnp.int32(rows))
        row = lax.rem(n_row, jnp.int32(rows))
    # Column starts as traced values: Pallas checks static slices against the array's bounds,
    # and these may start before column 0 or end past the last (masks cover both).
    col0 = col_block * lay.block_w
    return image, row, col0, col0 + jnp.arange(lay.block_w)


def load_input_tile(lay, x_ref, image, index_row, row_ok, cols, col0, c0, j: int, fold=None):
    """The float32 [block_w, block_c] tile of the phased input x_ref under column tap j of
    output columns `cols` at array row index_row (zero where row_ok is false or the column lies
    outside the image); fold(tile) where given, masked after the affine (SAME's zero padding
    is of the normalised input, not of x). Tap j reads column s*w + j - pleft = s*(w + shift)
    + phase of output column w."""
    shift, phase = (j - lay.pleft) // lay.stride, (j - lay.pleft) % lay.stride
    in_col = cols * lay.stride + (j - lay.pleft)
    mask = ((in_col >= 0) & (in_col < lay.w) & row_ok)[:, None]
    tile = plgpu.load(
        x_ref.at[
            image,
            index_row,
            pl.ds(col0 + (shift + lay.origin[1]), lay.block_w),
            pl.ds(c0 + phase * lay.c, lay.block_c),
        ],
        mask=mask,
        other=0.0,
    )
    if fold is None:
        return tile.astype(jnp.float32)
    return jnp.where(mask, fold(tile), 0.0)
