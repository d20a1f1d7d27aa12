"""Export a trained latent goal model for the robot: ONNX graphs, weights, metadata, parity check.

`export_model(model, cfg, out_dir)` writes into out_dir:
  encoder.onnx           obs, goal [B,H,W,3]      -> mean, log_std [B,L]   (p_phi(z | o_t, o_g))
  decoder.onnx           z [B,L], obs [B,H,W,3]   -> mean, log_std [B,3]   (q_theta(a, d | z, o_t))
  decoder_features.onnx  obs [B,H,W,3]            -> features [B,F]        (decoder MobileNet only)
  decoder_head.onnx      z [B,L], features [B,F]  -> mean, log_std [B,3]
  weights.safetensors    params and batch stats by dotted path ("encoder_net.layers.0.bn.mean")
  metadata.json          image size, normalisation, latent size, distance_scale, output order,
                         exploration hyperparameters, checkpoint sha256, versions, opset, parity
The decoder is split in two as well because association scores one frame against many map nodes:
the o_t features are computed once and the small head runs on the whole batch.

The graphs are emitted by `recon_jax.onnx_builder` (hand-built with onnx.helper; its docstring says
why that beats jax2onnx here). Before anything is written, onnxruntime and JAX run the same random
frames (and the caller's real frames, if given) through every graph, with batch 1 and batch > 1;
any output outside |jax - onnx| <= PARITY_ATOL + PARITY_RTOL * |jax| (numpy.allclose's rule) raises
UserError. The relative term is there because a layer norm (the late-fusion pair head) divides by a
small standard deviation, which scales float32 rounding with the output's size.
Files are written to a temporary directory and moved into place only after the check passes, so
out_dir never holds a broken export.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import platform
import shutil
import tempfile
from importlib import metadata as importlib_metadata
from pathlib import Path

import numpy as np

from recon_jax.config import ModelConfig
from recon_jax.errors import UserError
from recon_jax.robot.runtime import OPTIONAL_EXPLORATION_RANGES

PARITY_ATOL = 1e-4
PARITY_RTOL = 2e-4
# What the graphs do to a picture before the first layer (ModelConfig.input_norm); for readers
# of meta.json, the graphs need no preprocessing.
NORMALIZATION = {
    "unit": {"formula": "x / 255 * 2 - 1", "input_range": [0, 255]},
    "image": {
        "formula": "u = x / 255; 0.5 * (u - mean(u)) / sqrt(var(u) + 1e-5), mean and var per "
        "picture and channel over its pixels",
        "input_range": [0, 255],
    },
}
DEFAULT_OPSET = 17  # TensorRT 8.x/10.x on Jetson parse opset <= 17 reliably
FORMAT_VERSION = 1
GRAPH_NAMES = ("encoder", "decoder", "decoder_features", "decoder_head")

# Alg. 1/2 hyperparameters (paper Table "Hyperparameters"), plus the robot's control interface.
# max_linear / max_angular: Jackal-class limits (BADGR commands 0.75-1.25 m/s).
DEFAULT_EXPLORATION = {
    "delta1": 4.0,  # steps: "at goal / at node" identification threshold
    "delta2": 15.0,  # steps: LeastExploredNeighbor's neighbourhood radius
    # steps: the longest edge navigation plans over, as the simulated agent's graph keeps
    # (ExploreConfig.edge_threshold; exports made before it was recorded plan over delta2)
    "edge_threshold": 20.0,
    "eps": 1e-2,  # feasibility: chi-square tail probability of ||z||^2 under r(z) must exceed this
    "horizon_s": 5.0,  # H: seconds a subgoal latent is held
    "rate_hz": 4.0,  # control rate (one model step per frame)
    "max_linear": 1.0,  # m/s
    "max_angular": 1.0,  # rad/s
    "map_capacity": 512,  # nodes in the robot's topological map
    "final_spin": False,  # navigate: one turn in place at the goal's node (ExploreConfig)
    # LeastExploredNeighbor's candidates include the associated node (the paper's V_n). True
    # here, unlike the simulated agent's default: the robot adds only novel frames as nodes
    # (graph.least_explored_neighbor says why the two differ).
    "frontier_includes_current": True,
    # The stop test and exploration's look-around as the simulated agent's (ExploreConfig's
    # fields of these names and defaults; exports made before they were recorded run with
    # these defaults, robot/runtime.py OPTIONAL_EXPLORATION_FIELDS):
    # explore: stop once the stop test passed at this many frames in a row (1 = the paper)
    "stop_confirm_steps": 1.0,
    # both modes: the goal is also infeasible at a predicted distance >= this; null = off
    # (ExploreConfig's inf: JSON has no infinity, and an override of inf is written as null)
    "feasible_max_steps": None,
    # explore: turn in place once when the goal seems nearer than this (0 = off, the paper),
    # then not again for look_cooldown_s
    "look_trigger_steps": 0.0,
    "look_cooldown_s": 10.0,
}

# Ranges of the hyperparameters not "a finite number > 0" (check_exploration): (test, rule).
# One rule for export and robot (robot/runtime.py checks them again when it reads an export).
_RANGES = OPTIONAL_EXPLORATION_RANGES

VERSION_PACKAGES = ("recon_jax", "jax", "jaxlib", "flax", "numpy", "onnx", "onnxruntime")


def checkpoint_sha256(directory: str | Path) -> str:
    """sha256 over every file under directory: relative path and contents, in sorted order."""
    directory = Path(directory)
    digest = hashlib.sha256()
    for path in sorted(p for p in directory.rglob("*") if p.is_file()):
        digest.update(path.relative_to(directory).as_posix().encode() + b"\0")
        with path.open("rb") as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                digest.update(chunk)
        digest.update(b"\0")
    return digest.hexdigest()


def file_sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def library_versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for name in VERSION_PACKAGES:
        try:
            out[name] = importlib_metadata.version(name)
        except importlib_metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def flat_weights(model) -> dict[str, np.ndarray]:
    """Every array of the model's state (params and batch stats), keyed by dotted path."""
    from flax import nnx

    out = {}
    for path, value in nnx.to_flat_state(nnx.state(model)):
        out[".".join(str(p) for p in path)] = np.ascontiguousarray(np.asarray(value.get_value()))
    return out


