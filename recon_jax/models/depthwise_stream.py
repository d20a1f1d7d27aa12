"""The Pallas depthwise kernels' "stream" walk: each input row loaded once per output row
block instead of once per tap row (issue #7, session 42; RECON_PALLAS_DW_WALK=stream).

Why: the "rows" walk of pallas_depthwise._walk computes output row o from the kh input rows
under it, loading kh x kw shifted tiles of x for every output row, so each element of x is
loaded kh x kw times at stride 1 (the neighbouring taps mostly hit the cache, but every load
is issued, and the BatchNorm fold normalises at every load: run 24's 0.67x). Here a program
walks its output rows keeping what the next rows need, so that at output row v only the rows
that no earlier output row used are loaded ("new" rows: tap rows i >= kh - s, i.e. one row
at stride 1, two at stride 2), kw shifted tiles each:

  forward      y[v] = carried[0] + sum over new rows of k[i, j] * x(i, j); each new row also
               feeds the M = (kh - 1) // s outputs after v (tap i - m*s for output v + m),
               whose partial sums are carried: M tiles
  weight grad  dk[i - m*s, j] += sum x(i, j) * dy[v + m] for each new row and m = 0..M: the
               dy rows v..v+M are carried (one loaded an iteration): M + 1 tiles

A run over one image's block of R output rows starts M rows early (outputs o0 - M .. o0 - 1,
never written: their rows are loaded so that the first real output has all of its rows), so
R + M iterations load s * kw tiles each: at stride 1, R = 16, 54 tile loads where the rows
walk loads 144. The products and their float32 order per output are those of the rows walk
up to the order of additions, and the same masks apply (SAME's zero rows and columns, rows
and columns past the output, images past the batch).
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import lax
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plgpu

from recon_jax.models import pallas_walk


def carried_rows(lay) -> int:
    """M: how many output rows after v a new input row of v still feeds."""
    return (lay.kh - 1) // lay.stride


def _new_taps(lay) -> list[int]:
    """The tap rows i whose input row v*s + i - pt no output before v reads."""
    return [i for i in range(lay.kh) if i >= lay.kh - lay.stride]


def walk(lay, x_ref, step, sums, state0, interpret: bool, fold=None):
    """Folds step over the program's (image, column block) runs and, in each, its output rows
    v = o0 - M .. o0 + R - 1: step(sums, state, v, valid, tiles, at) -> (sums, state), where
    tiles[(i, j)] is the float32 tile of x (fold(tile) where given; zero outside the image)
    under tap (i, j) of output row v for the new tap rows i, valid(q) the [block_w, 1] mask of
    output row q (inside this program's rows, the output and the batch), and at(q) the index
    of output row q's tile in an output-shaped array. state0: the state a run starts with.
    Returns (sums, the program's first channel)."""
    group, channel_block, row_block = pl.program_id(0), pl.program_id(1), pl.program_id(2)
    c0 = channel_block * lay.block_c
    m_rows = carried_rows(lay)
    o0 = row_block * lay.rows
    padded_rows = x_ref.shape[1]

    def run(n, sums):
        image, _, col0, cols = pallas_walk.loop_position(lay, n, 1, group)
        image_ok = image < lay.b
        col_ok = cols < lay.wo

        def valid(q):
            ok = image_ok & (q >= o0) & (q < o0 + lay.rows) & (q < lay.ho)
            return (col_ok & ok)[:, None]

        def at(q):
            if interpret:  # the interpreter cannot index out of bounds (masked or not)
                q = jnp.clip(q, 0, lay.row_blocks * lay.rows - 1)
            return (image, q, pl.ds(col0, lay.block_w), pl.ds(c0, lay.block_c))

        def row(t, carry):
            sums, state = carry
            v = o0 - m_rows + t
            tiles = {}
            for i in _new_taps(lay):
                in_row = v * lay.stride + (i - lay.pt)
                ok = image_ok & (in_row >= 0) & (in_row < lay.h)
                index_row = in_row + lay.origin[0]
                if interpret:
                    index_row = jnp.clip(index_row, 0, padded_rows - 1)
                for j in range(lay.kw):
                    tiles[i, j] = pallas_walk.load_input_tile(
                        lay, x_ref, image, index_row, ok, cols, col0, c0, j, fold
                    )
            return step(sums, state, v, valid, tiles, at)

        sums, _ = lax.fori_loop(0, lay.rows + m_rows, row, (sums, state0))
        return sums

    return lax.fori_loop(0, lay.images * lay.col_blocks, run, sums), c0


def forward_step(lay, weights, y_ref):
    """The forward's step: weights[t] the [block_c] float32 kernel of tap t = i * kw + j; the
    state is the partial sums of outputs v .. v + M - 1; sums are (sum(y), sum(y^2))."""
    m_rows = carried_rows(lay)
    new_taps = _new_taps(lay)

    def contribution(tiles, m):
        """What the new rows of v add to output v + m (taps i - m*s), or None."""
        acc = None
        for i in new_taps:
            tap_row = i - m * lay.stride
            if tap_row < 0:
                continue
            for j in range(lay.kw):
                term = tiles[i, j] * weights[tap_row * lay.kw + j][None, :]
                acc = term if acc is None else acc + term
        return acc

    def step(sums, state, v, valid, tiles, at):
        out = contribution(tiles, 0)
        if m_rows:
            out = state[0] + out
        new_state = []
        for m in range(1, m_rows + 1):
            add = contribution(tiles, m)
            base = state[m] if m < m_rows else None
            if add is None:
                add = jnp.zeros_like(out)
            new_state.append(add if base is None else base + add)
        mask = valid(v)
        y = out.astype(y_ref.dtype)
        plgpu.store(y_ref.at[at(v)], y, mask=mask)
        y32 = jnp.where(mask, y.astype(jnp.float32), 0.0)
        sums = (sums[0] + jnp.sum(y32, axis=0), sums[1] + jnp.sum(y32 * y32, axis=0))
        return sums, tuple(new_state)

    state0 = tuple(jnp.zeros((lay.block_w, lay.block_c), jnp.float32) for _ in range(m_rows))
    return step, state0


def grad_step(lay, dy_ref):
    """The weight gradient's step: the state is the dy tiles of outputs v .. v + M - 1 (zero
    outside this program's rows); sums are the kh * kw per-channel sums of x * dy."""
    m_rows = carried_rows(lay)
    new_taps = _new_taps(lay)

    def step(sums, state, v, valid, tiles, at):
        q = v + m_rows
        mask = valid(q)
        newest = plgpu.load(dy_ref.at[at(q)], mask=mask, other=0.0).astype(jnp.float32)
        dys = (*state, newest)  # outputs v .. v + M
        sums = list(sums)
        for i in new_taps:
            for m in range(m_rows + 1):
                tap_row = i - m * lay.stride
                if tap_row < 0:
                    continue
                for j in range(lay.kw):
                    t = tap_row * lay.kw + j
                    sums[t] = sums[t] + jnp.sum(tiles[i, j] * dys[m], axis=0)
        return tuple(sums), dys[1:]

    state0 = tuple(jnp.zeros((lay.block_w, lay.block_c), jnp.float32) for _ in range(m_rows))
    return step, state0
