"""Frozen configuration dataclasses shared across the project.

Static fields fix array shapes (image size, width, latent size) and trigger recompilation when
changed; everything else is a plain hyperparameter. Configs serialise to/from JSON (never pickle).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

from recon_jax.errors import UserError

INPUT_NORMS = ("unit", "image")  # ModelConfig.input_norm
# input_norm "image": variance floor, in [0, 1] units squared (a std of 0.003, ~0.8 grey
# levels, under JPEG's noise): a flat picture is not amplified without bound, while a dim one
# (a twilight channel's std can be a few grey levels) keeps its contrast; 1e-4 shrank a
# channel of std 0.026 by 7%.
IMAGE_NORM_EPS = 1e-5


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Latent goal model (paper appendix, Table "Architectural Details").

    image_width, image_height: model input resolution; the paper uses 160x120 RGB.
    width: MobileNet width multiplier (1.0 -> 1024-d features, as in the paper).
    latent_dim: size of z (64 in the paper).
    bottleneck: False gives the "Vanilla Sampling" ablation (deterministic z, no KL term).
    encoder_fusion: how the encoder sees the two frames. "early" (the paper): stacked on
    channels into one MobileNet, which compares them pixel by pixel from the first layer.
    "late" (not in the paper; Siamese, as in place-recognition models): one shared MobileNet
    per frame, then a pair head (models.goal_model.PairHead: layer norm, then a hidden layer
    on [n_obs, n_goal, n_obs * n_goal, |n_obs - n_goal|]). Why offered: the
    early-fusion model recognises a goal only from within about 15 degrees of the photo's
    heading (RESULTS.md 1f), and a late-fusion encoder's per-frame features can be computed
    once per graph node instead of once per (frame, node) pair.
    input_norm: how a picture is scaled before the first layer. "unit" (the default):
    x / 255 * 2 - 1. "image" (not in the paper): each picture on its own, per channel, minus its
    mean over the pixels, over its standard deviation, times 0.5 (models.goal_model
    .normalize_images), so a change of exposure, contrast or light colour (x -> a_c x + b_c)
    does not reach the network. Why offered: the "unit" models read a goal photo under other
    light as another place (RESULTS.md 3e) where the correlation of standardised pictures still
    tells near from far (experiments/pixel_pairs.py).
    blocks: how many of MobileNet v1's 13 depthwise-separable blocks each MobileNet keeps (13,
    the paper's, by default); fewer make a shallower model whose features are the last kept
    block's width (e.g. 4 -> 256 x width). For small pictures and fast tests: the 1 to 13 first
    blocks run the same layer types (both strides) at a third of the compile time for 4.
    """

    image_width: int = 160
    image_height: int = 120
    width: float = 1.0
    latent_dim: int = 64
    bottleneck: bool = True
    # Distances are predicted in steps; the decoder predicts d / distance_scale so the three
    # outputs have similar magnitude. Labels and predictions are converted at the boundary.
    distance_scale: float = 10.0
    encoder_fusion: str = "early"
    input_norm: str = "unit"
    blocks: int = 13

    def __post_init__(self):
        if self.encoder_fusion not in ("early", "late"):
            raise UserError(
                f"model.encoder_fusion must be 'early' or 'late', not {self.encoder_fusion!r}"
            )
        if self.input_norm not in INPUT_NORMS:
            raise UserError(f"model.input_norm must be 'unit' or 'image', not {self.input_norm!r}")
        if not (isinstance(self.blocks, int) and 1 <= self.blocks <= 13):
            raise UserError(f"model.blocks must be an integer from 1 to 13, not {self.blocks!r}")

    @property
    def image_shape(self) -> tuple[int, int, int]:
        """(H, W, 3): the NHWC per-frame shape the model consumes."""
        return (self.image_height, self.image_width, 3)


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Pretraining (paper Sec. 4.1: Adam, lr 1e-4, batch 128, beta 1)."""

    batch_size: int = 128
    learning_rate: float = 1e-4
    beta: float = 1.0
    steps: int = 10_000
    max_horizon: int = 20  # relabelling: goal at most this many steps ahead
    val_fraction: float = 0.1  # fraction of recording sessions held out for validation
    val_every: int = 500
    val_batches: int = 4
    checkpoint_every: int = 500
    log_every: int = 50
    bf16: bool = False
    seed: int = 0
    # Optimisation aids (0 = the paper's plain objective from step 0). The KL weight ramps
    # linearly from 0 to beta over kl_warmup_steps, so the encoder learns to carry goal
    # information before the prior pulls it shut (posterior collapse otherwise: see
    # data/README.md). For the first variance_warmup_steps the decoder's log-std is held at 0
    # (a squared-error fit of the means) so it cannot explain unfitted targets away as noise.
    kl_warmup_steps: int = 0
    variance_warmup_steps: int = 0
    # "Free bits" (Kingma et al. 2016): the KL term of each example is max(KL, kl_free_nats), so
    # the first kl_free_nats nats of goal information cost nothing and the latent cannot be
    # pushed all the way to the prior. 0 = the paper's objective.
    kl_free_nats: float = 0.0
    # Negative mining (ViNG/ViNT, not in the RECON paper): this fraction of examples pairs o_t
    # with a goal frame from another trajectory segment, labelled negative_distance steps with no
    # action target. Without it the model never sees a goal farther than max_horizon, so its
    # distance to an unrelated image is arbitrary (on simulated data ~10 steps for anything),
    # which floods the graph with false edges and makes the stop test fire or fail at random.
    # 0 = the paper's relabelling.
    negative_fraction: float = 0.0
    negative_distance: float = 40.0
    # Share of the negatives whose goal comes from the example's OWN file (same world) at least
    # same_file_min_gap steps and (with odometry) same_file_min_m metres away. Negatives from
    # other files are mostly other worlds, so the model learns "another world is far" but not
    # "another place in this world is far": measured on 12 explored held-out worlds, the
    # predicted node-to-node distances of the graph ranked with the true distances at Spearman
    # 0.10 (experiments/graph_edges.py, docs/RESULTS.md 1d), so plans were noise. 0 = all
    # negatives from other files. same_file_min_gap also bounds every negative drawn from the
    # example's own recording timeline (another segment of its file after a collision cut, a
    # neighbouring _rNN piece, a light twin): nearer frames are redrawn (relabel.session_timeline).
    same_file_negatives: float = 0.0
    same_file_min_gap: int = 40
    same_file_min_m: float = 4.0
    # Revisit positives (not in the paper): this share of the positive examples takes its goal
    # from the example's own file at a step >= revisit_min_gap steps away whose odometry is
    # within revisit_max_m of o_t's (the same place, usually under another heading), labelled
    # by the straight drive there (metres / revisit_m_per_step; 0.375 = 1.5 m/s at 4 Hz) with
    # no action target. Temporal labels alone teach that a goal is near only when seen from
    # about the heading it was taken at (docs/RESULTS.md 1f). 0 = the paper's relabelling.
    # The label ignores the heading change: a pair less than max_horizon steps apart (a turn in
    # place) can also be drawn as a temporal positive labelled g - t; revisit_min_gap >=
    # max_horizon keeps the two labellings apart. revisit_m_per_step is the simulator's full
    # speed; set the robot's for real logs (the RECON release: ~0.25 m per step, reference 1.1).
    revisit_positives: float = 0.0
    revisit_min_gap: int = 3
    revisit_max_m: float = 1.0
    revisit_m_per_step: float = 0.375
    # Virtual turns of the goal photo (not in the paper): this share of the positive examples
    # shifts o_g sideways as if the robot had turned in place by up to goal_turn_max_deg (at
    # goal_turn_fov_deg across the image's width: the simulator's 170-degree equidistant
    # fisheye), labelled with the turn's time added (goal_turn_deg_per_step: 2 rad/s at 4 Hz)
    # and no action target. The simulated model recognises a goal only from within ~15 degrees
    # of the photo's heading (docs/RESULTS.md 1g). 0 = the paper's relabelling.
    goal_turn_share: float = 0.0
    goal_turn_max_deg: float = 60.0
    goal_turn_fov_deg: float = 170.0
    goal_turn_deg_per_step: float = 28.6
    # Weight of the action terms of the log-likelihood (1 = the paper's Eq. 2). With a
    # bottleneck the latent carries what pays most per nat: on simulated random-walk data that is
    # the distance, and the decoder's angular velocity then ignores the goal (it turned towards
    # held-out goals 53% of the time while the executed command did 89%; eval_distance.py
    # "action"). A larger weight makes the goal's direction worth its nats.
    action_weight: float = 1.0
    # Photometric jitter (not in the paper; recon_jax/data/photometric.py): this share of the
    # images, o_t and o_g drawn independently, gets a random exposure, light colour, contrast and
    # gamma in the train step, so pairs show one place under two lights. Simulated data are all
    # rendered under one light, and the model trained on them recognised no goal under another
    # (docs/RESULTS.md section 3). Each range is a half-width in log space. 0 = the paper's data.
    photometric_share: float = 0.0
    photometric_gain: float = 0.9
    photometric_color: float = 0.25
    photometric_contrast: float = 0.4
    photometric_gamma: float = 0.3
    # Light twins (not in the paper): this share of the examples whose goal comes from their own
    # file reads the goal frame from a twin of the file instead: the same walk under another
    # light (`recon collect --lighting`, one seed, one folder per light; relabel.twin_files).
    # A pair then shows one place under two lights, which simulated data never does otherwise.
    # 0 = the paper's relabelling; files without twins are unaffected.
    twin_share: float = 0.0
    num_workers: int = 0  # grain worker processes; 0 = in-process


def _from_dict(cls, data: dict[str, Any], source: str):
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise UserError(f"{source}: unknown {cls.__name__} keys {unknown}")
    return cls(**data)


def to_json(obj) -> str:
    return json.dumps(dataclasses.asdict(obj), indent=2, sort_keys=True)


def read_json_config(path: str | Path) -> dict:
    """A JSON object from a config file, or a one-line UserError naming the file."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise UserError(f"{path}: config file not found") from None
    except (OSError, json.JSONDecodeError) as e:
        raise UserError(f"{path}: not a readable JSON config ({e})") from None
    if not isinstance(data, dict):
        raise UserError(f"{path}: config must be a JSON object")
    return data


def load_json_config(cls, path: str | Path):
    """Reads a dataclass config from a JSON file with a clear error on bad input."""
    return _from_dict(cls, read_json_config(path), str(path))


def parse_image_size(text: str) -> tuple[int, int]:
    """'160x120' -> (160, 120) (width, height)."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise UserError(f"--image-size {text!r}: expected WxH, e.g. 160x120") from None
    if w < 32 or h < 32 or w % 32 or h % 8:
        raise UserError(
            f"--image-size {text!r}: width must be a multiple of 32 and height of 8, both >= 32"
        )
    return w, h
