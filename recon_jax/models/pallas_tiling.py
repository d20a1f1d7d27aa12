"""How the Pallas depthwise kernels (pallas_depthwise.py, depthwise_stream.py, pallas_dgrad.py)
cut a layer into tiles and programs: the measured default tilings, their overrides for
sweeps (RECON_PALLAS_DW_TILES, RECON_PALLAS_DW_COLS, RECON_PALLAS_DW_WALK) and the block
arithmetic (issue #7). Static Python only: nothing here is traced."""

from __future__ import annotations

import os

MAX_TILE_ELEMENTS = 4096
# Tilings (channels a tile at most, output rows a program, Triton warps), from the sweeps of
# docs/BENCHMARKS.md run 20 (one H100, the 13 paper layers alone at batch 128 and 512): one warp
# a program beat 2, 4 and 8 everywhere (a [block_w, C] tile is small, and more programs hide
# the loads' latency better than more warps a program); from batch 512, 16 rows a program with
# 128 channels a tile for the weight gradient and 64 for the forward; below, 8 rows and 128
# channels for both (fewer rows keep enough programs in flight on a smaller batch).
# The fourth number, K, is the widest column block: 0 = a tile spans the whole output row (a
# power of two at least Wo wide). The paper's rows are 5 x 2^n wide (80, 40, 20, 10, 5 at
# 160x120), so whole-row tiles leave 37.5% of their lanes masked in every layer; K > 0 walks
# the row in blocks of at most K columns that cover it with less waste (column_block); slower
# than whole rows at every tiling tried on an H200 (run 25), so the defaults keep K = 0.
GRAD_TILES = (128, 16, 1, 0)
FORWARD_TILES = (64, 16, 1, 0)
SMALL_BATCH = 512
SMALL_BATCH_TILES = (128, 8, 1, 0)
ROW_ITERATIONS = GRAD_TILES[1]


def tiling(kernel: str = "grad", batch: int | None = None) -> tuple[int, int, int, int]:
    """(channels a tile at most, output rows a program, Triton warps, columns a tile at most or
    0 for whole rows) of kernel "grad" or "forward" at this batch: the measured defaults above
    (their K from RECON_PALLAS_DW_COLS where set), or RECON_PALLAS_DW_TILES="C,R,W" or
    "C,R,W,K" (powers of two, K may be 0; both kernels; read when a step is traced) for
    sweeps."""
    if kernel not in ("grad", "forward"):
        raise ValueError(f"kernel must be grad or forward, not {kernel!r}")
    text = os.environ.get("RECON_PALLAS_DW_TILES", "")
    if not text:
        if batch is not None and batch < SMALL_BATCH:
            tiles = SMALL_BATCH_TILES
        else:
            tiles = GRAD_TILES if kernel == "grad" else FORWARD_TILES
        return (*tiles[:3], column_cap(tiles[3]))
    try:
        values = tuple(int(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) == 3:
        values = (*values, 0)
    pow2 = [v >= 1 and not v & (v - 1) for v in values]
    if len(values) != 4 or not all(pow2[:3]) or not (pow2[3] or values[3] == 0):
        raise ValueError(
            f"RECON_PALLAS_DW_TILES={text!r}: expected powers of two C,R,W or C,R,W,K (K may be 0)"
        )
    return values


WALKS = ("rows", "stream")


def walk_mode() -> str:
    """How a program walks its rows: "rows" (each output row loads the kh x kw tiles under it,
    _walk; the default) or "stream" (each input row loaded once, depthwise_stream.py):
    RECON_PALLAS_DW_WALK, read when a step is traced."""
    choice = os.environ.get("RECON_PALLAS_DW_WALK", "") or "rows"
    if choice not in WALKS:
        raise ValueError(f"RECON_PALLAS_DW_WALK must be rows or stream, not {choice!r}")
    return choice


def column_cap(default: int) -> int:
    """K of the default tilings: RECON_PALLAS_DW_COLS (0 or a power of two) where set, which
    changes only the column blocks of both kernels' measured defaults, else `default`."""
    text = os.environ.get("RECON_PALLAS_DW_COLS", "")
    if not text:
        return default
    try:
        cap = int(text)
    except ValueError:
        cap = -1
    if cap < 0 or cap & (cap - 1):
        raise ValueError(f"RECON_PALLAS_DW_COLS={text!r}: expected 0 or a power of two")
    return cap


def column_block(out_width: int, max_cols: int) -> int:
    """Output columns a tile: with max_cols 0 the whole row (the power of two >= out_width);
    else, of the powers of two from max_cols / 4 to max_cols (none wider than the row needs),
    the one whose whole blocks cover the row with the fewest columns, the widest on a tie:
    80 -> 16 and 10 -> 4 (3 blocks, 12 columns) at max_cols 16, 10 -> 2 at 8."""
    whole = _next_pow2(out_width)
    if max_cols <= 0:
        return whole
    top = min(max_cols, whole)
    options = [p for p in (top >> k for k in range(3)) if p >= 1]
    return min(options, key=lambda p: (-(-out_width // p) * p, -p))


def _next_pow2(n: int) -> int:
    return 1 << max(n - 1, 0).bit_length()


def blocks(out_width: int, channels: int, max_channels: int | None = None):
    """(block_w, block_c) of the kernel's [columns, channels] tiles, or None where Triton's
    power-of-two blocks cannot cover the layer (C not divisible by one, or an output row too
    wide for a tile of at least 8 channels): use tap_sums_weight_grad there. max_channels:
    the widest default tile's by default (whether a layer fits does not depend on it)."""
    block_w = _next_pow2(out_width)
    largest_pow2_divisor = channels & -channels
    max_channels = max_channels or max(GRAD_TILES[0], FORWARD_TILES[0], SMALL_BATCH_TILES[0])
    block_c = min(largest_pow2_divisor, max_channels, max(MAX_TILE_ELEMENTS // block_w, 1))
    if block_c < min(8, channels):
        return None
    return block_w, block_c


def work_split(batch: int, out_rows: int, rows_per_program=None, iterations=ROW_ITERATIONS):
    """(rows, images) a program walks: `iterations` output rows, from several images where one
    has fewer rows, so that the [programs, 9, C] partial sums stay small beside x."""
    rows = min(rows_per_program or iterations, out_rows)
    images = 1 if rows < out_rows else max(1, min(batch, iterations // out_rows))
    return rows, images
