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

Every step directory written here also holds `recon_checksums.json`: the size and sha256 of
each of its other files, checked before a restore reads them (orbax stores no checksums, and
small in-place corruption of a data file loaded silently with wrong weights). See
`_ChecksummedRename` for when it is written and `check_checksums` for what is reported.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import hashlib
import io
import json
import logging
import os
import re
import sys
import time
import traceback
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp
from flax import nnx
from orbax.checkpoint.path import atomicity

from recon_jax.config import ModelConfig, TrainConfig
from recon_jax.errors import UserError

CHECKPOINTS = "checkpoints"


def checkpoints_dir(workdir: str | Path) -> Path:
    return Path(workdir).absolute() / CHECKPOINTS


# --- checksums: orbax stores none, so a few bad bytes in a data file could load as weights

MANIFEST = "recon_checksums.json"
_MANIFEST_FORMAT = "recon_jax checksums 1"
_MANIFEST_TMP = f".{MANIFEST}.tmp"
# Recorded in the step's _CHECKPOINT_METADATA (custom_metadata) by every save here, so that a
# step whose manifest was deleted is not taken for one written before checksums existed.
_PROMISE = {"recon_checksums": MANIFEST}
_STEP_METADATA = "_CHECKPOINT_METADATA"


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        while chunk := f.read(1 << 20):
            h.update(chunk)
    return h.hexdigest()


def _step_files(step_dir: Path) -> dict[str, Path]:
    """Every file under step_dir but the manifest, by POSIX path relative to step_dir."""
    out = {}
    for root, dirs, names in os.walk(step_dir):
        dirs.sort()
        for name in sorted(names):
            path = Path(root) / name
            rel = path.relative_to(step_dir).as_posix()
            # the manifest, and the temporary one a killed write_manifest can leave behind
            if rel not in (MANIFEST, _MANIFEST_TMP):
                out[rel] = path
    return out


def write_manifest(step_dir: str | Path) -> Path:
    """Writes step_dir/recon_checksums.json: size and sha256 of every other file of step_dir.

    Saves here call it (through _ChecksummedRename) before orbax's rename publishes the step;
    called by hand it stamps a checkpoint written without one, whose files must then be known
    good (the shipped models under data/ were stamped so, their bytes those git holds). The
    manifest goes to a temporary file first, then is renamed over: a reader sees the old
    manifest or the new one, never part of one. Hashing reads every byte once (about 1 s per
    GB on one core)."""
    step_dir = Path(step_dir)
    files = {
        rel: {"size": path.stat().st_size, "sha256": _sha256(path)}
        for rel, path in _step_files(step_dir).items()
    }
    text = json.dumps({"format": _MANIFEST_FORMAT, "files": files}, indent=1, sort_keys=True)
    tmp = step_dir / _MANIFEST_TMP
    with tmp.open("w") as f:
        f.write(text + "\n")
        f.flush()
        os.fsync(f.fileno())  # on disk before a rename can publish it
    os.replace(tmp, step_dir / MANIFEST)
    return step_dir / MANIFEST


