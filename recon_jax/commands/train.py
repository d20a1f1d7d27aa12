"""`recon train`: pretrain the latent goal model on RECON-layout HDF5 files (resumes by itself).

Configs: defaults < --config FILE ({"model": {...}, "train": {...}}) < flags. When --workdir
already holds a checkpoint, the model config comes from it and a flag or file that contradicts it
is an error (train settings such as --steps may change). Multi-host: see recon_jax/train.py.

Exit status: 0 when --steps are done; 130 after Ctrl-C (SIGINT) and 143 after SIGTERM, i.e. 128 +
the signal's number, when the run stopped early at a step boundary with that step's checkpoint
saved (the same command resumes it); 2 for bad input (one line on stderr).
"""

from __future__ import annotations

import dataclasses
import math
import os
import signal
from pathlib import Path

from recon_jax.config import INPUT_NORMS


def add_parser(subparsers):
    p = subparsers.add_parser(
        "train",
        help="pretrain the latent goal model (resumes from workdir)",
        epilog="exit status: 0 done; 130 (Ctrl-C, SIGINT) or 143 (SIGTERM): stopped early, a "
        "checkpoint saved, rerun the same command to resume; 2 bad input",
    )
    p.add_argument("--data", required=True, help="directory of RECON-layout .hdf5 files")
    p.add_argument("--workdir", required=True, help="checkpoints, metrics.csv, config.json")
    p.add_argument("--config", help='JSON file with keys "model" and "train"')
    p.add_argument("--steps", type=int, help="total optimizer steps (default 10000)")
    p.add_argument("--batch-size", type=int, help="global batch size (default 128)")
    p.add_argument("--image-size", help="model input WxH (default 160x120)")
    p.add_argument("--width", type=float, help="MobileNet width multiplier (default 1.0)")
    p.add_argument(
        "--blocks",
        type=int,
        help="MobileNet v1 blocks kept, 1-13 (default 13, the paper's; fewer: a shallower model)",
    )
    p.add_argument(
        "--input-norm",
        choices=INPUT_NORMS,
        help="picture scaling before the first layer: unit = x/255*2-1 (default); image = each "
        "picture standardised on its own per channel, blind to exposure and light colour",
    )
    p.add_argument("--beta", type=float, help="KL weight (default 1.0)")
    p.add_argument("--lr", type=float, help="Adam learning rate (default 1e-4)")
    p.add_argument(
        "--kl-warmup-steps", type=int, help="ramp beta linearly from 0 over N steps (default 0)"
    )
    p.add_argument("--kl-free-nats", type=float, help="KL below this many nats is free (default 0)")
    p.add_argument(
        "--negative-fraction",
        type=float,
        help="fraction of examples with a goal from another trajectory, labelled far (default 0)",
    )
    p.add_argument(
        "--same-file-negatives",
        type=float,
        help="share of those negatives taken from the example's own file, >= 40 steps and "
        "(with odometry) >= 4 m away (default 0)",
    )
    p.add_argument(
        "--revisit-positives",
        type=float,
        help="share of positives whose goal is the same place (<= 1 m) at another time of the "
        "file, labelled by the drive there, no action target (default 0)",
    )
    p.add_argument(
        "--goal-turn-share",
        type=float,
        help="share of positives whose goal photo is shifted as if turned in place by up to "
        "goal_turn_max_deg (default 60), the turn's time added to the label (default 0)",
    )
    p.add_argument(
        "--photometric-share",
        type=float,
        help="share of training images (o_t and o_g independently) given a random exposure, "
        "light colour, contrast and gamma: one place under two lights (default 0)",
    )
    p.add_argument(
        "--twin-share",
        type=float,
        help="share of examples whose goal frame comes from the same walk under another light "
        "(same file name in another folder of --data: recon collect --lighting; default 0)",
    )
    p.add_argument(
        "--variance-warmup-steps",
        type=int,
        help="hold the decoder log-std at 0 for the first N steps (default 0)",
    )
    p.add_argument(
        "--action-weight",
        type=float,
        help="weight of the action log-likelihood terms (default 1, the paper's Eq. 2)",
    )
    p.add_argument("--seed", type=int, help="init / sampling / data seed (default 0)")
    p.add_argument(
        "--bf16", action="store_true", default=None,
        help="bfloat16 compute (the depthwise convolutions stay float32 on the GPU, where "
        "cuDNN's bf16 grouped conv goes NaN: docs/BENCHMARKS.md)",
    )  # fmt: skip
    p.add_argument(
        "--no-bottleneck",
        action="store_true",
        default=None,
        help="Vanilla Sampling ablation: deterministic z, no KL term",
    )
    p.add_argument(
        "--init-from",
        metavar="CKPT",
        help="start from this model's weights (fine-tuning; fresh optimizer). Its model config "
        "is used unless --config or flags set one; they must then agree with it",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def _read_config_file(path):
    from recon_jax.config import read_json_config
    from recon_jax.errors import UserError

    data = read_json_config(path)
    if set(data) - {"model", "train"}:
        raise UserError(f'{path}: expected a JSON object with keys "model" and/or "train"')
    return data.get("model", {}), data.get("train", {})


def _build(cls, base, updates: dict, source: str):
    from recon_jax.errors import UserError

    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(updates) - names)
    if unknown:
        raise UserError(f"{source}: unknown {cls.__name__} keys {unknown}")
    typed = {}
    for k, v in updates.items():  # a JSON file can hold any type: "100" for steps raised later
        want = getattr(base, k)
        ok, v2 = _as_type(want, v)
        if not ok:
            raise UserError(
                f"{source}: {cls.__name__}.{k} must be {type(want).__name__}, got {v!r}"
            )
        typed[k] = v2
    try:
        return dataclasses.replace(base, **typed)
    except TypeError as e:
        raise UserError(f"{source}: {e}") from None


