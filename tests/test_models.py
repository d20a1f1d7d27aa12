import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from recon_jax.config import ModelConfig
from recon_jax.models import depthwise, mobilenet
from recon_jax.models.goal_model import (
    LatentGoalModel,
    count_params,
    prior_logpdf,
)


def _mobilenet_v1_params(in_ch, width=1.0, blocks=13):
    """Hand count: conv weights (no bias) + 2 BN params (scale, bias) per conv."""
    c = mobilenet.scaled(32, width)
    n = 3 * 3 * in_ch * c + 2 * c
    for cout_full, _ in mobilenet.MOBILENET_V1_BLOCKS[:blocks]:
        cout = mobilenet.scaled(cout_full, width)
        n += 3 * 3 * c + 2 * c  # depthwise
        n += c * cout + 2 * cout  # pointwise
        c = cout
    return n


def test_paper_config_shapes_and_param_count():
    cfg = ModelConfig()  # 160x120, width 1.0, 64-d latent
    model = nnx.eval_shape(lambda: LatentGoalModel(cfg, rngs=nnx.Rngs(0)))
    assert model.encoder_net.features == 1024 and model.decoder_net.features == 1024
    expected = (
        _mobilenet_v1_params(6)
        + (1024 * 128 + 128)  # encoder head -> mean, log-std of 64-d z
        + _mobilenet_v1_params(3)
        + (1088 * 6 + 6)  # decoder head on [E_t (1024) ++ z (64)] -> mean, log-std of 3-d
    )
    assert count_params(model) == expected == 6_552_550