def _reference(graphdef, name, state, *args):
    """JAX reference output of one exported graph (graphdef, name static: one compile each)."""
    from flax import nnx

    m = nnx.merge(graphdef, state)
    if name == "encoder":
        return m.encode(*args)
    if name == "decoder":
        return m.decode(*args)
    if name == "decoder_features":
        return (m.obs_features(*args),)
    return m.decode_features(*args)


_reference_jit = None


def _jax_functions(model):
    """Jitted reference functions over the split model (the project's functional style)."""
    import jax
    from flax import nnx

    global _reference_jit
    if _reference_jit is None:
        _reference_jit = jax.jit(_reference, static_argnums=(0, 1))
    graphdef, state = nnx.split(model)
    return lambda name, *args: [np.asarray(x) for x in _reference_jit(graphdef, name, state, *args)]


def parity_check(model, sessions, frames: np.ndarray | None, seed: int = 0) -> dict[str, float]:
    """Runs JAX and onnxruntime on the same inputs; max abs difference per graph (UserError if
    any is outside PARITY_ATOL + PARITY_RTOL * |jax|).
    frames: optional uint8 [N, H, W, 3] real-looking frames."""
    cfg = model.cfg
    rng = np.random.default_rng(seed)
    shape = cfg.image_shape
    random_frames = rng.integers(0, 256, (4, *shape), dtype=np.uint8)
    sets = [random_frames[:1], random_frames[1:]]  # batch 1 and batch 3 (dynamic batch dim)
    if frames is not None:
        frames = np.asarray(frames)
        if (frames.ndim != 4 or frames.shape[1:] != shape or frames.dtype != np.uint8
                or len(frames) < 1):  # fmt: skip
            raise UserError(
                f"parity frames: expected uint8 [N >= 1, {shape}], got {frames.dtype} "
                f"{list(frames.shape)}"
            )
        sets.append(frames)
    jax_run = _jax_functions(model)
    worst = dict.fromkeys(GRAPH_NAMES, 0.0)
    failed = set()  # graphs with an element outside atol + rtol |jax|
    for obs in sets:
        b = len(obs)
        goal = np.roll(obs, 1, axis=0) if b > 1 else rng.integers(0, 256, obs.shape, np.uint8)
        z = rng.standard_normal((b, cfg.latent_dim)).astype(np.float32)
        feats = jax_run("decoder_features", obs)[0]
        inputs = {
            "encoder": {"obs": obs, "goal": goal},
            "decoder": {"z": z, "obs": obs},
            "decoder_features": {"obs": obs},
            "decoder_head": {"z": z, "features": feats},
        }
        for name, feed in inputs.items():
            want = jax_run(name, *feed.values())
            got = sessions[name].run(None, feed)
            for w, o in zip(want, got, strict=True):
                diff = np.abs(w - o)
                worst[name] = max(worst[name], float(np.max(diff)))
                if not np.all(diff <= PARITY_ATOL + PARITY_RTOL * np.abs(w)):  # NaN fails too
                    failed.add(name)
    bad = {k: worst[k] for k in GRAPH_NAMES if k in failed}
    if bad:
        raise UserError(
            f"ONNX parity check failed: max abs difference {bad} exceeds "
            f"{PARITY_ATOL} + {PARITY_RTOL} * |jax output|"
        )
    return worst