def _as_type(want, v):
    """(whether v fits the type of the default `want`, v converted: int -> float, list ->
    tuple). Booleans are not numbers here; a None default takes anything."""
    if isinstance(want, bool):
        return isinstance(v, bool), v
    if isinstance(want, int):
        return isinstance(v, int) and not isinstance(v, bool), v
    if isinstance(want, float):
        ok = isinstance(v, int | float) and not isinstance(v, bool)
        return ok, float(v) if ok else v
    if isinstance(want, str):
        return isinstance(v, str), v
    if isinstance(want, tuple):
        return isinstance(v, list | tuple), tuple(v) if isinstance(v, list | tuple) else v
    return True, v


def resolve_configs(args):
    """(ModelConfig, TrainConfig) from defaults, checkpoint, --config and flags (see module doc)."""
    from recon_jax import checkpoint as ckpt
    from recon_jax.config import ModelConfig, TrainConfig, parse_image_size
    from recon_jax.errors import UserError

    file_model, file_train = _read_config_file(args.config) if args.config else ({}, {})
    flag_model = {}  # flag text -> field updates, kept apart to name the flag in errors
    if args.image_size is not None:
        w, h = parse_image_size(args.image_size)
        flag_model[f"--image-size {args.image_size}"] = {"image_width": w, "image_height": h}
    if args.width is not None:
        flag_model[f"--width {args.width}"] = {"width": args.width}
    if args.blocks is not None:
        flag_model[f"--blocks {args.blocks}"] = {"blocks": args.blocks}
    if args.no_bottleneck:
        flag_model["--no-bottleneck"] = {"bottleneck": False}
    if args.input_norm is not None:
        flag_model[f"--input-norm {args.input_norm}"] = {"input_norm": args.input_norm}
    flag_train = {
        k: v
        for k, v in {
            "steps": args.steps,
            "batch_size": args.batch_size,
            "beta": args.beta,
            "learning_rate": args.lr,
            "seed": args.seed,
            "bf16": args.bf16,
            "kl_warmup_steps": args.kl_warmup_steps,
            "variance_warmup_steps": args.variance_warmup_steps,
            "kl_free_nats": args.kl_free_nats,
            "negative_fraction": args.negative_fraction,
            "same_file_negatives": args.same_file_negatives,
            "revisit_positives": args.revisit_positives,
            "goal_turn_share": args.goal_turn_share,
            "photometric_share": args.photometric_share,
            "twin_share": args.twin_share,
            "action_weight": args.action_weight,
        }.items()
        if v is not None
    }

    step = ckpt.latest_step(args.workdir)
    if step is not None:
        saved_model, saved_train = ckpt.read_resume_configs(args.workdir, step)
        sources = [(str(args.config), file_model)] + list(flag_model.items())
        for source, updates in sources:
            _build(ModelConfig, saved_model, updates, source)  # unknown keys are an error
            for k, v in updates.items():
                if getattr(saved_model, k, v) != v:
                    raise UserError(
                        f"{source} conflicts with the checkpoint in {args.workdir} "
                        f"({k}={getattr(saved_model, k)!r}); use a new --workdir"
                    )
        model_cfg = saved_model
        train_cfg = saved_train or TrainConfig()
    else:
        base = ModelConfig()
        if args.init_from:  # the fine-tuned model's config, unless --config / flags change it
            base, _ = ckpt.read_configs(ckpt.resolve_step_dir(args.init_from))
        model_cfg = _build(ModelConfig, base, file_model, str(args.config))
        for source, updates in flag_model.items():
            model_cfg = _build(ModelConfig, model_cfg, updates, source)
        train_cfg = TrainConfig()
    train_cfg = _build(TrainConfig, train_cfg, file_train, str(args.config))
    train_cfg = _build(TrainConfig, train_cfg, flag_train, "flags")
    if train_cfg.steps < 1 or train_cfg.batch_size < 1:
        raise UserError(f"--steps {train_cfg.steps} / --batch-size {train_cfg.batch_size}: >= 1")
    if train_cfg.kl_warmup_steps < 0 or train_cfg.variance_warmup_steps < 0:
        raise UserError("--kl-warmup-steps / --variance-warmup-steps: must be >= 0")
    if not 0 <= train_cfg.negative_fraction < 1 or not train_cfg.negative_distance > 0:
        raise UserError(
            f"--negative-fraction {train_cfg.negative_fraction}: must be in [0, 1) "
            f"(negative_distance {train_cfg.negative_distance} > 0)"
        )
    if not 0 <= train_cfg.same_file_negatives <= 1 or train_cfg.same_file_min_gap < 1:
        raise UserError(
            f"--same-file-negatives {train_cfg.same_file_negatives}: must be in [0, 1] "
            f"(same_file_min_gap {train_cfg.same_file_min_gap} >= 1)"
        )
    if not 0 <= train_cfg.revisit_positives <= 1 or not (
        train_cfg.revisit_max_m > 0 and train_cfg.revisit_m_per_step > 0
    ):
        raise UserError(
            f"--revisit-positives {train_cfg.revisit_positives}: must be in [0, 1] (revisit_max_m "
            f"{train_cfg.revisit_max_m} and revisit_m_per_step {train_cfg.revisit_m_per_step} > 0)"
        )
    if not 0 <= train_cfg.goal_turn_share <= 1 or not (
        0 <= train_cfg.goal_turn_max_deg <= 180
        and train_cfg.goal_turn_fov_deg > 0
        and train_cfg.goal_turn_deg_per_step > 0
    ):
        raise UserError(
            f"--goal-turn-share {train_cfg.goal_turn_share}: must be in [0, 1] (goal_turn_max_deg "
            f"{train_cfg.goal_turn_max_deg} in [0, 180], goal_turn_fov_deg and "
            "goal_turn_deg_per_step > 0)"
        )
    jitter = (
        train_cfg.photometric_gain,
        train_cfg.photometric_color,
        train_cfg.photometric_contrast,
        train_cfg.photometric_gamma,
    )
    if not 0 <= train_cfg.photometric_share <= 1 or not all(0 <= r <= 3 for r in jitter):
        raise UserError(
            f"--photometric-share {train_cfg.photometric_share}: must be in [0, 1] (the log-space "
            f"ranges photometric_gain/color/contrast/gamma {jitter} in [0, 3])"
        )
    if not 0 <= train_cfg.twin_share <= 1:
        raise UserError(f"--twin-share {train_cfg.twin_share}: must be in [0, 1]")
    if not (train_cfg.action_weight > 0 and math.isfinite(train_cfg.action_weight)):
        raise UserError(f"--action-weight {train_cfg.action_weight}: must be a finite number > 0")
    if not train_cfg.kl_free_nats >= 0:
        raise UserError(f"--kl-free-nats {train_cfg.kl_free_nats}: must be >= 0")
    # Settable only in a --config file: name the file and the key.
    where = str(args.config) if args.config else "the train config"
    for key in ("checkpoint_every", "log_every", "max_horizon", "val_batches"):
        if not getattr(train_cfg, key) >= 1:
            raise UserError(f"{where}: train.{key} {getattr(train_cfg, key)}: must be >= 1")
    # A negative is "farther than any positive": labelled at or under max_horizon it would sit
    # among the temporal labels and teach that an unrelated image is a reachable goal.
    if train_cfg.negative_fraction > 0 and not train_cfg.negative_distance > train_cfg.max_horizon:
        raise UserError(
            f"{where}: train.negative_distance {train_cfg.negative_distance} must exceed "
            f"train.max_horizon {train_cfg.max_horizon} when negatives are mined"
        )
    if not train_cfg.val_every >= 0:
        raise UserError(f"{where}: train.val_every {train_cfg.val_every}: must be >= 0 (0: off)")
    if not 0 <= train_cfg.val_fraction < 1:
        raise UserError(f"{where}: train.val_fraction {train_cfg.val_fraction}: must be in [0, 1)")
    if not model_cfg.width > 0:
        raise UserError(f"--width {model_cfg.width}: the width multiplier must be > 0")
    if not train_cfg.learning_rate > 0 or not train_cfg.beta >= 0:
        raise UserError(
            f"--lr {train_cfg.learning_rate} / --beta {train_cfg.beta}: need lr > 0 and beta >= 0"
        )
    return model_cfg, train_cfg


