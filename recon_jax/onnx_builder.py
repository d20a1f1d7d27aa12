"""Builds ONNX graphs of the latent goal model directly from its NNX weights (onnx.helper).

Why build the graph by hand rather than trace it with jax2onnx: the model is a fixed, small
architecture (MobileNet v1: Conv + BatchNorm + ReLU6, global mean pool, one dense head), so the
graph is ~100 lines to emit, and doing it ourselves
  * adds no dependency (jax2onnx 0.17.1 pins orbax-checkpoint < 0.11.37, which would downgrade the
    project's orbax 0.12.8; see reference/ecosystem.md section 3a),
  * folds every BatchNorm into its Conv (weights and bias in float64, then float32) and writes
    ReLU6 as Clip(0, 6), which onnxruntime and TensorRT fuse into the Conv (jax2onnx writes Max+Min,
    which ORT's CPU optimiser does not fuse),
  * takes NHWC images (uint8 or float) and transposes once to NCHW inside the graph, with a
    symbolic batch dimension and explicit pads equal to JAX's "SAME" padding,
  * pins the opset exactly (17 by default, for TensorRT on Jetson).
The price is that a change to the model's architecture needs a matching change here; the parity
check in `recon_jax.export` (onnxruntime vs JAX, max abs difference <= 1e-4) catches any drift.

Only numpy and onnx are used here: no JAX arrays are touched beyond `np.asarray` of the weights.
"""

from __future__ import annotations

import math

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from recon_jax.config import IMAGE_NORM_EPS

BATCH = "batch"  # name of the symbolic batch dimension


class GraphBuilder:
    """Accumulates nodes and initializers; `node()` returns the output name."""

    def __init__(self):
        self.nodes: list[onnx.NodeProto] = []
        self.initializers: list[onnx.TensorProto] = []
        self._count = 0

    def fresh(self, hint: str) -> str:
        self._count += 1
        return f"{hint}_{self._count}"

    def const(self, hint: str, value) -> str:
        name = self.fresh(hint)
        self.initializers.append(numpy_helper.from_array(np.asarray(value), name))
        return name

    def node(self, op: str, inputs: list[str], hint: str | None = None, n_out=1, **attrs):
        outs = [self.fresh(hint or op.lower()) for _ in range(n_out)]
        self.nodes.append(helper.make_node(op, inputs, outs, **attrs))
        return outs[0] if n_out == 1 else outs

    def rename(self, name: str, new: str) -> str:
        """Identity to a public output name."""
        self.nodes.append(helper.make_node("Identity", [name], [new]))
        return new


