"""ONNX export: parity with JAX (batch 1 and > 1), graph structure, metadata, weights, errors."""

import dataclasses
import hashlib
import json
import math

import jax.numpy as jnp
import numpy as np
import onnx
import onnxruntime as ort
import pytest
from flax import nnx
from safetensors.numpy import load_file

from recon_jax import export, onnx_builder
from recon_jax.cli import main as cli_main
from recon_jax.config import ModelConfig
from recon_jax.errors import UserError
from recon_jax.models.goal_model import LatentGoalModel
from recon_jax.models.mobilenet import STEM_CHANNELS, scaled

CFG = ModelConfig(image_width=64, image_height=48, width=0.25, distance_scale=7.0)


def randomize_batchnorm(model, seed=0):
    """Non-trivial running stats (a fresh model has mean 0, var 1) so BN folding is exercised and
    activations stay O(1) through 27 layers (positive shifts keep ReLU6 units alive)."""
    rng = np.random.default_rng(seed)
    for net in (model.encoder_net, model.decoder_net):
        for layer in net.layers:
            bn, c = layer.bn, layer.bn.num_features
            bn.mean.set_value(jnp.asarray(rng.normal(0, 0.05, c), jnp.float32))
            bn.var.set_value(jnp.asarray(rng.uniform(0.5, 2.0, c), jnp.float32))
            bn.scale.set_value(jnp.asarray(rng.uniform(0.5, 1.0, c), jnp.float32))
            bn.bias.set_value(jnp.asarray(rng.uniform(0.0, 0.3, c), jnp.float32))
    return model


def calibrate_batchnorm(model, frames, nets=("encoder_net", "decoder_net")):
    """Running stats of `nets` = the batch statistics of `frames` (one train-mode pass at
    momentum 0), so their eval-mode activations are O(1) and depend on the input: a random
    27-layer MobileNet otherwise gives the same features for every frame."""
    for layer in (layer for net in nets for layer in getattr(model, net).layers):
        layer.bn.momentum = 0.0
    model.train()
    nnx.jit(lambda m, f: (m.encode(f, f[::-1]), m.obs_features(f)))(model, frames)
    model.eval()
    return model