def _maybe_init_distributed():
    coord = os.environ.get("RECON_COORDINATOR")
    if not coord:
        return
    import jax

    if coord == "auto":
        jax.distributed.initialize()
    else:
        jax.distributed.initialize(
            coordinator_address=coord,
            num_processes=_env_int("RECON_NUM_PROCESSES"),
            process_id=_env_int("RECON_PROCESS_ID"),
        )


def _env_int(name: str) -> int:
    from recon_jax.errors import UserError

    value = os.environ.get(name)
    try:
        return int(value)
    except (TypeError, ValueError):
        raise UserError(
            f"RECON_COORDINATOR is set, so {name} must be an integer (got {value!r})"
        ) from None


# XLA command buffers (CUDA graphs) over fusions, GEMMs and cuDNN/custom calls, for graphs of
# any size: +13% samples/s for the paper config at batch 128 bf16 on an H100, neutral at batch
# 512 (docs/BENCHMARKS.md run 5). XLA_FLAGS are read when the backend starts, so `recon train`
# adds them before its first JAX call; CPU ignores them.
COMMAND_BUFFER_FLAGS = (
    "--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN",
    "--xla_gpu_graph_min_graph_size=1",
)


def with_command_buffers(environ) -> str | None:
    """XLA_FLAGS with COMMAND_BUFFER_FLAGS added, or None to leave them as they are: when the
    user's XLA_FLAGS already set command buffers, or RECON_COMMAND_BUFFERS=0."""
    flags = environ.get("XLA_FLAGS", "")
    if environ.get("RECON_COMMAND_BUFFERS", "1") == "0" or "xla_gpu_enable_command_buffer" in flags:
        return None
    return " ".join([flags, *COMMAND_BUFFER_FLAGS]).strip()


