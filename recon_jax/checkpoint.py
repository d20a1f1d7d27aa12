"""Orbax checkpoints of training runs and of inference-only models (no pickle anywhere).

A training checkpoint is one step directory `WORKDIR/checkpoints/<step>/` written by an orbax V0
`CheckpointManager` with a Composite of items:

    model/   params + batch stats (nnx.State trees, StandardSave)
    opt/     optimizer state, step, PRNG key data (StandardSave)
    data/    the grain iterator state, one small JSON per process (grain.checkpoint.CheckpointSave)
    config/  {"model": ModelConfig, "train": TrainConfig} as JSON (JsonSave)

An inference checkpoint (`save_model_only`) is a step-like directory with only `model/` and
`config/`. `load_model` reads either, given a workdir, its `checkpoints/` folder or one step
directory, and rebuilds the model from the stored config, so callers need no config of their own.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import logging
import sys
import time
import traceback
from pathlib import Path

import jax
import orbax.checkpoint as ocp
from flax import nnx

from recon_jax.config import ModelConfig, TrainConfig
from recon_jax.errors import UserError

CHECKPOINTS = "checkpoints"


def checkpoints_dir(workdir: str | Path) -> Path:
    return Path(workdir).absolute() / CHECKPOINTS


def manager(workdir: str | Path, *, max_to_keep: int = 3) -> ocp.CheckpointManager:
    """The run's CheckpointManager (async saves; call wait_until_finished / close)."""
    options = ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True)
    return ocp.CheckpointManager(checkpoints_dir(workdir), options=options)


@contextlib.contextmanager
def _read_only_manager(root: Path):
    """A read-only CheckpointManager without orbax's absl WARNINGs about read-only options,
    which would otherwise precede every one-line error on stderr."""
    absl_logger = logging.getLogger("absl")
    old = absl_logger.level
    absl_logger.setLevel(logging.ERROR)
    try:
        options = ocp.CheckpointManagerOptions(read_only=True)
        with ocp.CheckpointManager(root, options=options) as mngr:
            yield mngr
    finally:
        absl_logger.setLevel(old)


def latest_step(workdir: str | Path) -> int | None:
    """Newest complete checkpoint step under workdir, or None if there is none."""
    root = checkpoints_dir(workdir)
    if not root.is_dir():
        return None
    with _read_only_manager(root) as mngr:
        return mngr.latest_step()


def configs_dict(model_cfg: ModelConfig, train_cfg: TrainConfig | None = None) -> dict:
    out = {"model": dataclasses.asdict(model_cfg)}
    if train_cfg is not None:
        out["train"] = dataclasses.asdict(train_cfg)
    return out


def save(mngr, step: int, state, model_cfg, train_cfg, data_iter=None, *, force=False) -> bool:
    """Saves a TrainState (and the grain iterator, if given) as checkpoint `step`."""
    items = {
        "model": ocp.args.StandardSave({"params": state.params, "batch_stats": state.batch_stats}),
        "opt": ocp.args.StandardSave(
            {
                "opt_state": state.opt_state,
                "step": state.step,
                "rng": jax.random.key_data(state.rng),
            }
        ),
        "config": ocp.args.JsonSave(configs_dict(model_cfg, train_cfg)),
    }
    if data_iter is not None:
        import grain

        items["data"] = grain.checkpoint.CheckpointSave(data_iter)
    return mngr.save(step, args=ocp.args.Composite(**items), force=force)


def _with_sharding(tree, sharding):
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding), tree)