def smooth_frames(n, cfg, seed=1):
    """Real-looking frames: smooth colour gradients with a horizon, not uniform noise."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0 : cfg.image_height, 0 : cfg.image_width] / max(cfg.image_shape[:2])
    out = []
    for _ in range(n):
        a = rng.uniform(0, 1, (3, 3))
        img = a[:, 0] * 200 * x[..., None] + a[:, 1] * 150 * y[..., None] + a[:, 2] * 50
        img[y > rng.uniform(0.3, 0.7)] *= 0.5  # ground darker than sky
        out.append(np.clip(img, 0, 255).astype(np.uint8))
    return np.stack(out)


@pytest.fixture(scope="module")
def model():
    # Calibrated (both MobileNets): uncalibrated, the 13-block encoder gave the same mean for
    # every pair to 5e-7 and the decoder the same features for every frame to 2e-6, so the
    # parity tests could not see the pictures (an obs/goal swap in the ONNX Concat passed).
    m = randomize_batchnorm(LatentGoalModel(CFG, rngs=nnx.Rngs(0)))
    return calibrate_batchnorm(m, smooth_frames(16, CFG, 3))


@pytest.fixture(scope="module")
def exported(model, tmp_path_factory):
    out = tmp_path_factory.mktemp("export")
    meta = export.export_model(
        model,
        CFG,
        out,
        # stop_confirm_steps and look_trigger_steps set, feasible_max_steps inf (= off)
        exploration={
            "delta1": 3.0,
            "stop_confirm_steps": 3,
            "feasible_max_steps": math.inf,
            "look_trigger_steps": 12.0,
        },
        parity_frames=smooth_frames(2, CFG),
        extra_metadata={"note": "test"},
    )
    return out, meta


def ort_session(path):
    return ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])


def test_same_pads_match_xla_same():
    # out = ceil(n / s); total = (out - 1) * s + k - n; the odd pixel goes at the end.
    assert onnx_builder.same_pads(48, 3, 2) == (0, 1)  # out 24: 23*2 + 3 - 48 = 1
    assert onnx_builder.same_pads(47, 3, 2) == (1, 1)  # out 24: 46 + 3 - 47 = 2
    assert onnx_builder.same_pads(5, 3, 1) == (1, 1)
    assert onnx_builder.same_pads(6, 1, 1) == (0, 0)


def test_parity_dynamic_batch(model, exported):
    out, _ = exported
    rng = np.random.default_rng(5)
    obs = rng.integers(0, 256, (5, *CFG.image_shape), dtype=np.uint8)
    goal = smooth_frames(5, CFG, seed=7)
    z = rng.standard_normal((5, CFG.latent_dim)).astype(np.float32)
    enc = ort_session(out / "encoder.onnx").run(None, {"obs": obs, "goal": goal})
    want_enc = model.encode(jnp.asarray(obs), jnp.asarray(goal))
    dec = ort_session(out / "decoder.onnx").run(None, {"z": z, "obs": obs})
    want_dec = model.decode(jnp.asarray(z), jnp.asarray(obs))
    feats = ort_session(out / "decoder_features.onnx").run(None, {"obs": obs})[0]
    want_feats = np.asarray(model.obs_features(jnp.asarray(obs)))
    head = ort_session(out / "decoder_head.onnx").run(None, {"z": z, "features": feats})
    pairs = [(enc, want_enc), (dec, want_dec), ([feats], [want_feats]), (head, want_dec)]
    for got, want in ((g, w) for gs, ws in pairs for g, w in zip(gs, ws, strict=True)):
        assert got.shape == np.shape(want)
        np.testing.assert_allclose(
            got, np.asarray(want), atol=export.PARITY_ATOL, rtol=export.PARITY_RTOL
        )
    # Outputs are O(1) (so the tolerance means something) and depend on the pictures: the
    # encoder's mean and the decoder's features vary across the batch by far more than it (the
    # decoder's mean would vary through z alone), and swapping o_t and o_g moves the latent.
    assert np.abs(enc[0]).max() > 0.1 and np.abs(dec[0]).max() > 0.1
    assert np.ptp(enc[0], axis=0).max() > 0.1 and np.ptp(feats, axis=0).max() > 0.1
    assert np.ptp(dec[0][:, 2]) > 1e-3
    swapped = ort_session(out / "encoder.onnx").run(None, {"obs": goal, "goal": obs})
    assert np.abs(swapped[0] - enc[0]).max() > 1e-2
    # Batch 1 and batch 5 agree row-wise (no cross-batch leakage through the dynamic dim).
    one = ort_session(out / "encoder.onnx").run(None, {"obs": obs[2:3], "goal": goal[2:3]})
    np.testing.assert_allclose(one[0][0], enc[0][2], atol=1e-5)


def test_graph_structure(exported):
    out, _ = exported
    g = onnx.load(out / "encoder.onnx")
    assert g.opset_import[0].version == 17
    dims = g.graph.input[0].type.tensor_type.shape.dim
    assert dims[0].dim_param == "batch" and [d.dim_value for d in dims[1:]] == [48, 64, 3]
    assert g.graph.input[0].type.tensor_type.elem_type == onnx.TensorProto.UINT8
    ops = onnx_builder.count_ops(g)
    # 1 stem + 13 * (depthwise + pointwise) convs, BN folded away, ReLU6 as Clip.
    assert ops["Conv"] == 27 and ops["Clip"] == 27 + 1 and "BatchNormalization" not in ops
    assert ops["Transpose"] == 1
    dw = [n for n in g.graph.node if n.op_type == "Conv"][1]
    # The first depthwise conv has one group per stem channel: scaled(32, 0.25) = 8.
    assert {a.name: a for a in dw.attribute}["group"].i == scaled(STEM_CHANNELS, CFG.width) == 8


def test_metadata(exported, model):
    out, meta = exported
    on_disk = json.loads((out / "metadata.json").read_text())
    assert on_disk == meta
    assert (meta["image_width"], meta["image_height"], meta["latent_dim"]) == (64, 48, 64)
    assert meta["distance_scale"] == 7.0 and meta["opset"] == 17
    assert meta["feature_dim"] == model.decoder_net.features
    assert meta["exploration"]["delta1"] == 3.0  # override
    assert meta["exploration"]["delta2"] == 15.0 and meta["exploration"]["eps"] == 1e-2
    assert meta["exploration"]["horizon_s"] == 5.0 and meta["exploration"]["rate_hz"] == 4.0
    # the stop test's and look-around's options: overrides, inf as null (strict JSON), defaults
    ex = meta["exploration"]
    assert (ex["stop_confirm_steps"], ex["look_trigger_steps"]) == (3, 12.0)
    assert ex["feasible_max_steps"] is None and ex["look_cooldown_s"] == 10.0
    json.loads((out / "metadata.json").read_text(), parse_constant=pytest.fail)  # no Infinity
    assert meta["decoder_outputs"] == ["linear", "angular", "distance_over_scale"]
    assert meta["note"] == "test" and meta["checkpoint"] is None
    assert meta["versions"]["onnxruntime"] == ort.__version__
    assert max(meta["parity"]["max_abs_diff"].values()) <= 1e-4
    for name in export.GRAPH_NAMES:
        path = out / meta["files"][name]["path"]
        assert meta["files"][name]["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()


def test_weights_safetensors(exported, model):
    out, _ = exported
    weights = load_file(str(out / "weights.safetensors"))
    flat = dict(nnx.to_flat_state(nnx.state(model)))
    assert len(weights) == len(flat)
    key = "encoder_net.layers.1.conv.kernel"
    np.testing.assert_array_equal(
        weights[key], np.asarray(flat[("encoder_net", "layers", 1, "conv", "kernel")].get_value())
    )
    assert "decoder_net.layers.0.bn.mean" in weights


def test_checkpoint_sha256(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "x.bin").write_bytes(b"abc")
    (tmp_path / "b.json").write_text("{}")
    want = hashlib.sha256(b"a/x.bin\0abc\0b.json\0{}\0").hexdigest()  # sorted relative paths
    assert export.checkpoint_sha256(tmp_path) == want
    (tmp_path / "b.json").write_text("{ }")
    assert export.checkpoint_sha256(tmp_path) != want


def test_parity_failure_is_a_user_error(model, exported, monkeypatch):
    out, _ = exported
    sessions = {n: ort_session(out / f"{n}.onnx") for n in export.GRAPH_NAMES}
    real_run = sessions["decoder"].run

    class Broken:  # a graph that is off by 1e-3 must be refused
        def run(self, names, feed):
            return [x + 1e-3 for x in real_run(names, feed)]

    sessions["decoder"] = Broken()
    with pytest.raises(UserError, match="parity check failed.*decoder"):
        export.parity_check(model, sessions, None)


def test_parity_allows_relative_rounding(model, exported, monkeypatch):
    # An output scaled by (1 + 1e-4) differs by 1e-4 |x|: inside atol + rtol |x| at any size,
    # while an absolute-only 1e-4 rule would refuse it wherever |x| > 1.
    out, _ = exported
    sessions = {n: ort_session(out / f"{n}.onnx") for n in export.GRAPH_NAMES}
    real_run = sessions["decoder"].run

    class Scaled:
        def run(self, names, feed):
            return [np.float32(1 + 1e-4) * (10 * x) for x in real_run(names, feed)]

    real_jax = export._jax_functions

    def jax_times_ten(m):
        run = real_jax(m)
        return lambda name, *a: [10 * x if name == "decoder" else x for x in run(name, *a)]

    sessions["decoder"] = Scaled()
    monkeypatch.setattr(export, "_jax_functions", jax_times_ten)
    worst = export.parity_check(model, sessions, None)
    assert worst["decoder"] > export.PARITY_ATOL  # the absolute rule alone would have failed


def test_bad_inputs(model, tmp_path, capsys):
    with pytest.raises(UserError, match="unknown exploration"):
        export.export_model(model, CFG, tmp_path / "x", exploration={"delta3": 1})
    with pytest.raises(UserError, match="opset"):
        export.export_model(model, CFG, tmp_path / "x", opset=9)
    # values the robot's Navigator could not use are refused here, not on the robot
    bad = [("delta1", "abc"), ("delta2", -1.0), ("eps", 1.5), ("horizon_s", float("inf")),
           ("map_capacity", 2.5), ("final_spin", 1), ("max_linear", True),
           ("stop_confirm_steps", 0.5), ("stop_confirm_steps", math.inf),
           ("feasible_max_steps", 0.0), ("feasible_max_steps", "far"),
           ("feasible_max_steps", math.nan), ("look_trigger_steps", math.inf),
           ("look_trigger_steps", None), ("look_cooldown_s", math.inf)]  # fmt: skip
    for key, value in bad:
        with pytest.raises(UserError, match=f"hyperparameter {key} must be"):
            export.export_model(model, CFG, tmp_path / "x", exploration={key: value})
    assert not (tmp_path / "x").exists()
    rc = cli_main(["export", "--checkpoint", str(tmp_path / "missing"), "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert rc == 2 and "checkpoint directory not found" in err and len(err.splitlines()) == 1


def test_cli_exports_a_checkpoint(model, tmp_path, capsys):
    from recon_jax.checkpoint import save_model_only

    ckpt = save_model_only(model, CFG, tmp_path / "ckpt")
    out = tmp_path / "out"
    rc = cli_main(["export", "--checkpoint", str(ckpt), "--out", str(out), "--opset", "17",
                   "--exploration", '{"eps": 0.05}'])  # fmt: skip
    assert rc == 0 and "parity max abs diff" in capsys.readouterr().out
    meta = json.loads((out / "metadata.json").read_text())
    assert meta["checkpoint"]["sha256"] == export.checkpoint_sha256(ckpt)
    assert meta["exploration"]["eps"] == 0.05
    (ckpt / "config").rename(tmp_path / "moved")  # an incomplete checkpoint: one-line error
    rc = cli_main(["export", "--checkpoint", str(ckpt), "--out", str(tmp_path / "out2")])
    err = capsys.readouterr().err
    assert rc == 2 and len(err.splitlines()) == 1 and not (tmp_path / "out2").exists()


def test_late_fusion_encoder_exports_with_parity(tmp_path):
    cfg = ModelConfig(image_width=64, image_height=48, width=0.25, encoder_fusion="late", blocks=4)
    # The encoder calibrated (outputs O(1) that differ across pairs); the decoder as the
    # module's fixture (its features O(1e-2), inside the 1e-4 parity tolerance).
    m = randomize_batchnorm(LatentGoalModel(cfg, rngs=nnx.Rngs(4)), seed=2)
    m = calibrate_batchnorm(m, smooth_frames(16, cfg, 3), nets=("encoder_net",))
    export.export_model(m, cfg, tmp_path, parity_frames=smooth_frames(2, cfg))
    enc = onnx.load(str(tmp_path / "encoder.onnx"))
    ops = onnx_builder.count_ops(enc)
    # Split: the frames after the one shared trunk, and the head into mean and log-std.
    assert ops["Split"] == 2 and ops["Mul"] >= 1
    # One trunk's weights: as many Conv nodes as the early-fusion encoder has.
    assert ops["Conv"] == len(m.encoder_net.layers)
    rng = np.random.default_rng(6)
    obs = rng.integers(0, 256, (3, *cfg.image_shape), dtype=np.uint8)
    goal = smooth_frames(3, cfg, seed=8)
    got = ort_session(tmp_path / "encoder.onnx").run(None, {"obs": obs, "goal": goal})
    want = m.encode(jnp.asarray(obs), jnp.asarray(goal))
    # The pair head's layer norm divides by the std of the pooled features, which scales up
    # float32 rounding of the trunk: outputs O(1) differed by up to 1.03e-4 (CI, 2-core CPU).
    for g, w in zip(got, want, strict=True):
        np.testing.assert_allclose(
            g, np.asarray(w), atol=export.PARITY_ATOL, rtol=export.PARITY_RTOL
        )
    assert np.ptp(got[0], axis=0).max() > 0.1  # the pairs differ


def test_image_input_norm_exports_with_parity_and_ignores_the_light(tmp_path):
    cfg = ModelConfig(image_width=64, image_height=48, width=0.25, input_norm="image", blocks=4)
    m = randomize_batchnorm(LatentGoalModel(cfg, rngs=nnx.Rngs(4)), seed=2)
    m = calibrate_batchnorm(m, smooth_frames(16, cfg, 3), nets=("encoder_net",))
    export.export_model(m, cfg, tmp_path, parity_frames=smooth_frames(2, cfg))
    meta = json.loads((tmp_path / "metadata.json").read_text())
    assert "per picture and channel" in meta["normalization"]["formula"]
    assert meta["model_config"]["input_norm"] == "image"
    enc = onnx.load(str(tmp_path / "encoder.onnx"))
    assert onnx_builder.count_ops(enc)["MatMul"] >= 8  # mean and var of two pictures, 2 each
    obs, goal = smooth_frames(3, cfg, seed=6), smooth_frames(3, cfg, seed=8)
    got = ort_session(tmp_path / "encoder.onnx").run(None, {"obs": obs, "goal": goal})
    want = m.encode(jnp.asarray(obs), jnp.asarray(goal))
    for g, w in zip(got, want, strict=True):
        np.testing.assert_allclose(
            g, np.asarray(w), atol=export.PARITY_ATOL, rtol=export.PARITY_RTOL
        )
    dec = ort_session(tmp_path / "decoder.onnx")
    z = np.asarray(want[0])
    np.testing.assert_allclose(dec.run(None, {"z": z, "obs": obs})[0],
                               np.asarray(m.decode(jnp.asarray(z), jnp.asarray(obs))[0]),
                               atol=export.PARITY_ATOL, rtol=export.PARITY_RTOL)  # fmt: skip

    # The point of it: o_t under a darker, bluer light moves the latent far less than another
    # place does (float pictures, no rounding; what is left is IMAGE_NORM_EPS's 0.7% of the
    # variances, amplified by the random net), where the same net with "unit" inputs moves
    # about as far for either.
    def shifts(model):
        unit = jnp.asarray(obs, jnp.float32) / 255.0
        mean = lambda o: np.asarray(model.encode(o, jnp.asarray(goal))[0])  # noqa: E731
        relit = mean(unit * jnp.array([0.6, 0.7, 0.9]))
        elsewhere = mean(jnp.asarray(smooth_frames(3, cfg, seed=11), jnp.float32) / 255.0)
        return np.abs(relit - mean(unit)).max(), np.abs(elsewhere - mean(unit)).max()

    light, place = shifts(m)
    assert place > 0.3 and light < 0.05 * place, (light, place)
    unit_cfg = dataclasses.replace(cfg, input_norm="unit")
    u = randomize_batchnorm(LatentGoalModel(unit_cfg, rngs=nnx.Rngs(4)), seed=2)
    light_u, place_u = shifts(calibrate_batchnorm(u, smooth_frames(16, cfg, 3), ("encoder_net",)))
    assert light_u > 0.2 * place_u, (light_u, place_u)


def test_re_export_replaces_the_old_one_whole_or_not_at_all(exported, tmp_path, monkeypatch):
    # Re-exporting into a folder: the old export's files are moved aside first, so a failure
    # midway puts them back (they were deleted first, and a failure lost both exports); files
    # of the user's own there stay.
    import shutil

    old_dir, _ = exported
    out = tmp_path / "robot"
    shutil.copytree(old_dir, out)
    (out / "notes.txt").write_text("mine")
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    new = tmp_path / ".new"
    shutil.copytree(old_dir, new)
    meta = json.loads((new / "metadata.json").read_text())
    (new / "metadata.json").write_text(json.dumps({**meta, "note": "second"}))
    real, calls = export.os.replace, []

    def flaky(a, b):
        calls.append(b)
        if len(calls) == len(export.EXPORT_FILES) + 3:  # the third file moved in
            raise OSError("disk full")
        return real(a, b)

    monkeypatch.setattr(export.os, "replace", flaky)
    with pytest.raises(OSError, match="disk full"):
        export._replace_export(new, out)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".robot")] == []
    monkeypatch.setattr(export.os, "replace", real)
    export._replace_export(new, out)
    assert json.loads((out / "metadata.json").read_text())["note"] == "second"
    assert (out / "notes.txt").read_text() == "mine"
    assert sorted(p.name for p in out.iterdir()) == sorted([*export.EXPORT_FILES, "notes.txt"])
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".robot")] == []


def test_empty_parity_frames_are_refused(model, tmp_path):
    with pytest.raises(UserError, match=r"parity frames: expected uint8 \[N >= 1"):
        export.export_model(model, CFG, tmp_path / "x",
                            parity_frames=np.zeros((0, 48, 64, 3), np.uint8))  # fmt: skip
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("opset, ir", [(13, 8), (17, 8), (18, 8), (19, 9), (21, 10)])
def test_ir_version_is_the_oldest_that_carries_the_opset(opset, ir):
    # Older runtimes (a Jetson's onnxruntime / TensorRT) reject IR versions newer than they
    # know: opsets above 17 were written with the installed onnx's newest IR (14).
    g = onnx_builder.GraphBuilder()
    x = onnx_builder.float_io("x", 2)
    out = g.node("Identity", ["x"], "y")
    y = onnx.helper.make_tensor_value_info(out, onnx.TensorProto.FLOAT, [onnx_builder.BATCH, 2])
    m = onnx_builder.finish(g, "tiny", [x], [y], opset)
    assert m.ir_version == ir and m.opset_import[0].version == opset
    sess = ort.InferenceSession(m.SerializeToString(), providers=["CPUExecutionProvider"])
    np.testing.assert_array_equal(sess.run(None, {"x": np.ones((3, 2), np.float32)})[0], 1.0)


def test_the_shim_reads_the_exported_stop_and_look_options(exported):
    # What the simulated agent was tuned with runs on the robot: the export's values (its
    # feasible_max_steps inf, written null: off), a keyword's over them; a finite
    # feasible_max_steps passes the export's check. (Defaults: test_robot's old-export test.)
    from recon_jax.robot import Navigator

    out, _ = exported
    nav = Navigator(out)
    assert (nav.stop_confirm_steps, nav.look_trigger_steps) == (3.0, 12.0)
    assert nav.feasible_max_steps == math.inf and nav.look_cooldown == 40  # 10 s at 4 Hz
    assert Navigator(out, feasible_max_steps=8.0).feasible_max_steps == 8.0
    export.check_exploration(dict(export.DEFAULT_EXPLORATION, feasible_max_steps=8.0))