class _ChecksummedRename(atomicity.AtomicRenameTemporaryPath):
    """orbax's atomic-rename commit of a step directory, with the checksum manifest written
    between orbax's last write into the temporary directory and the rename that publishes it.

    So a step directory exists under its final name only with its manifest: a save killed
    before the manifest (or during it) leaves `<step>.orbax-checkpoint-tmp`, which orbax
    lists as no step at all, i.e. incomplete, and the run resumes from the step before. (A
    manifest written after the rename would leave a window in which a finished step has none;
    that step could then only be trusted unverified, like a legacy one, or refused, which would
    break "a run killed at any moment resumes with the same command".)

    orbax calls finalize only on the primary process, after every process has written its
    files (the async_write_complete barrier; the synchronous Checkpointer has the same
    barrier), with the others waiting at the next barrier: one manifest covers the files of
    all processes, on the shared --workdir train.py requires. For async saves this runs in
    orbax's background commit thread, so hashing does not hold up training steps.

    The step part repeats orbax 0.12.8's AtomicRenameTemporaryPath.finalize (commit time into
    _CHECKPOINT_METADATA, commit_success.txt, rename; the version constraints.txt pins), since
    the manifest must see the first two and precede the third; tests/test_checkpoint.py checks
    that each file of a saved step is listed with its final bytes. The item directories
    (model/, opt/, ...) that orbax commits inside the temporary step use this class too and
    are committed by orbax's code unchanged."""

    async def finalize(self):
        is_item = atomicity.TMP_DIR_SUFFIX in self.get_final().parent.name
        if is_item or self._snapshot is not None:
            return await super().finalize()
        tmp = Path(str(self.get()))
        store = self._checkpoint_metadata_store
        if store is not None:
            await asyncio.to_thread(store.wait_until_finished)
            await asyncio.to_thread(
                store.update,
                file_path=self.get() / _STEP_METADATA,
                commit_timestamp_nsecs=time.time_ns(),
            )
            await asyncio.to_thread(store.wait_until_finished)
        commit = f"Checkpoint commit was successful to {self.get_final()}"
        await asyncio.to_thread((tmp / atomicity.COMMIT_SUCCESS_FILE).write_text, commit)
        await asyncio.to_thread(write_manifest, tmp)
        await asyncio.to_thread(tmp.rename, Path(str(self.get_final())))


def has_manifest(step_dir: str | Path) -> bool:
    return (Path(step_dir) / MANIFEST).is_file()


def _promises_manifest(step_dir: Path) -> bool:
    """Whether the step's orbax metadata says it was saved with a manifest (by this module)."""
    try:
        meta = json.loads((step_dir / _STEP_METADATA).read_bytes())
        return (meta.get("custom_metadata") or {}).get("recon_checksums") == MANIFEST
    except (OSError, ValueError, AttributeError):
        return False  # unreadable: orbax's restore reports it


def _checksum_problem(step_dir: Path, items: tuple[str, ...] | None) -> tuple[str, str] | None:
    """(kind, one-line message) for the first file of step_dir that disagrees with its manifest,
    as _restore_error gives them ("damaged", "incomplete"); None when all agree or there is no
    manifest to check against (a legacy checkpoint). items: check only the files at the top of
    step_dir and in these item directories (what the caller is about to read); None: all."""
    path = step_dir / MANIFEST
    if not path.is_file():
        if _promises_manifest(step_dir):
            return "incomplete", f"{step_dir}: incomplete checkpoint ({MANIFEST} missing)"
        return None
    try:
        manifest = json.loads(path.read_bytes())
        if manifest.get("format") != _MANIFEST_FORMAT:
            raise ValueError(f"format {manifest.get('format')!r}, expected {_MANIFEST_FORMAT!r}")
        listed = {
            rel: (int(entry["size"]), str(entry["sha256"]))
            for rel, entry in manifest["files"].items()
        }
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as e:
        why = _short(str(e), 120) or type(e).__name__
        return "damaged", f"{step_dir}: damaged checkpoint ({MANIFEST}: unreadable ({why}))"

    def wanted(rel: str) -> bool:
        return items is None or "/" not in rel or rel.split("/", 1)[0] in items

    listed = {rel: v for rel, v in listed.items() if wanted(rel)}
    present = {rel: p for rel, p in _step_files(step_dir).items() if wanted(rel)}
    gone, added = sorted(set(listed) - set(present)), sorted(set(present) - set(listed))
    if gone:
        return (
            "incomplete",
            f"{step_dir}: incomplete checkpoint ({gone[0]} missing, {MANIFEST} lists it)",
        )
    damaged = f"{step_dir}: damaged checkpoint"
    if added:
        return "damaged", f"{damaged} ({added[0]}: a file {MANIFEST} does not list)"
    sizes = {rel: present[rel].stat().st_size for rel in listed}
    for rel, (size, _) in sorted(listed.items()):  # sizes first: a cut file needs no reading
        if sizes[rel] != size:
            return "damaged", f"{damaged} ({rel}: {sizes[rel]} bytes, {MANIFEST} says {size})"
    for rel, (_, digest) in sorted(listed.items()):
        if _sha256(present[rel]) != digest:
            return "damaged", f"{damaged} ({rel}: sha256 differs from {MANIFEST})"
    return None