def same_pads(size: int, kernel: int, stride: int) -> tuple[int, int]:
    """(low, high) padding of XLA/JAX "SAME": the extra pixel goes at the end."""
    out = -(-size // stride)
    total = max((out - 1) * stride + kernel - size, 0)
    return total // 2, total - total // 2


def fold_conv_bn(conv, bn) -> tuple[np.ndarray, np.ndarray]:
    """Conv (no bias) + inference BatchNorm -> ONNX Conv weight [O, I/g, kh, kw], bias [O].

    y = scale * (conv(x) - mean) / sqrt(var + eps) + bias  ==  conv'(x) + b'.
    """
    kernel = np.asarray(conv.kernel.get_value(), np.float64)  # flax: [kh, kw, I/g, O]
    scale = np.asarray(bn.scale.get_value(), np.float64) if bn.use_scale else 1.0
    shift = np.asarray(bn.bias.get_value(), np.float64) if bn.use_bias else 0.0
    mean = np.asarray(bn.mean.get_value(), np.float64)
    var = np.asarray(bn.var.get_value(), np.float64)
    s = scale / np.sqrt(var + bn.epsilon)
    weight = np.transpose(kernel, (3, 2, 0, 1)) * s[:, None, None, None]
    bias = shift - mean * s
    return weight.astype(np.float32), bias.astype(np.float32)


def emit_normalize(
    g: GraphBuilder, name: str, uint8: bool, input_norm: str = "unit", height=None, width=None
) -> str:
    """NHWC image (uint8 [0, 255] or float [0, 1]) -> float NHWC as
    models.goal_model.normalize_images: "unit" to [-1, 1]; "image" standardised per picture and
    channel (height and width needed)."""
    x = name
    if uint8:
        x = g.node("Cast", [x], "as_float", to=TensorProto.FLOAT)
        x = g.node("Div", [x, g.const("c255", np.float32(255.0))], "unit")
    if input_norm == "image":
        if height is None or width is None:
            raise ValueError("input_norm 'image' needs the picture's height and width")
        # Means over the pixels as MatMuls with 1/W and 1/H rows (row means, then their mean),
        # not GlobalAveragePool or one MatMul over all H W pixels: onnxruntime sums those in
        # float32 in long runs (1.4e-5 and 6e-6 off the float64 result, against JAX's 2e-7),
        # which 27 layers amplify past the parity tolerance; runs of W and H terms are short.
        avg_w = g.const("img_avg_w", np.full((1, width), 1.0 / width, np.float32))
        avg_h = g.const("img_avg_h", np.full((1, height), 1.0 / height, np.float32))
        rows = g.const("img_rows", np.array([-1, height, 3], np.int64))
        back = g.const("img_back", np.array([-1, 1, 1, 3], np.int64))

        def pixel_mean(v, hint):  # [B, H, W, 3] -> [B, 1, 1, 3]
            row_means = g.node("Reshape", [g.node("MatMul", [avg_w, v], hint), rows], f"{hint}_r")
            return g.node("Reshape", [g.node("MatMul", [avg_h, row_means], hint), back], hint)

        centred = g.node("Sub", [x, pixel_mean(x, "img_mean")], "img_centred")
        var = pixel_mean(g.node("Mul", [centred, centred], "img_sq"), "img_var")
        var = g.node("Add", [var, g.const("img_eps", np.float32(IMAGE_NORM_EPS))], "img_var_eps")
        y = g.node("Div", [centred, g.node("Sqrt", [var], "img_std")], "img_normed")
        return g.node("Mul", [y, g.const("c_half", np.float32(0.5))], "img_half")
    if input_norm != "unit":
        raise ValueError(f"input_norm {input_norm!r}: not exportable")
    x = g.node("Mul", [x, g.const("c2", np.float32(2.0))], "scaled")
    x = g.node("Sub", [x, g.const("c1", np.float32(1.0))], "centered")
    return x


def emit_mobilenet(g: GraphBuilder, net, x: str, height: int, width: int) -> str:
    """MobileNetV1 on NCHW float x -> [B, features] (Conv+BN folded, Clip(0, 6), mean pool)."""
    lo6, hi6 = g.const("relu6_min", np.float32(0.0)), g.const("relu6_max", np.float32(6.0))
    h, w = height, width
    for layer in net.layers:
        conv, bn = layer.conv, layer.bn
        if conv.padding != "SAME" or conv.use_bias:
            raise ValueError(
                f"unsupported conv: padding={conv.padding!r}, use_bias={conv.use_bias}"
            )
        kh, kw = conv.kernel_size
        sh, sw = conv.strides
        (pt, pb), (pl, pr) = same_pads(h, kh, sh), same_pads(w, kw, sw)
        weight, bias = fold_conv_bn(conv, bn)
        x = g.node(
            "Conv",
            [x, g.const("w", weight), g.const("b", bias)],
            "conv",
            kernel_shape=[kh, kw],
            strides=[sh, sw],
            pads=[pt, pl, pb, pr],
            group=int(conv.feature_group_count),
        )
        x = g.node("Clip", [x, lo6, hi6], "relu6")
        h, w = -(-h // sh), -(-w // sw)
    x = g.node("GlobalAveragePool", [x], "pool")
    return g.node("Flatten", [x], "features", axis=1)


def emit_dense(g: GraphBuilder, linear, x: str) -> str:
    """nnx.Linear as Gemm (kernel is [in, out], so no transpose)."""
    kernel = np.asarray(linear.kernel.get_value(), np.float32)
    bias = np.asarray(linear.bias.get_value(), np.float32)
    return g.node("Gemm", [x, g.const("dense_w", kernel), g.const("dense_b", bias)], "dense")


def emit_layer_norm(g: GraphBuilder, norm, x: str) -> str:
    """nnx.LayerNorm over the last axis of [B, F], from opset-13 ops (LayerNormalization needs
    17): the means are MatMuls with a 1/F column, so the graph stays valid at every opset."""
    feats = int(norm.scale.get_value().shape[0])
    avg = g.const("avg", np.full((feats, 1), 1.0 / feats, np.float32))
    centred = g.node("Sub", [x, g.node("MatMul", [x, avg], "mean")], "centred")
    var = g.node("MatMul", [g.node("Mul", [centred, centred], "sq"), avg], "var")
    eps = g.const("eps", np.float32(norm.epsilon))
    std = g.node("Sqrt", [g.node("Add", [var, eps], "var_eps")], "std")
    scale = np.asarray(norm.scale.get_value(), np.float32)
    bias = np.asarray(norm.bias.get_value(), np.float32)
    y = g.node("Mul", [g.node("Div", [centred, std], "normed"), g.const("ln_scale", scale)])
    return g.node("Add", [y, g.const("ln_bias", bias)], "layer_norm")


def emit_pair_head(g: GraphBuilder, head, f_obs: str, f_goal: str) -> str:
    """models.goal_model.PairHead."""
    n_obs, n_goal = emit_layer_norm(g, head.norm, f_obs), emit_layer_norm(g, head.norm, f_goal)
    prod = g.node("Mul", [n_obs, n_goal], "product")
    diff = g.node("Abs", [g.node("Sub", [n_obs, n_goal], "diff")], "abs_diff")
    pair = g.node("Concat", [n_obs, n_goal, prod, diff], "pair_features", axis=1)
    hidden = g.node("Relu", [emit_dense(g, head.hidden, pair)], "hidden")
    return emit_dense(g, head.out, hidden)


def emit_gaussian_head(g: GraphBuilder, h: str, dim: int, log_std_bounds, split: bool) -> tuple:
    """[B, 2*dim] -> (mean, clipped log_std); without split, log_std is the constant lower bound."""
    lo, hi = (np.float32(v) for v in log_std_bounds)
    if split:
        mean, log_std = g.node(
            "Split", [h, g.const("split", np.array([dim, dim], np.int64))], "half", n_out=2, axis=1
        )
        log_std = g.node("Clip", [log_std, g.const("lo", lo), g.const("hi", hi)], "log_std")
        return mean, log_std
    zero = g.node("Mul", [h, g.const("zero", np.float32(0.0))], "zeros")
    return h, g.node("Add", [zero, g.const("lo", lo)], "log_std")


def image_input(name: str, height: int, width: int, uint8: bool) -> onnx.ValueInfoProto:
    elem = TensorProto.UINT8 if uint8 else TensorProto.FLOAT
    return helper.make_tensor_value_info(name, elem, [BATCH, height, width, 3])


def float_io(name: str, dim: int) -> onnx.ValueInfoProto:
    return helper.make_tensor_value_info(name, TensorProto.FLOAT, [BATCH, dim])


def finish(g: GraphBuilder, name: str, inputs, outputs, opset: int) -> onnx.ModelProto:
    graph = helper.make_graph(g.nodes, name, inputs, outputs, initializer=g.initializers)
    model = helper.make_model(
        graph,
        opset_imports=[helper.make_opsetid("", opset)],
        producer_name="recon_jax",
        # The oldest IR version that carries this opset (8 for opsets 15-18, 10 for 21):
        # older runtimes (Jetson's) reject newer IRs, and opsets above 17 got the installed
        # onnx's newest (14) before, which no older onnxruntime loads. Never below 8, which
        # opset 17 and below shipped with.
        ir_version=max(8, helper.find_min_ir_version_for([helper.make_opsetid("", opset)])),
    )
    onnx.checker.check_model(model, full_check=True)
    return model


def build_graphs(model, opset: int, uint8: bool, log_std_bounds) -> dict[str, onnx.ModelProto]:
    """All four graphs of a LatentGoalModel (its BatchNorms must hold trained running stats).

    encoder:          obs, goal [B,H,W,3]          -> mean, log_std [B,L]
    decoder:          z [B,L], obs [B,H,W,3]       -> mean, log_std [B,3]
    decoder_features: obs [B,H,W,3]                -> features [B,F]
    decoder_head:     z [B,L], features [B,F]      -> mean, log_std [B,3]
    """
    cfg = model.cfg
    hgt, wid, dim = cfg.image_height, cfg.image_width, cfg.latent_dim
    feat = model.decoder_net.features
    out_enc = [float_io("mean", dim), float_io("log_std", dim)]
    out_dec = [float_io("mean", 3), float_io("log_std", 3)]
    graphs = {}

    g = GraphBuilder()
    late = cfg.encoder_fusion == "late"
    norm = cfg.input_norm
    # Early fusion (the paper): frames stacked on channels. Late: stacked on the batch axis
    # through the one MobileNet (its weights emitted once), split back, then the PairHead as
    # LatentGoalModel.encode_frame_features.
    both = g.node(
        "Concat",
        [
            emit_normalize(g, "obs", uint8, norm, hgt, wid),
            emit_normalize(g, "goal", uint8, norm, hgt, wid),
        ],
        "stack",
        axis=0 if late else 3,
    )
    x = g.node("Transpose", [both], "nchw", perm=[0, 3, 1, 2])
    f = emit_mobilenet(g, model.encoder_net, x, hgt, wid)
    if late:
        f_obs, f_goal = g.node("Split", [f], "frame_features", n_out=2, axis=0)
        h = emit_pair_head(g, model.encoder_head, f_obs, f_goal)
    else:
        h = emit_dense(g, model.encoder_head, f)
    mean, log_std = emit_gaussian_head(g, h, dim, log_std_bounds, cfg.bottleneck)
    g.rename(mean, "mean"), g.rename(log_std, "log_std")
    ins = [image_input("obs", hgt, wid, uint8), image_input("goal", hgt, wid, uint8)]
    graphs["encoder"] = finish(g, "recon_encoder", ins, out_enc, opset)

    def decoder_head(g, z, features):
        h = g.node("Concat", [features, z], "joint", axis=1)
        mean, log_std = emit_gaussian_head(
            g, emit_dense(g, model.decoder_head, h), 3, log_std_bounds, True
        )
        g.rename(mean, "mean"), g.rename(log_std, "log_std")

    def decoder_features(g):
        obs = emit_normalize(g, "obs", uint8, norm, hgt, wid)
        x = g.node("Transpose", [obs], "nchw", perm=[0, 3, 1, 2])
        return emit_mobilenet(g, model.decoder_net, x, hgt, wid)

    g = GraphBuilder()
    decoder_head(g, "z", decoder_features(g))
    ins = [float_io("z", dim), image_input("obs", hgt, wid, uint8)]
    graphs["decoder"] = finish(g, "recon_decoder", ins, out_dec, opset)

    g = GraphBuilder()
    g.rename(decoder_features(g), "features")
    ins = [image_input("obs", hgt, wid, uint8)]
    graphs["decoder_features"] = finish(
        g, "recon_decoder_features", ins, [float_io("features", feat)], opset
    )

    g = GraphBuilder()
    decoder_head(g, "z", "features")
    graphs["decoder_head"] = finish(
        g, "recon_decoder_head", [float_io("z", dim), float_io("features", feat)], out_dec, opset
    )
    return graphs


def count_ops(model: onnx.ModelProto) -> dict[str, int]:
    """Op histogram, for metadata and tests."""
    out: dict[str, int] = {}
    for n in model.graph.node:
        out[n.op_type] = out.get(n.op_type, 0) + 1
    return dict(sorted(out.items()))


def param_count(model: onnx.ModelProto) -> int:
    return int(sum(math.prod(t.dims) for t in model.graph.initializer))
