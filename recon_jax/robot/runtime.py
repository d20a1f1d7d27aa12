"""Loads an export directory (recon_jax.export) and runs its ONNX graphs with onnxruntime.

Images go in as uint8 RGB [H, W, 3] of any size, PIL RGB images, or JPEG/PNG bytes; they are
brought to the export resolution with Pillow (bytes decoded as training decodes, prepare_image).
Normalisation to [-1, 1] happens inside the graphs.
"""

from __future__ import annotations

import io
import json
import math
from pathlib import Path

import numpy as np
import onnxruntime as ort
from PIL import Image

GRAPHS = ("encoder", "decoder", "decoder_features", "decoder_head")
FORMAT = "recon_jax-export"
FORMAT_VERSION = 1


def decode_image(source, size: tuple[int, int] | None = None) -> np.ndarray:
    """An encoded image (a file path, or bytes such as a ROS CompressedImage's data) -> uint8
    RGB [H, W, 3] (alpha or palette converted), at size = (width, height) if given.

    Decoded as training decodes its frames (data.recon_h5.decode_frame): a JPEG at the smallest
    DCT scale that still covers the size (Pillow's draft mode), then a bilinear resize. A full
    decode resized to the model's size gives other pixels (on a 640x480 JPEG at 160x120, 2.4
    levels apart on average, up to 14): frames unlike those the model was trained on. Raises
    OSError / PIL.UnidentifiedImageError on bytes that are not an image.
    """
    fp = io.BytesIO(bytes(source)) if isinstance(source, (bytes, bytearray, memoryview)) else source
    with Image.open(fp) as im:
        if size is not None:
            im.draft("RGB", tuple(size))
        im = im.convert("RGB")
        if size is not None and im.size != tuple(size):
            im = im.resize(tuple(size), Image.BILINEAR)
        return np.asarray(im, np.uint8)


def prepare_image(image, width: int, height: int) -> np.ndarray:
    """uint8 RGB array [h, w, 3], PIL RGB image, or encoded bytes (JPEG/PNG, decoded as
    training decodes: decode_image) -> uint8 [height, width, 3].

    An array from a camera is resized with Pillow's bilinear filter; where the camera gives
    JPEG (a CompressedImage), pass the bytes: the pixels then match training's exactly.
    Raises ValueError (one line) for anything else: wrong rank, not 3 channels, not uint8,
    a PIL image whose mode is not RGB, bytes that are not an image.
    """
    if isinstance(image, (bytes, bytearray, memoryview)):
        try:
            return decode_image(image, (width, height))
        except (OSError, ValueError, SyntaxError) as e:  # PIL's UnidentifiedImageError: OSError
            raise ValueError(f"image: bytes are not a readable image ({e})") from None
    if isinstance(image, Image.Image):
        if image.mode != "RGB":
            raise ValueError(f"image: PIL mode {image.mode!r} is not RGB (convert('RGB') it first)")
        pil = image
    else:
        arr = np.asarray(image)
        if arr.ndim != 3 or arr.shape[-1] != 3:
            raise ValueError(f"image: expected an RGB array [H, W, 3], got shape {list(arr.shape)}")
        if arr.dtype != np.uint8:
            raise ValueError(f"image: expected dtype uint8 (0..255), got {arr.dtype}")
        if arr.shape[0] < 1 or arr.shape[1] < 1:
            raise ValueError(f"image: empty image of shape {list(arr.shape)}")
        if arr.shape[:2] == (height, width):
            return np.ascontiguousarray(arr)
        pil = Image.fromarray(np.ascontiguousarray(arr), mode="RGB")
    if pil.size != (width, height):
        pil = pil.resize((width, height), Image.BILINEAR)
    return np.asarray(pil, dtype=np.uint8)


