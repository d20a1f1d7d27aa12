"""The strided depthwise input gradient as a Pallas kernel (recon_jax/models/pallas_dgrad.py)
against the grouped convolution's own input gradient, in Pallas's interpreter."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from recon_jax.models import pallas_depthwise, pallas_dgrad
from recon_jax.models.depthwise import grouped_conv


def _reference(dy, kernel, x_shape, stride):
    x = jnp.zeros(x_shape, jnp.float32)
    _, vjp = jax.vjp(lambda a: grouped_conv(a, kernel, (stride, stride)), x)
    return vjp(dy.astype(jnp.float32))[0]


def test_taps_of_each_phase_by_hand():
    # 3x3 at stride 2, SAME pads top 0 / left 0 (H = W = 60: one pad row at the bottom): even
    # rows get taps i = 0 (from output row q) and 2 (from q - 1), odd rows i = 1 (from q).
    lay = pallas_depthwise.layout((1, 60, 60, 8), (3, 3), 2)
    assert (lay.pt, lay.pleft) == (0, 0)
    assert pallas_dgrad._taps(lay, 1, 1) == [(1, 1, 0, 0)]
    assert pallas_dgrad._taps(lay, 0, 1) == [(0, 1, 0, 0), (2, 1, -1, 0)]
    lay = pallas_depthwise.layout((1, 15, 20, 8), (3, 3), 2)  # 15 rows: one pad row on top
    assert lay.pt == 1 and pallas_dgrad._taps(lay, 0, 0)[0] == (1, 0, 0, 0)
    assert sum(len(pallas_dgrad._taps(lay, e, p)) for e in (0, 1) for p in (0, 1)) == 9
    assert pallas_dgrad.fits((15, 20), 32, 2) and not pallas_dgrad.fits((15, 21), 32, 2)
    assert not pallas_dgrad.fits((16, 16), 32, 1)


# (B, H, W, C, tiles): odd and even heights (top pad 1 and 0), several channel blocks, column
# blocks, images grouped into one program (4 output rows), a batch not a multiple of them.
SHAPES = [
    (2, 15, 20, 32, None),
    (1, 8, 10, 64, None),
    (3, 12, 16, 16, (8, 4, 1, 2)),
    (5, 7, 4, 8, (8, 16, 1, 0)),
    (1, 30, 40, 128, (64, 16, 1, 8)),
]


@pytest.mark.parametrize("shape", SHAPES, ids=str)
def test_strided_input_grad_matches_the_grouped_conv(shape, monkeypatch):
    b, h, w, c, tiles = shape
    if tiles:
        monkeypatch.setenv("RECON_PALLAS_DW_TILES", ",".join(map(str, tiles)))
    rng = np.random.default_rng(sum(shape[:4]))
    dy = jnp.asarray(rng.normal(size=(b, -(-h // 2), w // 2, c)), jnp.bfloat16)
    kernel = jnp.asarray(0.3 * rng.normal(size=(3, 3, 1, c)), jnp.float32)
    want = _reference(dy, kernel, (b, h, w, c), 2)
    got = pallas_dgrad.pallas_strided_input_grad(dy, kernel, (h, w), 2)
    assert got.shape == (b, h, w, c) and got.dtype == jnp.bfloat16
    # float32 sums rounded once to bf16
    scale = float(jnp.max(jnp.abs(want)))
    assert float(jnp.max(jnp.abs(got.astype(jnp.float32) - want))) <= 2**-7 * scale


def test_strided_input_grad_refuses_what_it_cannot_cover():
    with pytest.raises(ValueError, match="does not fit"):
        pallas_dgrad.pallas_strided_input_grad(
            jnp.zeros((1, 4, 4, 8)), jnp.zeros((3, 3, 1, 8)), (7, 7), 2
        )
    with pytest.raises(ValueError, match="SAME output"):
        pallas_dgrad.pallas_strided_input_grad(
            jnp.zeros((1, 3, 4, 8)), jnp.zeros((3, 3, 1, 8)), (8, 8), 2
        )


@pytest.mark.parametrize("cols", ["0", "8"])
def test_kernel_lowers_to_triton_for_every_strided_paper_layer(monkeypatch, cols):
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
    import bench_depthwise

    monkeypatch.setattr(pallas_depthwise, "_interpret", lambda: False)
    monkeypatch.setenv("RECON_PALLAS_DW_COLS", cols)
    strided = [s for s in bench_depthwise.depthwise_shapes(120, 160) if s[3] > 1]
    assert len(strided) == 4
    for h, w, c, stride in strided:
        assert pallas_dgrad.fits((h, w), c, stride)
        dy = jax.ShapeDtypeStruct((4, -(-h // stride), -(-w // stride), c), jnp.bfloat16)
        kernel = jax.ShapeDtypeStruct((3, 3, 1, c), jnp.float32)
        fn = lambda d, k, h=h, w=w, s=stride: pallas_dgrad.pallas_strided_input_grad(  # noqa: E731
            d, k, (h, w), s
        )
        text = jax.jit(fn).trace(dy, kernel).lower(lowering_platforms=("cuda",)).as_text()
        assert "custom_call @__gpu$xla.gpu.triton" in text