def check_exploration(hparams: dict) -> None:
    """UserError for a hyperparameter the robot's Navigator could not use: each has its
    default's type (a bool, a whole number of map slots, or a finite number > 0; eps a
    probability; those of _RANGES in theirs), so a bad value is refused here and not on the
    robot."""
    for key, value in hparams.items():
        default = DEFAULT_EXPLORATION[key]
        number = isinstance(value, (int, float)) and not isinstance(value, bool)
        if isinstance(default, bool):
            ok = isinstance(value, bool)
            rule = "true or false"
        elif key == "map_capacity":
            ok = isinstance(value, int) and not isinstance(value, bool) and value >= 2
            rule = "a whole number >= 2"
        elif key in _RANGES:
            test, rule = _RANGES[key]
            ok = (value is None and default is None) or (number and test(value))
        else:
            ok = number and math.isfinite(value) and value > 0 and (key != "eps" or value <= 1)
            rule = "a probability in (0, 1]" if key == "eps" else "a finite number > 0"
        if not ok:
            raise UserError(
                f"export: exploration hyperparameter {key} must be {rule}, got {value!r}"
            )


def export_model(
    model,
    cfg: ModelConfig,
    out_dir: str | Path,
    *,
    opset: int = DEFAULT_OPSET,
    exploration: dict | None = None,
    parity_frames: np.ndarray | None = None,
    checkpoint_dir: str | Path | None = None,
    extra_metadata: dict | None = None,
) -> dict:
    """Writes the export (see module docstring) to out_dir and returns the metadata dict.

    model: a LatentGoalModel (switched to eval mode here: BatchNorm uses its running stats).
    exploration: overrides of DEFAULT_EXPLORATION (unknown keys are an error).
    parity_frames: optional uint8 [N, H, W, 3] frames at the model resolution for the parity check.
    """
    import onnxruntime as ort
    from safetensors.numpy import save_file

    from recon_jax import onnx_builder
    from recon_jax.models.goal_model import LOG_STD_MAX, LOG_STD_MIN

    if model.cfg != cfg:
        raise UserError(f"export: model config {model.cfg} does not match {cfg}")
    if not 13 <= opset <= 21:
        raise UserError(f"--opset {opset}: supported range is 13..21 (17 for Jetson TensorRT)")
    hparams = dict(DEFAULT_EXPLORATION)
    unknown = sorted(set(exploration or {}) - set(hparams))
    if unknown:
        raise UserError(f"export: unknown exploration hyperparameters {unknown}")
    hparams.update(exploration or {})
    check_exploration(hparams)
    if hparams["feasible_max_steps"] == math.inf:  # off: null, as jsonsafe writes inf
        hparams["feasible_max_steps"] = None

    model.eval()
    graphs = onnx_builder.build_graphs(model, opset, True, (LOG_STD_MIN, LOG_STD_MAX))
    opts = ort.SessionOptions()
    opts.log_severity_level = 3
    sessions = {
        k: ort.InferenceSession(g.SerializeToString(), opts, providers=["CPUExecutionProvider"])
        for k, g in graphs.items()
    }
    parity = parity_check(model, sessions, parity_frames)

    out_dir = Path(out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".export-", dir=out_dir.parent))
    try:
        files = {}
        for name, graph in graphs.items():
            path = tmp / f"{name}.onnx"
            path.write_bytes(graph.SerializeToString())
            files[name] = {
                "path": path.name,
                "sha256": file_sha256(path),
                "inputs": [i.name for i in graph.graph.input],
                "outputs": [o.name for o in graph.graph.output],
                "ops": onnx_builder.count_ops(graph),
                "parameters": onnx_builder.param_count(graph),
            }
        save_file(flat_weights(model), str(tmp / "weights.safetensors"))
        files["weights"] = {
            "path": "weights.safetensors",
            "sha256": file_sha256(tmp / "weights.safetensors"),
        }
        meta = {
            "format": "recon_jax-export",
            "format_version": FORMAT_VERSION,
            "opset": opset,
            "image_width": cfg.image_width,
            "image_height": cfg.image_height,
            "layout": "NHWC",
            "input_dtype": "uint8",
            # as recon_jax.models.goal_model.normalize_images; done inside the graphs
            "normalization": NORMALIZATION[cfg.input_norm],
            "latent_dim": cfg.latent_dim,
            "feature_dim": int(model.decoder_net.features),
            "bottleneck": cfg.bottleneck,
            "distance_scale": cfg.distance_scale,
            "decoder_outputs": ["linear", "angular", "distance_over_scale"],
            "log_std_bounds": [LOG_STD_MIN, LOG_STD_MAX],
            "model_config": dataclasses.asdict(cfg),
            "exploration": hparams,
            "checkpoint": None,
            "files": files,
            "parity": {"atol": PARITY_ATOL, "rtol": PARITY_RTOL, "max_abs_diff": parity},
            "versions": library_versions(),
        }
        if checkpoint_dir is not None:
            meta["checkpoint"] = {
                "path": str(checkpoint_dir),
                "sha256": checkpoint_sha256(checkpoint_dir),
            }
        meta.update(extra_metadata or {})
        (tmp / "metadata.json").write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
        if out_dir.exists():
            if not out_dir.is_dir():
                raise UserError(f"{out_dir}: exists and is not a directory")
            _replace_export(tmp, out_dir)
        else:
            tmp.rename(out_dir)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return meta