def check_checksums(step_dir: str | Path, items: tuple[str, ...] | None = None) -> bool:
    """UserError, one line naming step_dir and the file, when a file of the step directory is
    missing, added, or of other size or sha256 than its manifest says (items: as
    _checksum_problem; in a multi-process run every process must call it: they agree on the
    verdict, _agreed_problem). True if the manifest was checked, False for a legacy
    checkpoint: saved before checksums existed (no manifest, none promised), loaded
    unverified."""
    step_dir = Path(step_dir)
    problem = _agreed_problem(step_dir, _checksum_problem(step_dir, items))
    if problem is not None:
        raise UserError(problem[1])
    return has_manifest(step_dir)


def manager(workdir: str | Path, *, max_to_keep: int = 3) -> ocp.CheckpointManager:
    """The run's CheckpointManager (async saves; call wait_until_finished / close). Each step it
    saves carries a checksum manifest (_ChecksummedRename)."""
    options = ocp.CheckpointManagerOptions(
        max_to_keep=max_to_keep, create=True, temporary_path_class=_ChecksummedRename
    )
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
    args = ocp.args.Composite(**items)
    return mngr.save(step, args=args, force=force, custom_metadata=dict(_PROMISE))


def _with_sharding(tree, sharding):
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding), tree)


# What each item of a training checkpoint holds, for the message when one is missing.
_ITEMS = {
    "model": "weights and BatchNorm statistics",
    "opt": "optimizer state, step and PRNG key",
    "data": "data iterator position",
}


def restore_train_state(mngr, step: int, abstract_state, sharding, data_iter=None):
    """Restores checkpoint `step` into the structure of `abstract_state` (a TrainState of
    ShapeDtypeStructs, e.g. from train_state.abstract_train_state) placed with `sharding`.
    The grain iterator, if given, is restored in place.

    UserError, one line naming the step directory, when an item is missing, a file is damaged
    (differs from the checksum manifest: the file; or, in a legacy checkpoint without one,
    truncated or undecodable: the array and the reason; and the previous complete step if
    there is one) or the arrays do not fit the configured model. Nothing is deleted."""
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
    step_dir = Path(str(mngr.directory)) / str(step)
    missing = [name for name in items if not (step_dir / name).is_dir()]
    if missing:
        what = ", ".join(f"{name}/ ({_ITEMS[name]})" for name in missing)
        keep = "" if "model" in missing else f" (or keep its weights: --init-from {step_dir})"
        raise UserError(
            f"{step_dir}: incomplete checkpoint: no {what}; {_fallback(mngr, step)}{keep}"
        )
    # before orbax reads a byte of it; every process of a multi-process run the same verdict
    problem = _agreed_problem(step_dir, _checksum_problem(step_dir, None))
    if problem is not None:
        raise UserError(f"{problem[1]}; {_fallback(mngr, step)}")
    try:
        restored = _restore_quietly(lambda: mngr.restore(step, args=ocp.args.Composite(**items)))
    except Exception as e:  # damaged files, a model of other shapes, ...
        kind, msg = _restore_error(step_dir, e, "the configured model")
        if kind in ("damaged", "incomplete"):
            msg = f"{msg}; {_fallback(mngr, step)}"
        raise UserError(msg) from None
    opt = restored["opt"]
    return dataclasses.replace(
        abstract_state,
        params=restored["model"]["params"],
        batch_stats=restored["model"]["batch_stats"],
        opt_state=opt["opt_state"],
        step=opt["step"],
        rng=jax.random.wrap_key_data(opt["rng"]),
    )