def read_metadata(export_dir: str | Path) -> dict:
    export_dir = Path(export_dir)
    path = export_dir / "metadata.json"
    try:
        meta = json.loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: not found (is {export_dir} a recon export?)") from None
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: unreadable metadata ({e})") from None
    if not isinstance(meta, dict):
        raise ValueError(f"{path}: a JSON {type(meta).__name__}, not an export's metadata")
    if meta.get("format") != FORMAT or meta.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{path}: not a {FORMAT} v{FORMAT_VERSION} export")
    for key, (kind, what) in METADATA_FIELDS.items():
        if not isinstance(meta.get(key), kind) or isinstance(meta.get(key), bool):
            raise ValueError(f"{path}: {key!r} missing or not {what}")
    for key in EXPLORATION_FIELDS:
        value = meta["exploration"].get(key)
        if not isinstance(value, (int, float)) or isinstance(value, bool):
            raise ValueError(f"{path}: exploration.{key} missing or not a number")
    for key, (default, _) in OPTIONAL_EXPLORATION_FIELDS.items():
        problem = exploration_option_problem(key, meta["exploration"].get(key, default))
        if problem is not None:
            raise ValueError(f"{path}: exploration.{key} {problem}")
    files = meta["files"]
    for name in GRAPHS:
        if not isinstance(files.get(name), dict) or not isinstance(files[name].get("sha256"), str):
            raise ValueError(f"{path}: no sha256 recorded for {name}.onnx")
    return meta


# what ExportedModel reads from metadata.json, and each one's JSON type
METADATA_FIELDS = {
    "image_width": (int, "an integer"),
    "image_height": (int, "an integer"),
    "latent_dim": (int, "an integer"),
    "feature_dim": (int, "an integer"),
    "distance_scale": ((int, float), "a number"),
    "exploration": (dict, "an object"),
    "files": (dict, "an object"),
}

# the exploration hyperparameters the shim's Navigator reads (robot/navigator.py)
EXPLORATION_FIELDS = (
    "rate_hz",
    "max_linear",
    "max_angular",
    "delta1",
    "delta2",
    "eps",
    "horizon_s",
)

# Hyperparameters added to the export later: an export made before one was recorded runs with
# its default, the simulated agent's (ExploreConfig). key: (default, what the JSON holds).
OPTIONAL_EXPLORATION_FIELDS = {
    "stop_confirm_steps": (1.0, "a number"),
    # None (JSON null): off, ExploreConfig's inf (JSON has no infinity; jsonsafe.py)
    "feasible_max_steps": (None, "a number or null"),
    "look_trigger_steps": (0.0, "a number"),
    "look_cooldown_s": (10.0, "a number"),
}

# Their ranges (export.check_exploration refuses others at export time; read_metadata and the
# Navigator's keywords here): stop_confirm_steps 0 or NaN would stop the robot at once or never.
OPTIONAL_EXPLORATION_RANGES = {
    "stop_confirm_steps": (lambda v: math.isfinite(v) and v >= 1, "a finite number >= 1"),
    # <= 0 is off, as in explore.subgoal_navigate (a distance can be predicted below 0)
    "look_trigger_steps": (math.isfinite, "a finite number (<= 0: off)"),
    "look_cooldown_s": (lambda v: math.isfinite(v) and v >= 0, "a finite number >= 0"),
    "feasible_max_steps": (lambda v: v > 0, "a number > 0, or null or inf (off)"),
}


def exploration_option_problem(key: str, value) -> str | None:
    """What is wrong with value as optional exploration field key (a phrase), or None."""
    default, what = OPTIONAL_EXPLORATION_FIELDS[key]
    if value is None and default is None:
        return None
    if not isinstance(value, (int, float)) or isinstance(value, bool):
        return f"is not {what}"
    test, rule = OPTIONAL_EXPLORATION_RANGES[key]
    try:
        ok = bool(test(float(value)))
    except OverflowError:  # a JSON integer too large for a float
        ok = False
    return None if ok else f"must be {rule}, got {value!r}"


def _sha256(path: Path) -> str:
    import hashlib

    return hashlib.sha256(path.read_bytes()).hexdigest()