def restore_train_state(mngr, step: int, abstract_state, sharding, data_iter=None):
    """Restores checkpoint `step` into the structure of `abstract_state` (a TrainState of
    ShapeDtypeStructs, e.g. from train_state.abstract_train_state) placed with `sharding`.
    The grain iterator, if given, is restored in place."""
    model_t = {"params": abstract_state.params, "batch_stats": abstract_state.batch_stats}
    opt_t = {
        "opt_state": abstract_state.opt_state,
        "step": abstract_state.step,
        "rng": jax.eval_shape(jax.random.key_data, abstract_state.rng),
    }
    items = {
        "model": ocp.args.StandardRestore(_with_sharding(model_t, sharding)),
        "opt": ocp.args.StandardRestore(_with_sharding(opt_t, sharding)),
    }
    if data_iter is not None:
        import grain

        items["data"] = grain.checkpoint.CheckpointRestore(data_iter)
    where = f"{mngr.directory}/{step}"
    try:
        restored = mngr.restore(step, args=ocp.args.Composite(**items))
    except (ValueError, KeyError, TypeError, FileNotFoundError) as e:
        msg = str(e).splitlines()[0][:200] if str(e) else type(e).__name__
        raise UserError(
            f"{where}: checkpoint does not match the configured model ({msg})"
        ) from None
    opt = restored["opt"]
    return dataclasses.replace(
        abstract_state,
        params=restored["model"]["params"],
        batch_stats=restored["model"]["batch_stats"],
        opt_state=opt["opt_state"],
        step=opt["step"],
        rng=jax.random.wrap_key_data(opt["rng"]),
    )


def resolve_step_dir(path: str | Path) -> Path:
    """A workdir, its checkpoints/ folder, or a step directory -> the step directory to read."""
    path = Path(path).absolute()
    if not path.exists():
        raise UserError(f"{path}: checkpoint directory not found")
    if not path.is_dir():
        raise UserError(f"{path}: not a directory (expected a workdir or checkpoint directory)")
    if (path / "model").is_dir() and (path / "config").is_dir():
        return path
    root = path / CHECKPOINTS if (path / CHECKPOINTS).is_dir() else path
    try:
        with _read_only_manager(root) as mngr:
            step = mngr.latest_step()
    except Exception as e:  # orbax raises assorted errors on foreign directories
        raise UserError(
            f"{path}: not a readable checkpoint directory ({type(e).__name__})"
        ) from None
    if step is None:
        raise UserError(f"{path}: no checkpoint found (expected model/ and config/ or step dirs)")
    return root / str(step)


def read_configs(path: str | Path) -> tuple[ModelConfig, TrainConfig | None]:
    """The (ModelConfig, TrainConfig or None) stored with a checkpoint."""
    step_dir = resolve_step_dir(path)
    ckptr = ocp.Checkpointer(ocp.CompositeCheckpointHandler())
    try:
        data = ckptr.restore(step_dir, args=ocp.args.Composite(config=ocp.args.JsonRestore()))
        data = data["config"]
        model_cfg = ModelConfig(**data["model"])
        train_cfg = TrainConfig(**data["train"]) if "train" in data else None
    except Exception as e:  # missing item, bad JSON, unknown or missing keys
        msg = str(e).splitlines()[0][:200] if str(e) else type(e).__name__
        raise UserError(
            f"{step_dir}/config: missing or unreadable checkpoint config ({msg})"
        ) from None
    return model_cfg, train_cfg


def _is_abandoned_read_report(record: logging.LogRecord) -> bool:
    """Whether an asyncio log record reports one of orbax's abandoned array reads."""
    text = record.getMessage()
    if record.exc_info and record.exc_info[1] is not None:
        text += "".join(traceback.format_exception(*record.exc_info))
    return "exception was never retrieved" in text or "orbax" in text or "tensorstore" in text


def _drop_abandoned_read_reports(record: logging.LogRecord) -> bool:
    return not _is_abandoned_read_report(record)


