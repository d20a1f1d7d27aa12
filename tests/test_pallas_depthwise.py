"""The depthwise weight gradient without float32 copies (recon_jax/models/pallas_depthwise.py)
against the float32 grouped convolution's own gradient, in Pallas's interpreter."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from recon_jax.models import pallas_depthwise
from recon_jax.models.depthwise import grouped_conv as _grouped_conv


def _reference(x, dy, kernel_hw, stride):
    kernel = jnp.zeros((*kernel_hw, 1, x.shape[-1]), jnp.float32)
    _, vjp = jax.vjp(lambda k: _grouped_conv(x.astype(jnp.float32), k, (stride, stride)), kernel)
    return vjp(dy.astype(jnp.float32))[0]


def test_same_pads_match_xla_by_hand():
    # 3 taps, stride 2 over 15 rows: 8 outputs need (8-1)*2+3 = 17 rows, one pad each side.
    assert pallas_depthwise.same_pads(15, 3, 2) == (1, 1, 8)
    assert pallas_depthwise.same_pads(20, 3, 2) == (0, 1, 10)  # (10-1)*2+3-20 = 1: high side
    assert pallas_depthwise.same_pads(60, 3, 1) == (1, 1, 60)


def test_work_split_by_hand():
    assert pallas_depthwise.work_split(512, 60, iterations=32) == (32, 1)  # 2 row blocks
    assert pallas_depthwise.work_split(512, 60) == (16, 1)  # the default: 16 rows, 4 blocks
    assert pallas_depthwise.work_split(512, 4, iterations=32) == (4, 8)  # 8 images of 4 rows
    assert pallas_depthwise.work_split(3, 4, iterations=32) == (4, 3)  # at most the batch
    assert pallas_depthwise.work_split(2, 7, rows_per_program=2) == (2, 1)


def test_blocks_cover_channels_by_powers_of_two():
    assert pallas_depthwise.blocks(60, 32) == (64, 32)
    assert pallas_depthwise.blocks(5, 1024) == (8, 128)
    assert pallas_depthwise.blocks(5, 1024, max_channels=64) == (8, 64)
    assert pallas_depthwise.blocks(10, 96) == (16, 32)  # largest power of two dividing 96
    assert pallas_depthwise.blocks(160, 64) == (256, 16)  # wide rows: fewer channels a tile
    assert pallas_depthwise.blocks(10, 6) is None  # 2 channels a tile: no


def test_column_blocks_by_hand():
    # Whole rows (K = 0): the power of two at least Wo wide, 37.5% masked at 80, 10 and 5.
    assert [pallas_depthwise.column_block(w, 0) for w in (80, 10, 5, 64)] == [128, 16, 8, 64]
    # K = 16: of 16, 8, 4 (none wider than the row needs) the fewest columns, widest on a tie.
    assert [pallas_depthwise.column_block(w, 16) for w in (80, 40, 20, 10, 5)] == [16, 8, 4, 4, 2]
    assert [pallas_depthwise.column_block(w, 8) for w in (80, 40, 20, 10, 5)] == [8, 8, 4, 2, 2]
    assert pallas_depthwise.column_block(3, 1) == 1
    lay = pallas_depthwise.layout((512, 60, 80, 32), (3, 3), 1, tiles=(128, 16, 1, 16))
    assert (lay.block_w, lay.col_blocks, lay.block_c) == (16, 5, 32)


# (B, H, W, C, stride, rows a program): odd widths (padded to whole phase groups), rows not a
# multiple of the row block, several channel blocks, 96 channels, a wide row.
SHAPES = [
    (2, 7, 9, 8, 1, None),
    (2, 7, 9, 8, 2, 2),
    (1, 15, 20, 32, 2, 3),
    (3, 5, 4, 128, 1, None),  # 3 images of 5 rows in one program
    (20, 3, 4, 16, 2, None),  # 2 rows: groups of 16 images, the second past the batch masked
    (1, 12, 10, 96, 1, 5),
    (1, 3, 150, 64, 1, None),
]


@pytest.mark.parametrize("shape", SHAPES, ids=str)
def test_weight_grads_match_the_grouped_conv(shape):
    b, h, w, c, stride, rows = shape
    rng = np.random.default_rng(sum(shape[:5]))
    x = jnp.asarray(rng.normal(size=(b, h, w, c)), jnp.bfloat16)
    ho, wo = -(-h // stride), -(-w // stride)
    dy = jnp.asarray(rng.normal(size=(b, ho, wo, c)), jnp.bfloat16)
    want = _reference(x, dy, (3, 3), stride)
    scale = float(jnp.max(jnp.abs(want)))
    taps = pallas_depthwise.tap_sums_weight_grad(x, dy, (3, 3), stride)
    kernel = pallas_depthwise.pallas_weight_grad(x, dy, (3, 3), stride, rows_per_program=rows)
    for got in (taps, kernel):
        assert got.shape == (3, 3, 1, c) and got.dtype == jnp.float32
        # Same bf16 products summed in float32 in another order.
        assert float(jnp.max(jnp.abs(got - want))) < 1e-5 * scale + 1e-5


def _random_case(shape, seed):
    """bf16 x [B, H, W, C], bf16 dy of its SAME output at the shape's stride, a float32 3x3
    kernel."""
    b, h, w, c, stride, _ = shape
    rng = np.random.default_rng(seed)
    x = jnp.asarray(rng.normal(size=(b, h, w, c)), jnp.bfloat16)
    dy = jnp.asarray(rng.normal(size=(b, -(-h // stride), -(-w // stride), c)), jnp.bfloat16)
    kernel = jnp.asarray(0.3 * rng.normal(size=(3, 3, 1, c)), jnp.float32)
    return x, dy, kernel


@pytest.mark.parametrize("shape", SHAPES[:4], ids=str)
def test_column_blocks_give_the_same_kernels(shape, monkeypatch):
    # K = 4: rows cut into blocks of 2 or 4 columns (masked past Wo), walked in the loop.
    x, dy, kernel = _random_case(shape, sum(shape[:5]) + 2)
    stride, rows = shape[4], shape[5]
    wo = dy.shape[2]
    want_dk = pallas_depthwise.pallas_weight_grad(x, dy, (3, 3), stride, rows_per_program=rows)
    want = pallas_depthwise.pallas_depthwise_forward(x, kernel, stride, rows_per_program=rows)
    monkeypatch.setenv("RECON_PALLAS_DW_TILES", "128,16,1,4")
    lay = pallas_depthwise.layout(x.shape, (3, 3), stride, rows)
    assert lay.col_blocks == -(-wo // lay.block_w) and lay.block_w <= 4
    got_dk = pallas_depthwise.pallas_weight_grad(x, dy, (3, 3), stride, rows_per_program=rows)
    got = pallas_depthwise.pallas_depthwise_forward(x, kernel, stride, rows_per_program=rows)
    scale = float(jnp.max(jnp.abs(want_dk)))
    assert float(jnp.max(jnp.abs(got_dk - want_dk))) < 1e-5 * scale + 1e-5
    np.testing.assert_array_equal(np.asarray(got[0], np.float32), np.asarray(want[0], np.float32))
    for g, ref in zip(got[1:], want[1:], strict=True):
        np.testing.assert_allclose(g, ref, rtol=1e-5, atol=1e-3)


def test_pallas_weight_grad_rejects_a_wrong_cotangent():
    x = jnp.zeros((1, 8, 8, 8))
    with pytest.raises(ValueError, match="SAME output"):
        pallas_depthwise.pallas_weight_grad(x, jnp.zeros((1, 8, 8, 8)), (3, 3), 2)


@pytest.mark.parametrize("shape", SHAPES[:5], ids=str)
def test_forward_matches_the_grouped_conv_and_sums_its_rounded_output(shape):
    b, h, w, c, stride, rows = shape
    rng = np.random.default_rng(sum(shape[:5]) + 1)
    x = jnp.asarray(rng.normal(size=(b, h, w, c)), jnp.bfloat16)
    kernel = jnp.asarray(0.3 * rng.normal(size=(3, 3, 1, c)), jnp.float32)
    y, total, total_sq = pallas_depthwise.pallas_depthwise_forward(
        x, kernel, stride, rows_per_program=rows
    )
    want = _grouped_conv(x.astype(jnp.float32), kernel, (stride, stride))
    assert y.shape == want.shape and y.dtype == jnp.bfloat16
    # float32 sums rounded once to bf16: within a bf16 rounding step of the float32 conv
    assert float(jnp.max(jnp.abs(y.astype(jnp.float32) - want))) <= 2**-7 * float(
        jnp.max(jnp.abs(want))
    )
    y32 = np.asarray(y, np.float64)
    np.testing.assert_allclose(total, y32.sum(axis=(0, 1, 2)), rtol=1e-5, atol=1e-3)
    np.testing.assert_allclose(total_sq, (y32**2).sum(axis=(0, 1, 2)), rtol=1e-5, atol=1e-3)


def test_tiling_from_the_environment_changes_the_cut_not_the_result(monkeypatch):
    rng = np.random.default_rng(3)
    x = jnp.asarray(rng.normal(size=(3, 10, 12, 32)), jnp.bfloat16)
    dy = jnp.asarray(rng.normal(size=(3, 5, 6, 32)), jnp.bfloat16)
    default = depthwise_grad_and_layout(x, dy)
    monkeypatch.setenv("RECON_PALLAS_DW_TILES", "8,2,2")
    assert pallas_depthwise.tiling() == (8, 2, 2, 0)  # no K: whole rows
    assert pallas_depthwise.tiling("forward", 4) == (8, 2, 2, 0)  # the override is for both
    other = depthwise_grad_and_layout(x, dy)
    assert (default[1].block_c, default[1].rows) == (32, 5)
    assert (other[1].block_c, other[1].rows, other[1].num_warps) == (8, 2, 2)
    np.testing.assert_allclose(other[0], default[0], rtol=1e-5, atol=1e-4)
    monkeypatch.setenv("RECON_PALLAS_DW_TILES", "8,2,2,2")
    blocked = depthwise_grad_and_layout(x, dy)
    assert (blocked[1].block_w, blocked[1].col_blocks) == (2, 3)  # 6 output columns
    np.testing.assert_allclose(blocked[0], default[0], rtol=1e-5, atol=1e-4)
    for bad in ("8,2", "8,3,2", "a,b,c", "8,2,2,3", "8,2,2,-1", "8,2,2,0,1"):
        monkeypatch.setenv("RECON_PALLAS_DW_TILES", bad)
        with pytest.raises(ValueError, match="RECON_PALLAS_DW_TILES"):
            pallas_depthwise.tiling()


def test_default_tilings_by_kernel_and_batch(monkeypatch):
    # The measured defaults (module constants): one warp; from batch 512 16 rows a program,
    # 128 channels a tile for the weight gradient and 64 for the forward; below, 8 rows, 128.
    monkeypatch.delenv("RECON_PALLAS_DW_TILES", raising=False)
    assert pallas_depthwise.tiling("grad", 512) == (128, 16, 1, 0)
    assert pallas_depthwise.tiling("forward", 1024) == (64, 16, 1, 0)
    assert pallas_depthwise.tiling("grad", 128) == (128, 8, 1, 0)
    assert pallas_depthwise.tiling("forward", 511) == (128, 8, 1, 0)
    lay = pallas_depthwise.layout((512, 60, 80, 256), (3, 3), 1)
    assert (lay.block_c, lay.rows, lay.images, lay.num_warps) == (32, 16, 1, 1)  # 128 cols
    assert (lay.block_w, lay.col_blocks) == (128, 1)
    # RECON_PALLAS_DW_COLS changes the defaults' column blocks only.
    monkeypatch.setenv("RECON_PALLAS_DW_COLS", "16")
    assert pallas_depthwise.tiling("grad", 512) == (128, 16, 1, 16)
    assert pallas_depthwise.tiling("forward", 128) == (128, 8, 1, 16)
    lay = pallas_depthwise.layout((512, 60, 80, 256), (3, 3), 1)
    assert (lay.block_w, lay.col_blocks, lay.block_c) == (16, 5, 128)
    for bad in ("3", "-2", "x"):
        monkeypatch.setenv("RECON_PALLAS_DW_COLS", bad)
        with pytest.raises(ValueError, match="RECON_PALLAS_DW_COLS"):
            pallas_depthwise.tiling()
    with pytest.raises(ValueError, match="grad or forward"):
        pallas_depthwise.tiling("backward", 8)


def depthwise_grad_and_layout(x, dy):
    lay = pallas_depthwise.layout(x.shape, (3, 3), 2)
    return pallas_depthwise.pallas_weight_grad(x, dy, (3, 3), 2), lay


@pytest.mark.parametrize(
    "cols,walk", [("0", "rows"), ("8", "rows"), ("0", "stream"), ("8", "stream")]
)
def test_kernels_lower_to_triton_for_every_paper_layer(monkeypatch, cols, walk):
    # The CPU runs the kernels in Pallas's interpreter; this lowers them as the GPU would
    # (Triton), with no GPU: session 35's first GPU call failed there ("_mod: i32 vs i1", jnp's
    # // and % inside the kernel), which the interpreter had not shown.
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
    import bench_depthwise

    monkeypatch.setattr(pallas_depthwise, "_interpret", lambda: False)
    monkeypatch.setenv("RECON_PALLAS_DW_COLS", cols)  # whole rows, and column blocks
    monkeypatch.setenv("RECON_PALLAS_DW_WALK", walk)
    for h, w, c, stride in bench_depthwise.depthwise_shapes(120, 160):
        x = jax.ShapeDtypeStruct((4, h, w, c), jnp.bfloat16)
        dy = jax.ShapeDtypeStruct((4, -(-h // stride), -(-w // stride), c), jnp.bfloat16)
        kernel = jax.ShapeDtypeStruct((3, 3, 1, c), jnp.float32)
        for fn, args in (
            (lambda a, b, s=stride: pallas_depthwise.pallas_weight_grad(a, b, (3, 3), s), (x, dy)),
            (
                lambda a, k, s=stride: pallas_depthwise.pallas_depthwise_forward(a, k, s),
                (x, kernel),
            ),
        ):
            text = jax.jit(fn).trace(*args).lower(lowering_platforms=("cuda",)).as_text()
            assert "custom_call @__gpu$xla.gpu.triton" in text


STREAM_CASES = [(shape, "4") for shape in SHAPES] + [(shape, "0") for shape in SHAPES[4:]]


@pytest.mark.parametrize(("shape", "cols"), STREAM_CASES, ids=str)
def test_stream_walk_gives_the_same_kernels(shape, cols, monkeypatch):
    # Each input row loaded once (depthwise_stream.py): the same sums in another order, the
    # same bf16 outputs, with whole rows and with column blocks.
    x, dy, kernel = _random_case(shape, sum(shape[:5]) + 3)
    stride, rows = shape[4], shape[5]
    want_dk = _reference(x, dy, (3, 3), stride)
    want_y = _grouped_conv(x.astype(jnp.float32), kernel, (stride, stride))
    rows_y, _, _ = pallas_depthwise.pallas_depthwise_forward(x, kernel, stride, rows)
    monkeypatch.setenv("RECON_PALLAS_DW_WALK", "stream")
    monkeypatch.setenv("RECON_PALLAS_DW_COLS", cols)
    assert pallas_depthwise.layout(x.shape, (3, 3), stride, rows).stream
    walks = _spy_stream_walk(monkeypatch)
    dk = pallas_depthwise.pallas_weight_grad(x, dy, (3, 3), stride, rows_per_program=rows)
    y, total, total_sq = pallas_depthwise.pallas_depthwise_forward(x, kernel, stride, rows)
    # both traced anew with the stream walk (the rows walk's compiled kernels are cached under
    # the same shapes: a jit cache blind to the walk reused them, session 42)
    assert len(walks) == 2
    scale = float(jnp.max(jnp.abs(want_dk)))
    assert float(jnp.max(jnp.abs(dk - want_dk))) < 1e-5 * scale + 1e-5
    assert y.shape == want_y.shape
    # float32 sums of the same 9 products in another order, rounded once to bf16: at most one
    # bf16 step from the rows walk's output
    step = 2**-7 * float(jnp.max(jnp.abs(want_y)))
    assert float(jnp.max(jnp.abs(y.astype(jnp.float32) - rows_y.astype(jnp.float32)))) <= step
    y32 = np.asarray(y, np.float64)
    np.testing.assert_allclose(total, y32.sum(axis=(0, 1, 2)), rtol=1e-5, atol=1e-3)
    np.testing.assert_allclose(total_sq, (y32**2).sum(axis=(0, 1, 2)), rtol=1e-5, atol=1e-3)
    monkeypatch.setenv("RECON_PALLAS_DW_WALK", "diagonal")
    with pytest.raises(ValueError, match="RECON_PALLAS_DW_WALK"):
        pallas_depthwise.walk_mode()


def _spy_stream_walk(monkeypatch):
    """A list that grows by one each time a kernel is traced with the stream walk."""
    from recon_jax.models import depthwise_stream

    calls, walk = [], depthwise_stream.walk
    monkeypatch.setattr(depthwise_stream, "walk", lambda *a, **k: calls.append(1) or walk(*a, **k))
    return calls


@pytest.mark.parametrize("stride", [1, 2])
def test_stream_walk_folds_batchnorm_as_the_rows_walk(stride, monkeypatch):
    # With the fold (bn_fold.py) each new tile is normalised once as it is loaded: the stream
    # walk must convolve the same relu6((x - mean) * a + bias), zero-padded after the affine.
    rng = np.random.default_rng(stride)
    x = jnp.asarray(rng.normal(size=(2, 9, 10, 16)), jnp.bfloat16)
    kernel = jnp.asarray(0.3 * rng.normal(size=(3, 3, 1, 16)), jnp.float32)
    dy = jnp.asarray(rng.normal(size=(2, -(-9 // stride), -(-10 // stride), 16)), jnp.bfloat16)
    affine = tuple(jnp.asarray(rng.normal(size=16), jnp.float32) for _ in range(3))
    results = {}
    walks = _spy_stream_walk(monkeypatch)
    for walk in ("rows", "stream"):
        monkeypatch.setenv("RECON_PALLAS_DW_WALK", walk)
        y, _, _ = pallas_depthwise.pallas_depthwise_forward(x, kernel, stride, affine=affine)
        dk = pallas_depthwise.pallas_weight_grad(x, dy, (3, 3), stride, affine=affine)
        results[walk] = (np.asarray(y, np.float32), np.asarray(dk))
    assert len(walks) == 2  # the stream walk's two kernels, traced (not the rows' reused)
    z = pallas_depthwise.fold_input(x, *(v[None, None, None, :] for v in affine))
    want_dk = _reference(z, dy, (3, 3), stride)
    (y_rows, dk_rows), (y_stream, dk_stream) = results["rows"], results["stream"]
    assert np.max(np.abs(y_stream - y_rows)) <= 2**-7 * np.max(np.abs(y_rows))
    np.testing.assert_allclose(dk_stream, want_dk, rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(dk_rows, want_dk, rtol=1e-5, atol=1e-4)