def _agreed_problem(step_dir: Path, problem):
    """problem, or, where this process found none but another did, a problem naming that
    process: each process checks the files itself, and one that went on into orbax's restore
    while another stopped would wait for it at a collective for ever (a host that sees other
    bytes: a stale NFS cache, a copy of its own)."""
    if jax.process_count() == 1:
        return problem
    from jax.experimental import multihost_utils

    flags = np.asarray(multihost_utils.process_allgather(np.int32(problem is not None)))
    if problem is not None or not flags.any():
        return problem
    others = ", ".join(str(i) for i in np.flatnonzero(flags.reshape(-1)))
    return ("damaged", f"{step_dir}: process {others} found this checkpoint damaged (its "
            "output names the file); this process read it intact")  # fmt: skip


def _fallback(mngr, step: int) -> str:
    """What to do about an unusable step: the step before it, if any, resumes once this one is
    out of the way (the user moves it: nothing is deleted here)."""
    return _fallback_among(mngr.all_steps(), step)


def read_resume_configs(workdir: str | Path, step: int) -> tuple[ModelConfig, TrainConfig | None]:
    """read_configs of the step a run resumes from; where that step is unusable (its configs or
    manifest damaged or missing), the one-line error also says which step to fall back to."""
    try:
        return read_configs(checkpoints_dir(workdir) / str(step))
    except UserError as e:
        steps = [int(p.name) for p in checkpoints_dir(workdir).iterdir() if p.name.isdigit()]
        raise UserError(f"{e}; {_fallback_among(steps, step)}") from None