def run(args) -> int:
    from recon_jax.errors import UserError

    if not Path(args.data).is_dir():
        raise UserError(f"--data {args.data}: not a directory")
    flags = with_command_buffers(os.environ)
    if flags is not None:
        os.environ["XLA_FLAGS"] = flags
    _maybe_init_distributed()
    from recon_jax import train as train_lib

    model_cfg, train_cfg = resolve_configs(args)
    result = train_lib.train(
        args.data,
        args.workdir,
        model_cfg,
        train_cfg,
        progress=not args.no_progress,
        init_from=args.init_from,
    )
    where = Path(args.workdir) / "checkpoints"
    if not result.preempted:
        print(f"done at step {result.step}; checkpoints in {where}")
        return 0
    # Interrupted is not finished: a scheduler or script must not take it for done.
    code = interrupted_exit_status(result.signal)
    name = signal.Signals(result.signal).name if result.signal else "a signal"
    print(
        f"stopped by {name} at step {result.step} of {train_cfg.steps}; checkpoint saved in "
        f"{where}; rerun the same command to resume (exit status {code})"
    )
    return code


def interrupted_exit_status(signum: int | None) -> int:
    """The exit status of a run stopped by signal `signum`: 128 + its number, as a shell reports
    a process killed by it (130 SIGINT, 143 SIGTERM; SIGTERM's when unknown)."""
    return 128 + int(signum or signal.SIGTERM)