class ExportedModel:
    """The latent goal model through onnxruntime. All arrays are numpy; batches lead.

    threads: intra-op threads per session (None = onnxruntime's default, all cores).
    max_batch: association batches are split into chunks of this many pairs (bounds memory).
    """

    def __init__(self, export_dir: str | Path, *, threads: int | None = None, max_batch=64):
        self.export_dir = Path(export_dir)
        self.meta = read_metadata(self.export_dir)
        self.width = int(self.meta["image_width"])
        self.height = int(self.meta["image_height"])
        self.latent_dim = int(self.meta["latent_dim"])
        self.feature_dim = int(self.meta["feature_dim"])
        self.distance_scale = float(self.meta["distance_scale"])
        self.hparams = dict(self.meta["exploration"])
        self.max_batch = int(max_batch)
        opts = ort.SessionOptions()
        opts.log_severity_level = 3
        if threads is not None:
            opts.intra_op_num_threads = int(threads)
            opts.inter_op_num_threads = 1
        self.sessions = {}
        for name in GRAPHS:
            path = self.export_dir / f"{name}.onnx"
            if not path.is_file():
                raise FileNotFoundError(f"{path}: missing from the export")
            # A graph changed or damaged since the export (a partial copy to the robot, another
            # export's file) would still load and predict other numbers without a word.
            if _sha256(path) != self.meta["files"][name]["sha256"]:
                raise ValueError(
                    f"{path}: sha256 differs from metadata.json's: damaged, or not this "
                    "export's graph (copy the export folder again)"
                )
            try:
                self.sessions[name] = ort.InferenceSession(
                    str(path), opts, providers=["CPUExecutionProvider"]
                )
            except Exception as e:  # onnxruntime's InvalidProtobuf, InvalidGraph, Fail, ...
                raise ValueError(
                    f"{path}: not a loadable ONNX graph ({type(e).__name__}: {e})"
                ) from None

    def prepare(self, image) -> np.ndarray:
        """Any-size RGB image -> uint8 [H, W, 3] at the export resolution."""
        return prepare_image(image, self.width, self.height)

    def _chunked(self, name: str, feed: dict) -> list[np.ndarray]:
        n = len(next(iter(feed.values())))
        parts = []
        for s in range(0, max(n, 1), self.max_batch):
            chunk = {k: np.ascontiguousarray(v[s : s + self.max_batch]) for k, v in feed.items()}
            parts.append(self.sessions[name].run(None, chunk))
        return [np.concatenate(p, axis=0) for p in zip(*parts, strict=True)]

    def encode(self, obs: np.ndarray, goal: np.ndarray):
        """p_phi(z | o_t, o_g): uint8 [B, H, W, 3] x2 -> (mean, log_std) [B, L]."""
        return self._chunked("encoder", {"obs": obs, "goal": goal})

    def features(self, obs: np.ndarray) -> np.ndarray:
        """Decoder MobileNet on o_t: uint8 [B, H, W, 3] -> [B, F]."""
        return self._chunked("decoder_features", {"obs": obs})[0]

    def head(self, z: np.ndarray, features: np.ndarray):
        """q_theta from features: z [B, L], features [B, F] -> (mean, log_std) [B, 3]."""
        z = np.ascontiguousarray(z, np.float32)
        return self._chunked("decoder_head", {"z": z, "features": features.astype(np.float32)})

    def decode(self, z: np.ndarray, obs: np.ndarray):
        """q_theta(a, d | z, o_t): z [B, L], uint8 obs [B, H, W, 3] -> (mean, log_std) [B, 3]."""
        return self._chunked("decoder", {"z": np.ascontiguousarray(z, np.float32), "obs": obs})

    def distances(self, obs: np.ndarray, obs_features: np.ndarray, targets: np.ndarray):
        """Predicted steps from one frame to each target (AssociateToVertex's d-bar).

        obs: uint8 [H, W, 3]; obs_features: [F] or [1, F]; targets: uint8 [N, H, W, 3].
        Returns (distance [N] in steps, posterior mean z [N, L]).
        """
        n = len(targets)
        if n == 0:
            return np.zeros(0, np.float32), np.zeros((0, self.latent_dim), np.float32)
        mean, _ = self.encode(np.broadcast_to(obs, targets.shape), targets)
        feats = np.broadcast_to(obs_features.reshape(1, -1), (n, self.feature_dim))
        dec, _ = self.head(mean, feats)
        return dec[:, 2] * self.distance_scale, mean

    def distances_to(self, sources: np.ndarray, target: np.ndarray, source_features=None):
        """Predicted steps from each source frame to one target (the goal's AssociateToVertex).

        sources: uint8 [N, H, W, 3]; target: uint8 [H, W, 3]; source_features: [N, F] decoder
        features of the sources if already known (computed here otherwise).
        Returns distance [N] in steps.
        """
        if len(sources) == 0:
            return np.zeros(0, np.float32)
        mean, _ = self.encode(sources, np.broadcast_to(target, sources.shape))
        if source_features is None:
            source_features = self.features(sources)
        dec, _ = self.head(mean, source_features)
        return dec[:, 2] * self.distance_scale