EXPORT_FILES = (*(f"{n}.onnx" for n in GRAPH_NAMES), "weights.safetensors", "metadata.json")


def _replace_export(new: Path, out_dir: Path) -> None:
    """Moves the export in `new` over the one in out_dir (other files there stay). The old
    files go to a hidden sibling folder first, metadata.json first out and last in, so out_dir
    is never a mixed export that loads (without metadata.json it reads as no export); a failure
    puts the old files back, and a kill leaves them in that folder. (The old files were
    deleted before the new ones were moved in: a failure between lost both.)"""
    keep = out_dir.parent / f".{out_dir.name}.replaced-{os.getpid()}"
    keep.mkdir()
    order = ["metadata.json", *(n for n in EXPORT_FILES if n != "metadata.json")]
    moved_out, moved_in = [], []
    try:
        for name in order:
            if (out_dir / name).exists():
                os.replace(out_dir / name, keep / name)
                moved_out.append(name)
        for name in reversed(order):  # metadata.json last
            os.replace(new / name, out_dir / name)
            moved_in.append(name)
    except BaseException:
        for name in moved_in:  # back where they came from
            os.replace(out_dir / name, new / name)
        for name in moved_out:
            os.replace(keep / name, out_dir / name)
        shutil.rmtree(keep, ignore_errors=True)
        raise
    shutil.rmtree(keep, ignore_errors=True)


def export_checkpoint(checkpoint_dir: str | Path, out_dir: str | Path, **kwargs) -> dict:
    """Loads a checkpoint with recon_jax.checkpoint.load_model and exports it (see export_model)."""
    checkpoint_dir = Path(checkpoint_dir)
    if not checkpoint_dir.is_dir():
        raise UserError(f"{checkpoint_dir}: checkpoint directory not found")
    try:
        from recon_jax.checkpoint import load_model, resolve_step_dir
    except ModuleNotFoundError as e:
        if e.name == "recon_jax.checkpoint":
            raise UserError("export: this build has no recon_jax.checkpoint module") from None
        raise
    try:
        step_dir = resolve_step_dir(checkpoint_dir)  # the files the sha256 covers
        model, cfg = load_model(step_dir)
    except UserError:
        raise
    except Exception as e:  # orbax/JSON failures on a partial checkpoint: one line, no traceback
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise UserError(f"{checkpoint_dir}: incomplete or unreadable checkpoint ({msg})") from None
    return export_model(model, cfg, out_dir, checkpoint_dir=step_dir, **kwargs)