def test_fewer_blocks_make_the_shallower_model_by_hand_count():
    from recon_jax.errors import UserError

    # 4 blocks end at (256, stride 2): width 0.5 -> 128 features; strides 2 * 1 * 2 * 1 * 2.
    cfg = ModelConfig(image_width=64, image_height=48, width=0.5, blocks=4)
    model = LatentGoalModel(cfg, rngs=nnx.Rngs(0))
    assert model.encoder_net.features == model.decoder_net.features == 128
    assert len(model.encoder_net.layers) == 1 + 2 * 4
    expected = (
        _mobilenet_v1_params(6, 0.5, 4)
        + (128 * 128 + 128)
        + _mobilenet_v1_params(3, 0.5, 4)
        + ((128 + 64) * 6 + 6)
    )
    assert count_params(model) == expected
    obs = jnp.zeros((2, 48, 64, 3), jnp.uint8)
    mean, _ = model.encode(obs, obs)
    assert mean.shape == (2, 64)
    # the analytic count by hand: stem, then (dw 3x3 + pw 1x1) per block at ceil(n / stride)
    h, w, c = 24, 32, 16
    total = h * w * c * 9 * 6
    for cout, stride in ((32, 1), (64, 2), (64, 1), (128, 2)):
        h, w = -(-h // stride), -(-w // stride)
        total += h * w * c * 9 + h * w * c * cout
        c = cout
    assert mobilenet.multiply_adds(6, 48, 64, 0.5, blocks=4) == total
    for bad in (0, 14, 2.0):
        with pytest.raises(UserError, match="model.blocks must be an integer from 1 to 13"):
            ModelConfig(blocks=bad)


@pytest.fixture(scope="module")
def small_model():
    cfg = ModelConfig(image_width=64, image_height=48, width=0.25)
    return LatentGoalModel(cfg, rngs=nnx.Rngs(0))


def test_forward_shapes(small_model):
    obs = jnp.zeros((2, 48, 64, 3), jnp.uint8)
    mean, log_std = small_model.encode(obs, obs)
    assert mean.shape == log_std.shape == (2, 64)
    dmean, dlog_std = small_model.decode(mean, obs)
    assert dmean.shape == dlog_std.shape == (2, 3)
    assert bool(jnp.all(jnp.isfinite(dmean)))


def test_prior_logpdf_matches_scipy():
    from scipy.stats import multivariate_normal

    z = jax.random.normal(jax.random.key(1), (5, 64))
    ref = multivariate_normal(mean=jnp.zeros(64), cov=jnp.eye(64)).logpdf(z)
    assert jnp.allclose(prior_logpdf(z), ref, atol=1e-3)


def _grouped_conv(x, kernel, stride):
    return jax.lax.conv_general_dilated(
        x, kernel, (stride, stride), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC"),
        feature_group_count=x.shape[-1],
    )  # fmt: skip


@pytest.mark.parametrize("hw,stride", [((7, 9), 1), ((7, 9), 2), ((8, 8), 2), ((6, 5), 1)])
def test_shifted_depthwise_equals_the_grouped_conv(hw, stride):
    kx, kk = jax.random.split(jax.random.key(0))
    x = jax.random.normal(kx, (2, *hw, 5))
    kernel = jax.random.normal(kk, (3, 3, 1, 5))
    want = _grouped_conv(x, kernel, stride)
    got = depthwise.shifted_depthwise(x, kernel, stride)
    assert got.shape == want.shape
    assert float(jnp.max(jnp.abs(got - want))) < 1e-5


@pytest.mark.parametrize(
    "mode", ["conv", "shift", "conv32", "mixed", "mixedtaps", "mixedpallas", "pallas"]
)
def test_depthwise_modes_compute_the_same_layer(mode, monkeypatch):
    layer = mobilenet.ConvBN(8, 8, 3, 2, groups=8, rngs=nnx.Rngs(1))
    x = jax.random.normal(jax.random.key(2), (2, 9, 11, 8))
    monkeypatch.setenv("RECON_DEPTHWISE", "conv")
    want = layer(x)
    monkeypatch.setenv("RECON_DEPTHWISE", mode)
    assert depthwise.depthwise_mode() == mode
    assert float(jnp.max(jnp.abs(layer(x) - want))) < 1e-5
    # bf16 compute: conv32 runs the grouped conv in float32, the output stays bfloat16.
    low = mobilenet.ConvBN(8, 8, 3, 2, groups=8, rngs=nnx.Rngs(1), dtype=jnp.bfloat16)
    y = low(x)
    assert y.dtype == jnp.bfloat16
    assert float(jnp.max(jnp.abs(y.astype(jnp.float32) - want))) < 0.1
    # The grouped conv's result type in the program: float32 for conv32, bf16 for conv and
    # mixed (whose float32 part is the weight gradient), none for shift (slices).
    graphdef, state = nnx.split(low)
    text = jax.jit(lambda st, x: nnx.merge(graphdef, st)(x)).lower(state, x).as_text()
    convs = [line.split("->")[-1] for line in text.splitlines() if "stablehlo.convolution" in line]
    kinds = {"conv32": ["f32"], "shift": [], "pallas": []}.get(mode, ["bf16"])
    assert [("f32" if "xf32>" in c else "bf16" if "xbf16>" in c else "?") for c in convs] == kinds


@pytest.mark.parametrize("weight_grad", ["conv32", "taps", "pallas"])
@pytest.mark.parametrize(
    ("stride", "dgrad"), [(1, "conv"), (2, "conv"), (2, "dilated"), (2, "pallas")]
)
def test_mixed_depthwise_gradients_equal_the_grouped_conv(stride, dgrad, weight_grad, monkeypatch):
    from recon_jax.models import pallas_depthwise

    monkeypatch.setenv("RECON_DEPTHWISE_DGRAD", dgrad)

    kernels, dgrads = [], _spy_strided_dgrad(monkeypatch)
    pallas = pallas_depthwise.pallas_weight_grad
    monkeypatch.setattr(
        pallas_depthwise, "pallas_weight_grad", lambda *a, **k: kernels.append(1) or pallas(*a, **k)
    )
    kx, kk, kc = jax.random.split(jax.random.key(4), 3)
    # odd widths; the Pallas input gradient needs whole phase groups (pallas_dgrad.fits)
    x = jax.random.normal(kx, (3, 9, 12 if dgrad == "pallas" else 11, 8))
    kernel = jax.random.normal(kk, (3, 3, 1, 8))
    cotangent = jax.random.normal(kc, _grouped_conv(x, kernel, stride).shape)

    def loss(fn, x, k):
        return jnp.sum(fn(x, k).astype(jnp.float32) * cotangent)

    want = jax.grad(lambda x, k: loss(lambda a, b: _grouped_conv(a, b, stride), x, k), (0, 1))(
        x, kernel
    )

    def form(a, b):
        return depthwise.mixed_depthwise(a, b, (stride, stride), weight_grad)

    mixed = jax.jit(jax.grad(lambda x, k: loss(form, x, k), (0, 1)))
    got = mixed(x, kernel)
    for g, w in zip(got, want, strict=True):
        assert g.dtype == jnp.float32
        assert float(jnp.max(jnp.abs(g - w))) < 1e-4
    # bf16 inputs: the input gradient stays bf16, the weight gradient is float32 and close to
    # the float32 one (only the forward's and dy's rounding to bf16 differ).
    dx, dk = mixed(x.astype(jnp.bfloat16), kernel)
    assert dx.dtype == jnp.bfloat16 and dk.dtype == jnp.float32
    assert float(jnp.max(jnp.abs(dk - want[1])) / jnp.max(jnp.abs(want[1]))) < 0.02
    assert len(kernels) == (2 if weight_grad == "pallas" else 0)  # traced once per dtype
    assert len(dgrads) == (2 if dgrad == "pallas" else 0)


def _spy_strided_dgrad(monkeypatch):
    """A list that grows by one at each trace of the Pallas strided input gradient."""
    from recon_jax.models import pallas_dgrad

    calls, kernel = [], pallas_dgrad.pallas_strided_input_grad
    monkeypatch.setattr(
        pallas_dgrad, "pallas_strided_input_grad", lambda *a: calls.append(1) or kernel(*a)
    )
    return calls


@pytest.mark.parametrize(
    ("stride", "dgrad"), [(1, "conv"), (2, "conv"), (2, "dilated"), (2, "pallas")]
)
def test_pallas_depthwise_layer_trains_like_the_grouped_conv(stride, dgrad, monkeypatch):
    # "pallas": the forward kernel's channel sums feed BatchNorm (its statistics pass skipped);
    # outputs, every gradient and the running statistics must match the grouped conv's layer.
    from recon_jax.models import pallas_depthwise

    monkeypatch.setenv("RECON_BATCHNORM", "fused")
    monkeypatch.setenv("RECON_DEPTHWISE_DGRAD", dgrad)
    width = 12 if dgrad == "pallas" else 11  # pallas_dgrad.fits needs whole phase groups
    x = jax.random.normal(jax.random.key(5), (3, 9, width, 16))
    cotangent = jax.random.normal(jax.random.key(6), (3, -(-9 // stride), -(-width // stride), 16))
    results, calls, dgrads = {}, [], _spy_strided_dgrad(monkeypatch)
    forward = pallas_depthwise.pallas_depthwise_forward
    monkeypatch.setattr(
        pallas_depthwise,
        "pallas_depthwise_forward",
        lambda *a, **k: calls.append(1) or forward(*a, **k),
    )
    for mode in ("conv", "pallas"):
        monkeypatch.setenv("RECON_DEPTHWISE", mode)
        layer = mobilenet.ConvBN(16, 16, 3, stride, groups=16, rngs=nnx.Rngs(1))
        graphdef, params, rest = nnx.split(layer, nnx.Param, ...)

        def loss(params, x, rest=rest, graphdef=graphdef):
            model = nnx.merge(graphdef, params, rest, copy=True)
            out = model(x)
            return jnp.sum(out * cotangent), (out, nnx.state(model, nnx.BatchStat))

        calls.clear()
        dgrads.clear()
        grads, (out, stats) = jax.grad(loss, argnums=(0, 1), has_aux=True)(params, x)
        # the forward, and at stride 1 the input gradient too
        assert len(calls) == (0 if mode == "conv" else 2 if stride == 1 else 1)
        assert len(dgrads) == (1 if mode == "pallas" and dgrad == "pallas" else 0)
        results[mode] = (out, grads, stats)
    pairs = zip(jax.tree.leaves(results["conv"]), jax.tree.leaves(results["pallas"]), strict=True)
    for want, got in pairs:
        assert float(jnp.max(jnp.abs(want - got))) < 1e-4 * (1 + float(jnp.max(jnp.abs(want))))


def test_batchnorm_folded_into_the_depthwise_read_trains_like_unfolded(monkeypatch):
    # RECON_BN_FOLD=1 (bn_fold.py): the stem's and pointwise layers' BatchNorm + ReLU6 applied
    # as the next Pallas depthwise kernel reads its input. Loss, every gradient and the running
    # statistics must be those of the unfolded layers; at blocks=2 the fold runs twice: stem ->
    # depthwise at stride 1, pointwise -> depthwise at stride 2.
    from recon_jax.models import bn_fold

    # bf16 with BatchNorm's sums as Pallas kernels: the GPU's form (a float32 "fused" run
    # agreed to 1.5e-6 too, session 41; not kept: ~15 s in Pallas's interpreter)
    dtype = jnp.bfloat16
    monkeypatch.setenv("RECON_DEPTHWISE", "pallas")
    monkeypatch.setenv("RECON_BATCHNORM", "pallas")
    folds = []
    fold = bn_fold.bn_relu6_depthwise
    monkeypatch.setattr(bn_fold, "bn_relu6_depthwise", lambda *a: folds.append(1) or fold(*a))
    x = jax.random.normal(jax.random.key(0), (2, 12, 16, 3))
    results = {}
    for flag in ("0", "1"):
        monkeypatch.setenv("RECON_BN_FOLD", flag)
        net = mobilenet.MobileNetV1(3, 0.25, rngs=nnx.Rngs(0), dtype=dtype, blocks=2)
        graphdef, params, rest = nnx.split(net, nnx.Param, ...)

        def loss(params, x, graphdef=graphdef, rest=rest):
            model = nnx.merge(graphdef, params, rest, copy=True)
            out = model(x).astype(jnp.float32)
            return jnp.sum(jnp.sin(3.0 * out)), nnx.state(model, nnx.BatchStat)

        folds.clear()
        (value, stats), grads = jax.value_and_grad(loss, has_aux=True)(params, x)
        results[flag] = (value, grads, stats)
        assert len(folds) == (2 if flag == "1" else 0)
        # evaluation (running averages) never folds
        evaluated = nnx.merge(graphdef, params, rest)
        evaluated.eval()
        evaluated(x)
        assert len(folds) == (2 if flag == "1" else 0)
    leaves = zip(jax.tree.leaves(results["0"]), jax.tree.leaves(results["1"]), strict=True)
    for want, got in leaves:
        want, got = np.asarray(want, np.float32), np.asarray(got, np.float32)
        assert np.max(np.abs(want - got)) <= 1e-5 * (1 + np.max(np.abs(want)))
    # the gradients are not all zero (a fold that cut the graph would agree only on zeros)
    assert min(float(jnp.max(jnp.abs(g))) for g in jax.tree.leaves(results["1"][1])) > 0


def test_batchnorm_fold_setting_is_checked(monkeypatch):
    from recon_jax.models import bn_fold

    monkeypatch.setenv("RECON_BN_FOLD", "yes")
    with pytest.raises(ValueError, match="RECON_BN_FOLD must be 0 or 1"):
        bn_fold.fold_enabled()


def test_auto_modes_by_backend_and_dtype(monkeypatch):
    # The measured defaults (module doc): shifted slices and cuDNN-free 1x1 convs on CPU; on
    # the GPU the grouped conv (bf16: float32 weight gradient only; float16: all float32),
    # and 1x1 convs as matmuls.
    monkeypatch.delenv("RECON_DEPTHWISE", raising=False)
    monkeypatch.delenv("RECON_POINTWISE", raising=False)
    assert depthwise.depthwise_mode(jnp.bfloat16) == "shift"
    assert mobilenet.pointwise_mode() == "conv"
    monkeypatch.setattr(mobilenet.jax, "default_backend", lambda: "gpu")
    assert depthwise.depthwise_mode(jnp.float32) == "conv"
    assert depthwise.depthwise_mode(jnp.bfloat16) == "mixed"
    # bf16 training at batch >= 512 on one GPU: the Pallas kernels; inference, a smaller batch
    # or several devices keep mixed.
    big = depthwise.PALLAS_MIN_BATCH
    monkeypatch.setattr(mobilenet.jax, "device_count", lambda: 1)
    assert depthwise.depthwise_mode(jnp.bfloat16, big, training=True) == "pallas"
    assert depthwise.depthwise_mode(jnp.bfloat16, big, training=False) == "mixed"
    assert depthwise.depthwise_mode(jnp.bfloat16, big // 2, training=True) == "mixed"
    assert depthwise.depthwise_mode(jnp.float32, big, training=True) == "conv"
    monkeypatch.setattr(mobilenet.jax, "device_count", lambda: 2)
    assert depthwise.depthwise_mode(jnp.bfloat16, big, training=True) == "mixed"
    assert depthwise.depthwise_mode(jnp.float16) == "conv32"
    assert mobilenet.pointwise_mode() == "dot"
    monkeypatch.setenv("RECON_DEPTHWISE", "conv")
    assert depthwise.depthwise_mode(jnp.bfloat16) == "conv"  # the override wins
    monkeypatch.setenv("RECON_DEPTHWISE", "cudnn")
    with pytest.raises(ValueError, match="RECON_DEPTHWISE must be"):
        depthwise.depthwise_mode(jnp.bfloat16)


def test_pointwise_as_dot_computes_the_same_layer(monkeypatch):
    layer = mobilenet.ConvBN(6, 10, 1, 1, rngs=nnx.Rngs(3))
    x = jax.random.normal(jax.random.key(4), (2, 5, 7, 6))
    monkeypatch.setenv("RECON_POINTWISE", "conv")
    want = layer(x)
    monkeypatch.setenv("RECON_POINTWISE", "dot")
    got = layer(x)
    assert got.shape == want.shape == (2, 5, 7, 10)
    assert float(jnp.max(jnp.abs(got - want))) < 1e-5
    layer.eval()  # (no batch-statistics update while tracing)
    program = str(jax.make_jaxpr(lambda v: layer(v))(x))
    assert "dot_general" in program and "conv_general" not in program
    # Strided or 3x3 layers keep the convolution whatever the setting.
    stem = mobilenet.ConvBN(3, 4, 3, 2, rngs=nnx.Rngs(5))
    x3 = x[..., :3]
    monkeypatch.setenv("RECON_POINTWISE", "conv")
    ref = stem(x3)
    monkeypatch.setenv("RECON_POINTWISE", "dot")
    assert float(jnp.max(jnp.abs(stem(x3) - ref))) == 0.0
    monkeypatch.setenv("RECON_POINTWISE", "gemm")
    with pytest.raises(ValueError, match="RECON_POINTWISE"):
        mobilenet.pointwise_mode()


def test_multiply_adds_match_the_mobilenet_paper():
    # Howard et al. 2017, Table 8: 1.0 MobileNet-224 has 569M mult-adds, of which its 1024 x 1000
    # classifier is 1.02M; at width 0.25, 41M (the classifier there: 0.26M).
    assert abs(mobilenet.multiply_adds(3, 224, 224) - (569e6 - 1.024e6)) < 2e6
    assert abs(mobilenet.multiply_adds(3, 224, 224, 0.25) - (41e6 - 0.256e6)) < 1e6


def _flax_bn_relu6(x, scale, bias):
    """The reference: flax's BatchNorm (batch statistics) + ReLU6, differentiated by JAX."""
    bn = nnx.BatchNorm(x.shape[-1], momentum=0.9, epsilon=1e-5, rngs=nnx.Rngs(0))
    bn.scale[...], bn.bias[...] = scale, bias
    return jax.nn.relu6(bn(x))


@pytest.mark.parametrize("mode", ["fused", "fuseddot", "pallas"])
def test_fused_batchnorm_matches_flax_values_and_gradients(mode, monkeypatch, pallas_calls):
    from recon_jax.models.fused_bn import batchnorm_relu6

    monkeypatch.setenv("RECON_BATCHNORM", mode)  # fuseddot: the channel sums as matmuls

    kx, ks, kb, kw = jax.random.split(jax.random.key(7), 4)
    # Offsets and a wide scale put many units in both clipped regions of ReLU6 (z < 0, z > 6).
    x = 3.0 + 2.0 * jax.random.normal(kx, (4, 5, 6, 16))
    scale = 4.0 * jax.random.normal(ks, (16,))
    bias = 3.0 * jax.random.normal(kb, (16,))
    w = jax.random.normal(kw, x.shape)  # a random cotangent: loss = sum(out * w)
    out, mean, var = batchnorm_relu6(x, scale, bias)
    want = _flax_bn_relu6(x, scale, bias)
    assert 0.1 < float(jnp.mean(want == 0.0)) < 0.6 and float(jnp.mean(want == 6.0)) > 0.05
    assert float(jnp.max(jnp.abs(out - want))) < 1e-4
    assert jnp.allclose(mean, x.mean((0, 1, 2)), atol=1e-5)
    assert jnp.allclose(var, x.var((0, 1, 2)), rtol=1e-4)

    def loss(f):
        return lambda x, s, b: jnp.sum(f(x, s, b) * w)

    got = jax.grad(loss(lambda *a: batchnorm_relu6(*a)[0]), argnums=(0, 1, 2))(x, scale, bias)
    ref = jax.grad(loss(_flax_bn_relu6), argnums=(0, 1, 2))(x, scale, bias)
    for g, r in zip(got, ref, strict=True):
        assert g.shape == r.shape
        assert float(jnp.max(jnp.abs(g - r))) < 1e-4 * (1.0 + float(jnp.max(jnp.abs(r))))
    # bfloat16 activations: output and input gradient in bfloat16, statistics in float32.
    x16 = x.astype(jnp.bfloat16)
    out16, mean16, _ = batchnorm_relu6(x16, scale, bias)
    assert out16.dtype == jnp.bfloat16 and mean16.dtype == jnp.float32
    # Against flax on the same bfloat16 input: only the output's rounding (6 x 2^-8) differs.
    want16 = _flax_bn_relu6(x16, scale, bias)
    assert float(jnp.max(jnp.abs(out16.astype(jnp.float32) - want16))) <= 6.0 / 256
    g16 = jax.grad(loss(lambda *a: batchnorm_relu6(*a)[0].astype(jnp.float32)))(
        x.astype(jnp.bfloat16), scale, bias
    )
    assert g16.dtype == jnp.bfloat16
    # pallas: rows 120 = 8 x 15, 16 channels: every sum above ran in the kernels.
    assert ("_grad_kernel" in pallas_calls) == (mode == "pallas")


@pytest.fixture
def pallas_calls(monkeypatch):
    """A list that grows by one per Pallas kernel traced (pallas_bn._call)."""
    from recon_jax.models import pallas_bn

    calls, call = [], pallas_bn._call

    def counted(*a, **k):
        calls.append(a[0].__name__)
        return call(*a, **k)

    monkeypatch.setattr(pallas_bn, "_call", counted)
    return calls


def test_pallas_channel_sums_match_numpy_over_many_tiles(pallas_calls):
    """The Pallas kernels (interpreted on the CPU) against float64 numpy sums, on a shape of
    several row and channel blocks, and their jnp fallback where no tile fits."""
    from recon_jax.models import pallas_bn

    # Tiles: powers of two dividing the rows, at most 8,192 elements; none for odd rows or
    # channel counts that are not powers of two.
    assert pallas_bn.tiles(2 * 5 * 8 * 6, 256) == (32, 128)  # rows 480 = 32 * 15
    assert pallas_bn.tiles(128 * 80 * 60, 32) == (256, 32)
    assert pallas_bn.tiles(128 * 20, 1024) == (64, 128)
    assert pallas_bn.tiles(3 * 5 * 7, 32) is None and pallas_bn.tiles(64, 24) is None
    rng = np.random.default_rng(3)
    for shape, tiled in [((2, 5, 8, 256), True), ((3, 5, 7, 32), False)]:  # 15 x 2 blocks
        pallas_calls.clear()
        x = (3.0 + 2.0 * rng.standard_normal(shape)).astype(np.float32)
        g = rng.standard_normal(shape).astype(np.float32)
        c = shape[-1]
        mean, rstd = rng.standard_normal(c), 0.5 + rng.random(c)
        scale, bias = 4.0 * rng.standard_normal(c), 3.0 * rng.standard_normal(c)
        for dtype in (jnp.float32, jnp.bfloat16):
            xs, gs = jnp.asarray(x, dtype), jnp.asarray(g, dtype)
            x64 = np.asarray(xs.astype(jnp.float32), np.float64).reshape(-1, c)
            g64 = np.asarray(gs.astype(jnp.float32), np.float64).reshape(-1, c)
            total, total_sq = jax.jit(pallas_bn.channel_stats)(xs)
            np.testing.assert_allclose(total, x64.sum(0), rtol=1e-5, atol=1e-3)
            np.testing.assert_allclose(total_sq, (x64**2).sum(0), rtol=1e-5, atol=1e-3)
            xhat = (x64 - mean) * rstd
            z = xhat * scale + bias
            dz = np.where((z > 0) & (z < 6), g64, 0.0)
            assert 0.1 < (dz == 0).mean() < 0.9  # both sides of the mask are exercised
            args = [jnp.asarray(v, jnp.float32) for v in (mean, rstd, scale, bias)]
            dbias, dscale = jax.jit(pallas_bn.channel_grad_sums)(gs, xs, *args)
            np.testing.assert_allclose(dbias, dz.sum(0), rtol=1e-4, atol=1e-3)
            np.testing.assert_allclose(dscale, (dz * xhat).sum(0), rtol=1e-4, atol=1e-3)
        assert pallas_calls == (["_stats_kernel", "_grad_kernel"] * 2 if tiled else [])


@pytest.mark.parametrize("fused", ["fused", "fuseddot", "pallas"])
def test_fused_batchnorm_layer_trains_like_flax(fused, monkeypatch, pallas_calls):
    # The same ConvBN layer, both modes: same output, same running statistics after an update,
    # same parameter gradients through the conv; eval mode ignores the setting. Output
    # [4, 4, 4, 16]: 64 rows of 16 channels, one Pallas tile.
    x = jax.random.normal(jax.random.key(8), (4, 8, 8, 6))
    grads, stats, outs = {}, {}, {}
    for mode in ("flax", fused):
        monkeypatch.setenv("RECON_BATCHNORM", mode)
        layer = mobilenet.ConvBN(6, 16, 3, 2, rngs=nnx.Rngs(9))
        graphdef, params, rest = nnx.split(layer, nnx.Param, ...)

        def loss(p, rest=rest, graphdef=graphdef):
            m = nnx.merge(graphdef, p, rest, copy=True)
            y = m(x)
            return jnp.sum(y * jnp.cos(y)), (y, nnx.state(m, nnx.BatchStat))

        (_, (outs[mode], stats[mode])), grads[mode] = jax.value_and_grad(loss, has_aux=True)(params)
    assert ("_grad_kernel" in pallas_calls) == (fused == "pallas")
    assert float(jnp.max(jnp.abs(outs[fused] - outs["flax"]))) < 1e-5
    for a, b in zip(jax.tree.leaves(stats[fused]), jax.tree.leaves(stats["flax"]), strict=True):
        assert float(jnp.max(jnp.abs(a - b))) < 1e-5
    for a, b in zip(jax.tree.leaves(grads[fused]), jax.tree.leaves(grads["flax"]), strict=True):
        assert float(jnp.max(jnp.abs(a - b))) < 1e-4 * (1.0 + float(jnp.max(jnp.abs(b))))
    monkeypatch.setenv("RECON_BATCHNORM", "fast")
    from recon_jax.models.fused_bn import batchnorm_mode

    with pytest.raises(ValueError, match="RECON_BATCHNORM"):
        batchnorm_mode()


def test_batchnorm_auto_is_pallas_for_bfloat16_on_one_gpu_only(monkeypatch):
    # The default follows run 15's measurement (bf16 on one H100); several devices keep flax's
    # BatchNorm, because the data-parallel step is partitioned by XLA, which cannot split a
    # Pallas call; float32 and the CPU keep it too.
    from recon_jax.models.fused_bn import batchnorm_mode

    monkeypatch.delenv("RECON_BATCHNORM", raising=False)
    assert batchnorm_mode(jnp.bfloat16) == "flax"  # this CPU
    for backend, devices, dtype, expected in [
        ("gpu", 1, jnp.bfloat16, "pallas"),
        ("gpu", 1, jnp.float32, "flax"),
        ("gpu", 2, jnp.bfloat16, "flax"),
        ("cpu", 1, jnp.bfloat16, "flax"),
    ]:
        monkeypatch.setattr(jax, "default_backend", lambda b=backend: b)
        monkeypatch.setattr(jax, "device_count", lambda n=devices: n)
        assert batchnorm_mode(dtype) == expected, (backend, devices, dtype)
    monkeypatch.setenv("RECON_BATCHNORM", "fused")  # an explicit choice wins everywhere
    assert batchnorm_mode(jnp.bfloat16) == "fused"


@pytest.fixture(scope="module")
def late_model():
    from test_export import calibrate_batchnorm, smooth_frames

    cfg = ModelConfig(image_width=64, image_height=48, width=0.25, encoder_fusion="late")
    return calibrate_batchnorm(LatentGoalModel(cfg, rngs=nnx.Rngs(3)), smooth_frames(16, cfg, 3))


@pytest.fixture(scope="module")
def late_outputs(late_model):
    """Everything the late-fusion tests compare, from ONE jitted call (eager MobileNet calls
    cost seconds each on CPU): encode, its parts, and node_pairs against pairwise encoding."""
    from recon_jax import agent_model as am

    rng = np.random.default_rng(0)
    obs = rng.integers(0, 256, (4, 48, 64, 3), dtype=np.uint8)
    nodes = rng.integers(0, 256, (4, 5, 48, 64, 3), dtype=np.uint8)

    @nnx.jit
    def run(m, obs, nodes):
        goal = obs[::-1]
        out = {"encode": m.encode(obs, goal), "one": m.encode(obs[1:2], goal[1:2])[0]}
        out["f_o"], out["f_g"] = m.frame_features(obs), m.frame_features(goal)
        out["pairs"] = am.node_pairs(m, obs, m.obs_features(obs), nodes, ("to", "from"))
        rep = jnp.repeat(obs, 5, axis=0)  # world w's obs once per node, as the nodes flattened
        flat = nodes.reshape(20, 48, 64, 3)
        out["to"] = am.encode_distance(m, rep, flat, m.obs_features(rep))
        out["from"] = am.encode_distance(m, flat, rep, m.obs_features(flat))
        return out

    return jax.device_get(run(late_model, obs, nodes))


def test_late_fusion_is_one_shared_trunk_and_a_pair_head(late_model, late_outputs):
    m, out = late_model, late_outputs
    # The trunk sees 3-channel frames; the pair head: layer norm (F scales, F offsets), a
    # hidden layer 4 F -> F on [n_o, n_g, n_o * n_g, |n_o - n_g|], then F -> 2 L.
    f, head = m.encoder_net.features, m.encoder_head
    assert head.hidden.kernel[...].shape == (4 * f, f)
    assert head.out.kernel[...].shape == (f, 2 * m.cfg.latent_dim)
    early = nnx.eval_shape(lambda: LatentGoalModel(
        ModelConfig(image_width=64, image_height=48, width=0.25), rngs=nnx.Rngs(0)))  # fmt: skip
    # Parameters: the stem conv loses 3 input channels (9 x 3 x 8 weights); the early head
    # F -> 2 L is replaced by the pair head.
    stem = mobilenet.scaled(32, 0.25)
    assert count_params(m) - count_params(early) == 2 * f + 4 * f * f + f - 9 * 3 * stem
    mean, log_std = out["encode"]

    # encode == the pair head, written out in numpy, on each frame's own features.
    def norm(x):
        x = x.astype(np.float64)
        mu, var = x.mean(-1, keepdims=True), x.var(-1, keepdims=True)
        return (x - mu) / np.sqrt(var + head.norm.epsilon) * np.asarray(
            head.norm.scale[...]) + np.asarray(head.norm.bias[...])  # fmt: skip

    def dense(layer, x):
        return x @ np.asarray(layer.kernel[...], np.float64) + np.asarray(layer.bias[...])

    n_o, n_g = norm(out["f_o"]), norm(out["f_g"])
    pair = np.concatenate([n_o, n_g, n_o * n_g, np.abs(n_o - n_g)], -1)
    want = dense(head.out, np.maximum(dense(head.hidden, pair), 0.0))
    np.testing.assert_allclose(mean, want[:, :64], atol=2e-4)
    np.testing.assert_allclose(log_std, np.clip(want[:, 64:], -7, 3), atol=2e-4)
    # A pair's encoding does not depend on the rest of the batch (eval mode).
    np.testing.assert_allclose(out["one"][0], mean[1], atol=2e-4)
    assert np.ptp(mean, axis=0).max() > 0.1  # the pairs differ


def test_late_fusion_node_pairs_match_pairwise_encoding(late_outputs):
    (mu_to, _, d_to), (mu_from, _, d_from) = late_outputs["pairs"]
    assert mu_to.shape == (4, 5, 64) and d_from.shape == (4, 5)
    # Values O(1): other batch sizes round differently in float32 (measured up to 4e-5).
    ref_to, ref_from = late_outputs["to"], late_outputs["from"]
    np.testing.assert_allclose(mu_to.reshape(20, 64), ref_to[0], atol=2e-4)
    np.testing.assert_allclose(d_to.reshape(20), ref_to[2], atol=2e-3)
    np.testing.assert_allclose(mu_from.reshape(20, 64), ref_from[0], atol=2e-4)
    np.testing.assert_allclose(d_from.reshape(20), ref_from[2], atol=2e-3)
    assert np.ptp(d_to) > 0.1  # distances differ across pairs


def test_unknown_fusion_is_a_user_error():
    from recon_jax.errors import UserError

    with pytest.raises(UserError, match="encoder_fusion"):
        ModelConfig(encoder_fusion="middle")


def test_image_input_norm_by_hand_and_blind_to_each_channels_exposure():
    from recon_jax.errors import UserError
    from recon_jax.models.goal_model import normalize_images, to_unit_float

    # One 2x2 picture, one channel: mean 0.5, var (0.25 + 0 + 0 + 0.25) / 4 = 0.125.
    x = jnp.array([[[[0.0], [0.5]], [[0.5], [1.0]]]])
    want = 0.5 * (np.array([-0.5, 0.0, 0.0, 0.5]) / np.sqrt(0.125 + 1e-5)).reshape(1, 2, 2, 1)
    np.testing.assert_allclose(normalize_images(x, "image"), want, rtol=1e-6)
    imgs = jnp.asarray(np.random.default_rng(0).integers(0, 256, (2, 6, 8, 3), dtype=np.uint8))
    np.testing.assert_array_equal(normalize_images(imgs, "unit"), to_unit_float(imgs))
    unit = imgs.astype(jnp.float32) / 255.0
    np.testing.assert_allclose(normalize_images(imgs, "image"), normalize_images(unit, "image"),
                               atol=1e-6)  # fmt: skip
    # Per channel: another gain and offset in each channel (a light's colour) changes nothing.
    # (Exact but for IMAGE_NORM_EPS, 0.3% of these channels' variances after the gains.)
    relit = unit * jnp.array([0.6, 0.8, 1.1]) + jnp.array([0.05, 0.0, 0.1])
    out = normalize_images(unit, "image")
    np.testing.assert_allclose(normalize_images(relit, "image"), out, atol=1e-3)
    np.testing.assert_allclose(out.mean(axis=(1, 2)), 0, atol=1e-6)
    np.testing.assert_allclose(out.std(axis=(1, 2)), 0.5, atol=2e-3)
    with pytest.raises(UserError, match="input_norm"):
        ModelConfig(input_norm="imagenet")


@pytest.mark.parametrize("hw", [(12, 16), (9, 11)])
@pytest.mark.parametrize("cin", [3, 6])
def test_stem_forms_equal_the_convolution_values_and_weight_gradients(cin, hw):
    from recon_jax.models import stem

    x = jax.random.normal(jax.random.key(7), (2, *hw, cin))
    kernel = jax.random.normal(jax.random.key(8), (3, 3, cin, 8))
    cotangent = jax.random.normal(jax.random.key(9), (2, -(-hw[0] // 2), -(-hw[1] // 2), 8))

    def value_and_grad(mode):
        def loss(k):
            y = stem.stem_conv(x, k, (2, 2), mode)
            return jnp.sum(y * cotangent), y

        (_, y), dk = jax.value_and_grad(loss, has_aux=True)(kernel)
        return y, dk

    want_y, want_dk = value_and_grad("conv")
    scale = float(jnp.max(jnp.abs(want_dk)))
    for mode in ("pad8", "patches"):
        y, dk = value_and_grad(mode)
        assert y.shape == want_y.shape and dk.shape == kernel.shape
        assert float(jnp.max(jnp.abs(y - want_y))) < 1e-4
        assert float(jnp.max(jnp.abs(dk - want_dk))) < 1e-5 * scale


def test_stem_mode_auto_rules_and_the_layer_it_gives(monkeypatch):
    from recon_jax.models import stem

    monkeypatch.delenv("RECON_STEM", raising=False)
    assert stem.stem_mode() == "conv"  # the CPU
    monkeypatch.setattr(stem.jax, "default_backend", lambda: "gpu")
    assert stem.stem_mode() == stem.DEFAULT_STEM == "pad8"
    monkeypatch.setenv("RECON_STEM", "im2col")
    with pytest.raises(ValueError, match="RECON_STEM must be"):
        stem.stem_mode()
    monkeypatch.undo()
    # The stem layer (conv + BN + ReLU6) in every form: the same outputs from the same kernel.
    layer = mobilenet.ConvBN(6, 8, 3, 2, rngs=nnx.Rngs(2))
    x = jax.random.normal(jax.random.key(3), (2, 9, 12, 6))
    outputs = {}
    for mode in stem.STEM_MODES:
        monkeypatch.setenv("RECON_STEM", mode)
        outputs[mode] = layer(x)
    for mode in ("pad8", "patches"):
        assert float(jnp.max(jnp.abs(outputs[mode] - outputs["conv"]))) < 1e-4


@pytest.mark.parametrize("hw", [(8, 10), (15, 20), (7, 9)])
@pytest.mark.parametrize("stride", [1, 2, 3])
def test_dilated_input_gradient_equals_the_transposed_grouped_conv(stride, hw, monkeypatch):
    x = jax.random.normal(jax.random.key(10), (2, *hw, 4))
    kernel = jax.random.normal(jax.random.key(11), (3, 3, 1, 4))
    y, vjp = jax.vjp(lambda a: _grouped_conv(a, kernel, stride), x)
    dy = jax.random.normal(jax.random.key(12), y.shape)
    (want,) = vjp(dy)
    got = depthwise.dilated_input_grad(dy, kernel, hw, stride)
    assert got.shape == x.shape and got.dtype == dy.dtype
    assert float(jnp.max(jnp.abs(got - want))) < 1e-5
    monkeypatch.setenv("RECON_DEPTHWISE_DGRAD", "bad")
    with pytest.raises(ValueError, match="RECON_DEPTHWISE_DGRAD must be"):
        depthwise.dgrad_mode()


def test_bfloat16_evaluation_normalises_in_float32():
    # Eval-mode BatchNorm of a bfloat16 layer: (y - mean) * rstd * scale + bias from the float32
    # statistics, rounded once to bfloat16 (flax's BatchNorm would cast the statistics and do
    # every step in bfloat16); in float32 exactly flax's.
    outs = {}
    for dtype in (jnp.float32, jnp.bfloat16):
        layer = mobilenet.ConvBN(8, 16, 1, 1, rngs=nnx.Rngs(0), dtype=dtype)
        keys = jax.random.split(jax.random.key(1), 4)
        layer.bn.mean[...] = 3.0 + jax.random.normal(keys[0], (16,))  # far from zero: bf16's
        layer.bn.var[...] = jnp.exp(jax.random.normal(keys[1], (16,)))  # x - mean cancels
        layer.bn.scale[...] = 1 + 0.3 * jax.random.normal(keys[2], (16,))
        layer.bn.bias[...] = 0.5 + 0.3 * jax.random.normal(keys[3], (16,))
        layer.eval()
        x = 2.0 + jax.random.normal(jax.random.key(5), (4, 6, 6, 8))
        y, _ = layer._convolve(x)
        bn = layer.bn
        by_hand = (y.astype(jnp.float32) - bn.mean[...]) / jnp.sqrt(bn.var[...] + 1e-5)
        by_hand = jnp.clip(by_hand * bn.scale[...] + bn.bias[...], 0.0, 6.0)
        outs[dtype] = (layer(x), jax.nn.relu6(bn(y)), by_hand)
    ours, flax_bn, _ = outs[jnp.float32]
    np.testing.assert_array_equal(np.asarray(ours), np.asarray(flax_bn))
    ours, flax_bn, by_hand = outs[jnp.bfloat16]
    assert ours.dtype == jnp.bfloat16
    # one rounding: within half a bfloat16 ulp of the float32 value (2^-9 relative) + slack
    err = jnp.abs(ours.astype(jnp.float32) - by_hand)
    assert float(jnp.max(err / (jnp.abs(by_hand) + 1e-3))) < 2.0**-8
    # flax's all-bfloat16 normalisation is measurably farther off on the same inputs
    flax_err = jnp.abs(flax_bn.astype(jnp.float32) - by_hand)
    assert float(jnp.max(flax_err)) > 2 * float(jnp.max(err))


def test_pallas_bfloat16_forward_convolves_with_the_rounded_kernel(monkeypatch):
    # "pallas" must compute the function "mixed" and cuDNN compute in bfloat16: the kernel
    # rounded to bfloat16, products and sums in float32, y rounded once (the weight gradient
    # stays float32). With the float32 kernel ~40% of the outputs differed by an ulp.
    x = jax.random.normal(jax.random.key(7), (2, 8, 8, 16)).astype(jnp.bfloat16)
    kernel = jax.random.normal(jax.random.key(8), (3, 3, 1, 16)) * 0.3
    y, _, _ = depthwise.pallas_depthwise_with_sums(x, kernel, 1)
    rounded = kernel.astype(jnp.bfloat16).astype(jnp.float32)
    want = depthwise.grouped_conv(x.astype(jnp.float32), rounded, (1, 1)).astype(jnp.bfloat16)
    differ = np.asarray(y != want)
    assert y.dtype == jnp.bfloat16 and differ.mean() < 0.02  # float32 sums in another order
    dk = jax.grad(lambda k: jnp.sum(depthwise.pallas_depthwise_with_sums(x, k, 1)[0]))(kernel)
    assert dk.dtype == jnp.float32