def _fallback_among(steps, step: int) -> str:
    earlier = [s for s in steps if s < step]
    if earlier:
        return (
            f"the previous checkpoint is step {max(earlier)}: delete or move away this step "
            "directory to resume from it"
        )
    return (
        "there is no earlier checkpoint: delete or move away this step directory to train from "
        "step 0"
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
    check_checksums(step_dir, ("config",))  # a few small files: the weights are checked on load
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


def _is_abandoned_read(unraisable) -> bool:
    """Whether a sys.unraisablehook report is one of orbax's abandoned array reads: a read
    coroutine of a failed restore, closed when it is garbage collected (at exit, often)."""
    code = getattr(unraisable.object, "cr_code", None)
    where = getattr(code, "co_filename", "")
    exc = unraisable.exc_value
    text = "".join(traceback.format_exception(exc)) if exc is not None else ""
    return "orbax" in where or "tensorstore" in where or "while reading array index" in text


def _drop_abandoned_read_unraisables() -> None:
    """Wraps sys.unraisablehook (once) so that _is_abandoned_read reports are dropped and
    all others go to the hook that was there."""
    hook = sys.unraisablehook
    if getattr(hook, "_recon_drops_abandoned_reads", False):
        return

    def drop_abandoned_reads(unraisable):
        if not _is_abandoned_read(unraisable):
            hook(unraisable)

    drop_abandoned_reads._recon_drops_abandoned_reads = True
    sys.unraisablehook = drop_abandoned_reads


ABANDONED_READ_WARNING = r"coroutine '_read_array\w*' was never awaited"


def _restore_quietly(restore: Callable[[], Any]):
    """restore() (an orbax restore), without the noise orbax leaves when an array fails to read.

    When one array fails to read (damaged files), orbax closes its event loop while other reads
    are in flight; as they finish, tensorstore's threads print "RuntimeError: Event loop is
    closed" tracebacks on sys.stderr, and asyncio logs the other failed reads (through handlers
    that may hold the real stderr, so redirecting it is not enough, and at any time up to exit).
    The stderr prints are swallowed until the reads go quiet (1 s, at most 5 s), and a filter on
    the asyncio logger, installed before the restore starts and kept, drops the reports that
    name orbax or tensorstore: the caller turns the exception into one UserError
    (_restore_error). The abandoned read coroutines, garbage collected later (at exit, often),
    report "Exception ignored in: <coroutine ...>" with the TensorStore spec: after a failure
    sys.unraisablehook drops those too. Other asyncio records and unraisable reports pass, and
    so does stderr of a good restore."""
    asyncio_logger = logging.getLogger("asyncio")
    if _drop_abandoned_read_reports not in asyncio_logger.filters:
        asyncio_logger.addFilter(_drop_abandoned_read_reports)
    captured = io.StringIO()
    error = None
    with contextlib.redirect_stderr(captured):
        try:
            restored = restore()
        except Exception as e:
            error = e
            _drop_abandoned_read_unraisables()
            # A read orbax created but never started is destroyed unawaited, at exit often:
            # "sys:1: RuntimeWarning: coroutine '_read_array_index_and_device_put' was never
            # awaited" plus a tracemalloc hint, two more lines after the one-line error (seen
            # now and then in CI's `recon predict` on a mismatched checkpoint).
            warnings.filterwarnings(
                "ignore", message=ABANDONED_READ_WARNING, category=RuntimeWarning
            )
            deadline, seen, quiet_since = time.monotonic() + 5.0, -1, time.monotonic()
            while time.monotonic() < deadline and time.monotonic() - quiet_since < 1.0:
                time.sleep(0.05)
                if captured.tell() != seen:
                    seen, quiet_since = captured.tell(), time.monotonic()
    if error is not None:
        raise error
    sys.stderr.write(captured.getvalue())  # a good restore: pass on whatever was printed
    return restored


# TensorStore's errors start with an absl status code; these mean the stored bytes are bad
# (OUT_OF_RANGE: a truncated file; DATA_LOSS, FAILED_PRECONDITION: undecodable data; NOT_FOUND:
# a file gone), as opposed to a restore target of other shapes, which orbax itself reports.
_DAMAGE_CODES = (
    "OUT_OF_RANGE",
    "DATA_LOSS",
    "FAILED_PRECONDITION",
    "NOT_FOUND",
    "INVALID_ARGUMENT",
)
_TS_STATUS = re.compile(r"^([A-Z_]+): (.*)", re.DOTALL)
_TS_FILE_ERROR = re.compile(r"Error (?:reading|opening|decoding) ")
_TS_KEY = re.compile(r'Error reading "([^"]*)"')
_TS_WHERE = re.compile(r'in OCDBT database at local file "[^"]*": |at local file "[^"]*": ')


def _exception_chain(e: BaseException) -> list[BaseException]:
    """e and what it was raised from or while handling (__cause__, else __context__)."""
    chain: list[BaseException] = []
    while e is not None and not any(e is seen for seen in chain):
        chain.append(e)
        e = e.__cause__ or e.__context__
    return chain


def _short(text: str, limit: int = 200) -> str:
    """A one-line excerpt of an error text: no TensorStore spec dumps, no padding advice."""
    text = text.strip().splitlines()[0] if text.strip() else ""
    for tail in (" See full TensorStore details", " Truncating/padding", " [tensorstore_spec"):
        text = text.split(tail)[0]
    text = text.rstrip(" :.")
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _array_name(key: str) -> str:
    """The array a TensorStore key belongs to: 'params.encoder_head.kernel.value/0.0' ->
    'params.encoder_head.kernel'."""
    name = key.split("/")[0]
    return name.removesuffix(".value")


def _damage(step_dir: Path, e: BaseException) -> str | None:
    """'array: reason' when e, or an exception it came from, says a stored file is truncated or
    corrupt; None when nothing in the chain does (e.g. a genuine shape mismatch)."""
    chain = _exception_chain(e)
    for x in chain:
        status = _TS_STATUS.match(str(x))
        if not (status and status.group(1) in _DAMAGE_CODES and _TS_FILE_ERROR.search(str(x))):
            continue
        text = status.group(2).replace(f"{step_dir}/", "")  # paths relative to the step
        key = _TS_KEY.search(text)
        where = _TS_WHERE.search(text)
        reason = text[where.end() :] if where else text
        reason = _short(re.sub(r"(; at (uncompressed )?byte \d+)+", "", reason), 160)
        return f"{_array_name(key.group(1))}: {reason}" if key else reason
    for x in chain:
        if isinstance(x, json.JSONDecodeError):
            return f"{_unparsable_json(step_dir) or 'a JSON file'}: {_short(str(x), 120)}"
    for x in chain:
        if str(x).startswith("Encountered error while reading array"):
            return f"an array could not be read ({_short(str(x), 120)})"
    return None


# The JSON files of a step directory (orbax metadata, grain iterator states, the config).
_JSON_NAMES = ("_CHECKPOINT_METADATA", "_METADATA", "_sharding", "metadata")


def _unparsable_json(step_dir: Path) -> str | None:
    """The first JSON file under step_dir (relative path) that does not parse, if any: a
    JSONDecodeError of a restore does not say which file it read."""
    for path in sorted(step_dir.rglob("*")):
        is_json = path.name in _JSON_NAMES or path.suffix == ".json"
        if not (is_json or path.parent.name == "array_metadatas") or not path.is_file():
            continue
        try:
            json.loads(path.read_bytes())
        except (ValueError, OSError):
            return str(path.relative_to(step_dir))
    return None


# grain's restore of a missing iterator state: ValueError("File ... does not exist.")
_NO_FILE = re.compile(r"File (\S+) does not exist")


def _restore_error(step_dir: Path, e: BaseException, expected: str) -> tuple[str, str]:
    """(kind, one-line message) for a failed orbax restore of step_dir. kind: "damaged" (a
    truncated or corrupt file, named with the array), "incomplete" (a file gone), "mismatch"
    (arrays that do not fit `expected`), "unreadable" (anything else)."""
    damage = _damage(step_dir, e)
    if damage is not None:
        return "damaged", f"{step_dir}: damaged checkpoint ({damage})"
    no_file = _NO_FILE.search(str(e))
    if isinstance(e, FileNotFoundError) or no_file or "was not found in the checkpoint" in str(e):
        what = no_file.group(1) if no_file else getattr(e, "filename", None) or _short(str(e))
        what = str(what).replace(f"{step_dir}/", "")
        return "incomplete", f"{step_dir}: incomplete checkpoint ({what} missing)"
    if isinstance(e, OSError):
        return "unreadable", f"{step_dir}: cannot read the checkpoint ({e.strerror or e})"
    msg = _short(str(e)) or type(e).__name__
    if isinstance(e, ValueError | KeyError | TypeError):
        return "mismatch", f"{step_dir}: checkpoint does not match {expected} ({msg})"
    return "unreadable", f"{step_dir}: unreadable checkpoint ({type(e).__name__}: {msg})"


def _restore_model_item(step_dir: Path, target):
    if not (step_dir / "model").is_dir():
        raise UserError(f"{step_dir}: incomplete checkpoint: no model/ ({_ITEMS['model']})")
    check_checksums(step_dir, ("model", "config"))  # opt/ and data/ are not read here
    ckptr = ocp.Checkpointer(ocp.CompositeCheckpointHandler())
    args = ocp.args.Composite(model=ocp.args.StandardRestore(target))
    try:
        restored = _restore_quietly(lambda: ckptr.restore(step_dir, args=args))
    except Exception as e:  # shape/structure mismatch or damaged files
        raise UserError(_restore_error(step_dir, e, "its config")[1]) from None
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
    ckptr = ocp.Checkpointer(
        ocp.CompositeCheckpointHandler(), temporary_path_class=_ChecksummedRename
    )
    ckptr.save(
        directory,
        args=ocp.args.Composite(
            model=ocp.args.StandardSave({"params": params, "batch_stats": batch_stats}),
            config=ocp.args.JsonSave(configs_dict(cfg)),
        ),
        custom_metadata=dict(_PROMISE),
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