def _restore_model_item(step_dir: Path, target):
    ckptr = ocp.Checkpointer(ocp.CompositeCheckpointHandler())
    # When one array fails to read (damaged files), orbax closes its event loop while other reads
    # are in flight; as they finish, tensorstore's threads print "RuntimeError: Event loop is
    # closed" tracebacks on sys.stderr, and asyncio logs the other failed reads (through handlers
    # that may hold the real stderr, so redirecting it is not enough, and at any time up to exit).
    # The stderr prints are swallowed until the reads go quiet (1 s, at most 5 s), and a filter on
    # the asyncio logger, installed before the restore starts and kept, drops the reports that
    # name orbax or tensorstore: the failure is one UserError. Other asyncio records pass.
    asyncio_logger = logging.getLogger("asyncio")
    if _drop_abandoned_read_reports not in asyncio_logger.filters:
        asyncio_logger.addFilter(_drop_abandoned_read_reports)
    captured = io.StringIO()
    with contextlib.redirect_stderr(captured):
        try:
            restored = ckptr.restore(
                step_dir, args=ocp.args.Composite(model=ocp.args.StandardRestore(target))
            )
            error = None
        except Exception as e:  # shape/structure mismatch or damaged files
            error = str(e).splitlines()[0][:200] if str(e) else type(e).__name__
            deadline, seen, quiet_since = time.monotonic() + 5.0, -1, time.monotonic()
            while time.monotonic() < deadline and time.monotonic() - quiet_since < 1.0:
                time.sleep(0.05)
                if captured.tell() != seen:
                    seen, quiet_since = captured.tell(), time.monotonic()
    if error is not None:
        raise UserError(f"{step_dir}: checkpoint does not match its config ({error})")
    sys.stderr.write(captured.getvalue())  # a good restore: pass on whatever was printed
    return restored["model"]


def load_model(checkpoint_dir: str | Path, *, dtype=None):
    """Loads (LatentGoalModel in eval mode, ModelConfig) from a checkpoint on the default device.

    checkpoint_dir: a training workdir (latest step), its checkpoints/ folder, a step directory,
    or a `save_model_only` directory. dtype: compute dtype (default float32).
    """
    import jax.numpy as jnp

    from recon_jax.models.goal_model import LatentGoalModel

    step_dir = resolve_step_dir(checkpoint_dir)
    model_cfg, _ = read_configs(step_dir)
    dtype = jnp.float32 if dtype is None else dtype
    abstract = nnx.eval_shape(lambda: LatentGoalModel(model_cfg, rngs=nnx.Rngs(0), dtype=dtype))
    graphdef, params, batch_stats = nnx.split(abstract, nnx.Param, nnx.BatchStat)
    device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    target = _with_sharding({"params": params, "batch_stats": batch_stats}, device)
    restored = _restore_model_item(step_dir, target)
    model = nnx.merge(graphdef, restored["params"], restored["batch_stats"])
    model.eval()
    return model, model_cfg


def save_model_only(model, cfg: ModelConfig, directory: str | Path) -> Path:
    """Writes a small inference checkpoint (params + batch stats + config) that load_model reads.

    `directory` must not exist yet (orbax refuses to overwrite).
    """
    directory = Path(directory).absolute()
    _, params, batch_stats = nnx.split(model, nnx.Param, nnx.BatchStat)
    ckptr = ocp.Checkpointer(ocp.CompositeCheckpointHandler())
    ckptr.save(
        directory,
        args=ocp.args.Composite(
            model=ocp.args.StandardSave({"params": params, "batch_stats": batch_stats}),
            config=ocp.args.JsonSave(configs_dict(cfg)),
        ),
    )
    return directory


def save_agent(agent, cfg: ModelConfig, directory: str | Path, *, overwrite: bool = False) -> Path:
    """save_model_only for a split AgentModel (e.g. the weights exploration fine-tuned), so
    `recon navigate`, the export and the experiments can load it like any checkpoint.

    overwrite: replace an existing directory (a rerun of the command that wrote it). The new
    weights are written beside it and swapped in by renames, so a kill midway leaves the old
    or the new checkpoint, never none."""
    import shutil

    directory = Path(directory).absolute()
    model = nnx.merge(agent.gd_eval, agent.params, agent.rest)
    if not (overwrite and directory.exists()):
        return save_model_only(model, cfg, directory)
    fresh = directory.with_name(f".{directory.name}.new")
    old = directory.with_name(f".{directory.name}.old")
    for stale in (fresh, old):  # left by a killed earlier swap
        if stale.exists():
            shutil.rmtree(stale)
    save_model_only(model, cfg, fresh)
    directory.rename(old)
    fresh.rename(directory)
    shutil.rmtree(old)
    return directory
