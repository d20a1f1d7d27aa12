"""Pretraining loop of the latent goal model: data -> sharded jitted steps -> metrics, checkpoints.

`train(data_dir, workdir, model_cfg, train_cfg)` resumes from the latest checkpoint in workdir, so
a killed run restarted with the same command ends with the same parameters as an uninterrupted
one (the data iterator, optimizer state, step and PRNG key are all checkpointed, and the step key
is fold_in(key, step)). Outputs in workdir: config.json, metrics.csv, checkpoints/<step>/.

Multi-host launch (one process per host, each owning its local accelerators):

    # on every host i of N, same command, same shared (or per-host mirrored) --data;
    # --workdir must be on a filesystem every host can write (orbax writes one checkpoint):
    RECON_COORDINATOR=host0:1234 RECON_NUM_PROCESSES=N RECON_PROCESS_ID=i \\
        recon train --data /data/recon --workdir /shared/run1 --batch-size 1024

`recon train` calls `jax.distributed.initialize(coordinator, N, i)` when RECON_COORDINATOR is
set (on Slurm / TPU / Open MPI `RECON_COORDINATOR=auto` lets JAX detect the three values). Each
process reads its own shard (per-process batch = batch_size // N) and
`jax.make_array_from_process_local_data` assembles the global batch; the mesh spans all devices of
all processes. Preemption: single-process runs stop at the next step boundary and save on SIGTERM
or SIGINT (Ctrl-C; a second Ctrl-C aborts at once, keeping the last checkpoint), and `recon train`
then exits 128 + the signal number (143, 130): stopped, not done; multi-process runs use orbax's
synchronised preemption check on SIGTERM (every host must stop at the same step), to which a
Ctrl-C on any process is passed on as SIGTERM.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import json
import math
import os
import signal
import threading
import time
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from recon_jax import checkpoint as ckpt
from recon_jax import train_state as ts
from recon_jax.config import ModelConfig, TrainConfig
from recon_jax.errors import UserError

TRAIN_KEYS = ("loss", "nll", "kl", "distance_mae_steps", "positive_distance_mae_steps",
              "action_mae", "grad_norm", "beta")  # fmt: skip
VAL_KEYS = ("loss", "nll", "kl", "distance_mae_steps", "positive_distance_mae_steps",
            "action_mae")  # fmt: skip
CSV_FIELDS = ("step",) + TRAIN_KEYS + ("samples_per_s",) + tuple(f"val_{k}" for k in VAL_KEYS)


@dataclasses.dataclass
class TrainResult:
    """state: final TrainState; step: updates done; preempted: stopped early by a signal (a
    checkpoint of `step` saved); signal: that signal's number (signal.SIGTERM, SIGINT), or None."""

    state: ts.TrainState
    step: int
    preempted: bool
    workdir: Path
    signal: int | None = None


def default_iterator_fn(data_dir, model_cfg: ModelConfig, train_cfg: TrainConfig):
    """`make(split, seed) -> grain iterator` over the RECON-layout files in data_dir."""

    def make(split: str, seed: int):
        from recon_jax.data import pipeline

        out = pipeline.build_iterator(
            data_dir,
            model_cfg,
            train_cfg,
            split=split,
            seed=seed,
            process_index=jax.process_index(),
            process_count=jax.process_count(),
            num_workers=train_cfg.num_workers,
        )
        return out[0] if isinstance(out, tuple) else out

    return make


class _StopFlag:
    """SIGTERM or SIGINT (Ctrl-C) -> a flag the loop polls between steps, to save and stop there
    (saving inside a handler is unsafe). `signum`: the first signal caught, None if none.

    Another SIGINT (Ctrl-C again) raises KeyboardInterrupt at once: the run ends with the
    checkpoints it has. Inside `saving()` it waits for the checkpoint being written (an abort
    there leaves a half-written step and tensorstore's tracebacks); a third one aborts even then.
    """

    SIGNALS = (signal.SIGTERM, signal.SIGINT)

    def __init__(self):
        self.signum: int | None = None
        self._old: dict = {}
        self._saving = False
        self._more_sigints = 0
        self._forward = False  # several processes: SIGINT is forwarded as SIGTERM

    @property
    def set(self) -> bool:
        return self.signum is not None

    def __enter__(self):
        # With several processes jax.distributed's preemption notifier owns SIGTERM (the loop
        # asks mngr.reached_preemption, which has every process stop at one step), and
        # replacing its handler would swallow the signal: no checkpoint before the kill. There
        # a Ctrl-C is passed on to the notifier as SIGTERM: one host alone cannot stop at a
        # step the others agree on, the notifier can (it was a KeyboardInterrupt at once).
        if threading.current_thread() is threading.main_thread():
            self._forward = jax.process_count() > 1
            for signum in (signal.SIGINT,) if self._forward else self.SIGNALS:
                # An ignored signal stays ignored (a background job of a script starts with
                # SIGINT ignored, so that Ctrl-C in the terminal is not meant for it).
                if signal.getsignal(signum) is not signal.SIG_IGN:
                    self._old[signum] = signal.signal(signum, self._handle)
        return self

    def _handle(self, signum, frame):
        if self.signum is None:
            self.signum = signum
            if self._forward:
                os.kill(os.getpid(), signal.SIGTERM)  # to jax's preemption notifier
            return
        if signum == signal.SIGINT:  # asked again: do not wait for the step to end
            self._more_sigints += 1
            if not self._saving or self._more_sigints >= 2:
                raise KeyboardInterrupt

    @contextlib.contextmanager
    def saving(self):
        self._saving = True
        try:
            yield
        finally:
            self._saving = False

    def __exit__(self, *exc):
        for signum, old in self._old.items():
            signal.signal(signum, old)
        self._old = {}


class _MetricsLog:
    """metrics.csv writer; on resume drops rows past the restored step (they were not saved)."""

    def __init__(self, path: Path, resume_step: int, enabled: bool):
        self.path, self.enabled = path, enabled
        if not enabled:
            return
        rows = []
        if resume_step > 0 and path.exists():
            with path.open() as f:
                rows = [r for r in csv.DictReader(f) if int(r["step"]) <= resume_step]
        with path.open("w", newline="") as f:
            w = csv.DictWriter(f, CSV_FIELDS)
            w.writeheader()
            w.writerows(rows)

    def write(self, row: dict):
        if self.enabled:
            with self.path.open("a", newline="") as f:
                csv.DictWriter(f, CSV_FIELDS).writerow(row)


def _check_resume_config(
    workdir: Path, step: int, model_cfg: ModelConfig, train_cfg: TrainConfig
) -> list[str]:
    """UserError if the checkpoint holds another model; else the training settings that differ
    from the checkpoint's (a resumed run may change them, e.g. more steps, but is told so)."""
    saved, saved_train = ckpt.read_resume_configs(workdir, step)
    if saved != model_cfg:
        diff = [
            f"{f.name}={getattr(model_cfg, f.name)!r} (checkpoint: {getattr(saved, f.name)!r})"
            for f in dataclasses.fields(ModelConfig)
            if getattr(saved, f.name) != getattr(model_cfg, f.name)
        ]
        raise UserError(
            f"{workdir}: checkpoint step {step} has a different model config: {', '.join(diff)}"
        )
    if saved_train is None:
        return []
    if saved_train.num_workers != train_cfg.num_workers:
        # grain's saved iterator state has a shape per worker count: another count fails to
        # restore (KeyError / IndexError deep in grain, read as "does not match its config")
        raise UserError(
            f"{workdir}: checkpoint step {step} saved the data position of "
            f"{saved_train.num_workers} grain worker(s), this run asks for "
            f'{train_cfg.num_workers}; resume with "num_workers": {saved_train.num_workers} in '
            f'--config\'s "train", or train into a new --workdir with --init-from {workdir}'
        )
    return [
        f"{f.name}={getattr(train_cfg, f.name)!r} (checkpoint: {getattr(saved_train, f.name)!r})"
        for f in dataclasses.fields(TrainConfig)
        if getattr(saved_train, f.name) != getattr(train_cfg, f.name)
    ]


def _check_data_order(workdir: Path, start: int, order_now: dict | None, lead: bool) -> None:
    """workdir/data_order.json records what the train iterator's saved position means (number
    of examples, global batch, seed: pipeline.build_iterator). Resuming with other values would
    read a different epoch order from the saved batch count and skip or repeat examples without
    a sign, so it is a UserError; a fresh run (or one saved before the file existed) writes it."""
    if order_now is None:  # a caller's own iterator_fn: nothing to compare
        return
    path = workdir / "data_order.json"
    if start and path.exists():
        try:
            saved = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise UserError(f"{path}: unreadable ({e})") from None
        if saved != order_now:
            diff = ", ".join(f"{k} {saved.get(k)} -> {v}" for k, v in order_now.items()
                             if saved.get(k) != v)  # fmt: skip
            raise UserError(
                f"{path}: the data changed since the checkpoint ({diff}): resuming would skip or "
                f"repeat examples; train into a new --workdir with --init-from {workdir}"
            )
        return
    if lead:
        path.write_text(json.dumps(order_now, indent=1, sort_keys=True))


def _check_same_data_everywhere(iterators, n_proc: int) -> None:
    """Each process scans its own copy of the data and takes its shard of one global order:
    copies that differ (a file missing on one host) would give shards that overlap or leave
    examples out, without a sign. One all-gather at start of each split's file fingerprint
    (pipeline.files_fingerprint) and example count."""
    if n_proc == 1:
        return
    from jax.experimental import multihost_utils

    for it in iterators:
        if it is None or not hasattr(it, "data_fingerprint"):
            continue  # a caller's own iterator_fn
        mine = np.array([it.data_fingerprint, it.data_order["examples"]], np.int64)
        every = np.asarray(multihost_utils.process_allgather(mine)).reshape(n_proc, 2)
        if not np.all(every == every[0]):
            raise UserError(
                f"the processes see different {it.data_order['split']} data: examples per "
                f"process {every[:, 1].tolist()}, file lists "
                f"{'equal' if np.all(every[:, 0] == every[0, 0]) else 'differ'}; every host "
                "must read the same files (its --data copy differs)"
            )


def _check_init_config(checkpoint_dir, model_cfg: ModelConfig) -> None:
    """UserError unless checkpoint_dir (--init-from) holds a model of exactly model_cfg, or the
    same model without the bottleneck (a deterministic model whose bottleneck is opened), or
    an early-fusion one for a late-fusion model (_late_from_early), or both."""
    saved, _ = ckpt.read_configs(ckpt.resolve_step_dir(checkpoint_dir))
    diff = {
        f.name: (getattr(saved, f.name), getattr(model_cfg, f.name))
        for f in dataclasses.fields(model_cfg)
        if getattr(saved, f.name) != getattr(model_cfg, f.name)
    }
    # Fine-tuning may open a bottleneck, go to late fusion or to per-picture input standardisation
    # (its 0.5 keeps the first layer's input spread: models.goal_model.normalize_images).
    allowed = {
        "bottleneck": (False, True),
        "encoder_fusion": ("early", "late"),
        "input_norm": ("unit", "image"),
    }
    if diff and all(allowed.get(k) == v for k, v in diff.items()):
        return
    if diff:
        raise UserError(
            f"--init-from {checkpoint_dir}: model config differs (saved, asked): {diff}"
        )


# The posterior std a deterministic model's bottleneck opens with (see _open_bottleneck).
OPENED_LOG_STD = math.log(0.1)


def _open_bottleneck(params, latent_dim: int):
    """A no-bottleneck model's params as a bottleneck model's: the encoder head's outputs become
    the posterior means, and new log-std outputs start at OPENED_LOG_STD for every input (zero
    weights). Why: with the bottleneck from the start, the latent carries the distance and
    never the goal's direction (the decoder's turn agrees with the goal's bearing 49-53% of the
    time on held-out pairs, against 71% for the deterministic model; RESULTS.md), so a
    deterministic model that has learned both is trained on with the KL term instead."""
    head = params["encoder_head"]
    head = head.get("out", head)  # late fusion: the PairHead's last layer
    kernel, bias = head["kernel"].get_value(), head["bias"].get_value()
    if kernel.shape[-1] != latent_dim:
        raise UserError(f"encoder head of width {kernel.shape[-1]}, expected {latent_dim}")
    head["kernel"].set_value(jnp.concatenate([kernel, jnp.zeros_like(kernel)], axis=-1))
    head["bias"].set_value(jnp.concatenate([bias, jnp.full_like(bias, OPENED_LOG_STD)], axis=-1))
    return params


def _late_from_early(params, batch_stats, fresh):
    """An early-fusion model's weights for a late-fusion one: the late encoder's single-frame
    MobileNet starts as a copy of the checkpoint's DECODER MobileNet (the only trained trunk
    that sees one frame), its pair head from `fresh` (the new state's own init: a PairHead,
    which the early model does not have); the decoder is kept. Pure dicts in and out
    (nnx.State.to_pure_dict)."""
    import copy

    params, batch_stats = copy.copy(params), copy.copy(batch_stats)
    # Copies, not the same arrays: a train step donates its state, and one buffer may not be
    # donated twice.
    params["encoder_net"] = jax.tree.map(jnp.copy, params["decoder_net"])
    batch_stats["encoder_net"] = jax.tree.map(jnp.copy, batch_stats["decoder_net"])
    params["encoder_head"] = fresh["encoder_head"]
    return params, batch_stats


def _with_weights_of(state, checkpoint_dir, model_cfg: ModelConfig):
    """state with the params and batch stats of checkpoint_dir, cast to state's dtypes. The
    optimizer state is init_train_state's own: fresh for these params' shapes. A deterministic
    model's bottleneck is opened (_open_bottleneck) when model_cfg has one."""
    from flax import nnx

    model, saved_cfg = ckpt.load_model(checkpoint_dir)
    _, params, batch_stats = nnx.split(model, nnx.Param, nnx.BatchStat)
    to_late = model_cfg.encoder_fusion == "late" and saved_cfg.encoder_fusion == "early"
    if to_late:
        pure, stats = _late_from_early(
            params.to_pure_dict(), batch_stats.to_pure_dict(), state.params.to_pure_dict()
        )
        params, batch_stats = jax.tree.map(jnp.asarray, (state.params, state.batch_stats))
        nnx.replace_by_pure_dict(params, pure)
        nnx.replace_by_pure_dict(batch_stats, stats)
    if model_cfg.bottleneck and not saved_cfg.bottleneck and not to_late:  # (a fresh late head)
        params = _open_bottleneck(params, model_cfg.latent_dim)
    params, batch_stats = jax.tree.map(
        lambda new, old: jnp.asarray(new, old.dtype),
        (params, batch_stats),
        (state.params, state.batch_stats),
    )
    return dataclasses.replace(state, params=params, batch_stats=batch_stats)


def _validate(eval_step, state, val_it, val_state0, n_batches, mesh, beta):
    """Mean eval metrics over the same first n_batches of the val split every time."""
    val_it.set_state(val_state0)
    out = []
    for _ in range(n_batches):
        try:
            local = next(val_it)
        except StopIteration:
            break
        out.append(eval_step(state, ts.global_batch(local, mesh), beta))
    if not out:
        return {}
    out = jax.device_get(out)
    return {f"val_{k}": float(np.mean([m[k] for m in out])) for k in VAL_KEYS}


def train(
    data_dir,
    workdir,
    model_cfg: ModelConfig,
    train_cfg: TrainConfig,
    *,
    iterator_fn: Callable | None = None,
    progress: bool = True,
    log: Callable[[str], None] = print,
    on_step: Callable[[int, dict], None] | None = None,
    init_from=None,
) -> TrainResult:
    """Trains to train_cfg.steps, resuming from workdir's latest checkpoint if there is one.

    iterator_fn(split, seed) -> grain DatasetIterator of per-process numpy batches; defaults to
    recon_jax.data.pipeline over data_dir. Raises UserError on a non-finite loss (nothing is saved
    after the last good checkpoint) or when workdir holds a checkpoint of another model config.
    on_step(step, device_metrics), if given, runs after every step (hooks, tests).
    init_from: a checkpoint whose weights (params and batch-norm statistics) start a run that
    has no checkpoint yet (fine-tuning on new data; the optimizer starts fresh). Its model
    config must equal model_cfg. Ignored when resuming: the workdir's checkpoint wins.
    """
    workdir = Path(workdir).absolute()
    workdir.mkdir(parents=True, exist_ok=True)
    lead = jax.process_index() == 0
    n_dev, n_proc = jax.device_count(), jax.process_count()
    if train_cfg.batch_size % n_dev:
        raise UserError(f"--batch-size {train_cfg.batch_size}: not divisible by {n_dev} devices")
    mesh = ts.data_mesh()
    train_step, eval_step = ts.cached_steps(train_cfg, mesh)
    iterator_fn = iterator_fn or default_iterator_fn(data_dir, model_cfg, train_cfg)
    beta = jnp.float32(train_cfg.beta)

    start = ckpt.latest_step(workdir) or 0
    changed = []
    if start:
        changed = _check_resume_config(workdir, start, model_cfg, train_cfg)
    elif init_from is not None:
        _check_init_config(init_from, model_cfg)  # before anything is written to workdir
    train_it = iterator_fn("train", train_cfg.seed)
    val_it = iterator_fn("val", train_cfg.seed) if train_cfg.val_every > 0 else None
    val_state0 = val_it.get_state() if val_it is not None else None
    # before config.json is rewritten: a refused resume leaves the workdir as it was
    _check_same_data_everywhere((train_it, val_it), n_proc)
    _check_data_order(workdir, start, getattr(train_it, "data_order", None), lead)
    mngr = ckpt.manager(workdir)
    repl = ts.replicated(mesh)
    if start:
        abstract = ts.abstract_train_state(model_cfg, train_cfg)
        try:  # before config.json is rewritten: a damaged checkpoint leaves the workdir as it was
            state = ckpt.restore_train_state(mngr, start, abstract, repl, train_it)
        except BaseException:
            mngr.close()
            raise
    if lead:
        (workdir / "config.json").write_text(
            json.dumps(ckpt.configs_dict(model_cfg, train_cfg), indent=2, sort_keys=True)
        )

    if start:
        log(f"resumed from {mngr.directory}/{start}")
        if not ckpt.has_manifest(Path(str(mngr.directory)) / str(start)):
            log(f"step {start} has no checksum manifest (saved before checksums): not verified")
        if changed:
            log(f"training settings changed since that checkpoint: {', '.join(changed)}")
    else:
        state = ts.init_train_state(model_cfg, train_cfg)
        if init_from is not None:
            state = _with_weights_of(state, init_from, model_cfg)
            log(f"initialised from the weights in {init_from}")
        state = ts.replicate_state(state, mesh)
    metrics_log = _MetricsLog(workdir / "metrics.csv", start, lead)

    pbar = None
    if progress and lead:
        from tqdm.auto import tqdm

        pbar = tqdm(total=train_cfg.steps, initial=start, desc="train", dynamic_ncols=True)

    pending: list = []  # (step, device metrics) since the last flush: no host sync per step
    window_t0 = time.perf_counter()

    def flush(step: int, extra: dict | None = None):
        nonlocal pending, window_t0
        if not pending:
            return
        host = jax.device_get([m for _, m in pending])
        for (s, _), m in zip(pending, host, strict=True):
            if not math.isfinite(float(m["loss"])):
                mngr.wait_until_finished()
                good = mngr.latest_step()
                where = f"step {good} in {mngr.directory}" if good is not None else "none"
                raise UserError(f"non-finite loss at step {s}; last good checkpoint is {where}")
        elapsed = time.perf_counter() - window_t0
        row = {"step": step}
        row.update({k: float(np.mean([m[k] for m in host])) for k in TRAIN_KEYS})
        row["samples_per_s"] = len(host) * train_cfg.batch_size / max(elapsed, 1e-9)
        row.update(extra or {})
        metrics_log.write(row)
        if pbar is not None:
            pbar.set_postfix(
                loss=f"{row['loss']:.3f}",
                kl=f"{row['kl']:.2f}",
                d_mae=f"{row['distance_mae_steps']:.2f}",
                sps=f"{row['samples_per_s']:.0f}",
            )
        pending, window_t0 = [], time.perf_counter()

    step, stopped_by = start, None
    try:
        with _StopFlag() as stop:
            while step < train_cfg.steps:
                local = next(train_it)
                state, metrics = train_step(state, ts.global_batch(local, mesh), beta)
                step += 1
                pending.append((step, metrics))
                if on_step is not None:
                    on_step(step, metrics)
                if pbar is not None:
                    pbar.update(1)
                if n_proc == 1:  # (a signal in the last step: the run ends as done, saved)
                    stopping = stop.set and step < train_cfg.steps
                else:  # jax.distributed's notifier: SIGTERM on some host
                    stopping = mngr.reached_preemption(step)
                do_val = val_it is not None and step % train_cfg.val_every == 0
                do_ckpt = step % train_cfg.checkpoint_every == 0 or step == train_cfg.steps
                if do_val or do_ckpt or stopping or step % train_cfg.log_every == 0:
                    extra = None
                    if do_val:
                        extra = _validate(
                            eval_step, state, val_it, val_state0, train_cfg.val_batches, mesh, beta
                        )
                    flush(step, extra)  # raises on a non-finite loss before anything is saved
                if do_ckpt or stopping:
                    with stop.saving():
                        ckpt.save(mngr, step, state, model_cfg, train_cfg, train_it, force=True)
                    # a signal during this save: stop now, this step's checkpoint is the one
                    stopping = stopping or (n_proc == 1 and stop.set and step < train_cfg.steps)
                if stopping:
                    with stop.saving():
                        mngr.wait_until_finished()
                    # several processes: SIGINT where Ctrl-C came, SIGTERM on the others
                    stopped_by = stop.signum or signal.SIGTERM
                    name = signal.Signals(stopped_by).name
                    log(f"stopped by {name} at step {step}; checkpoint saved, rerun to resume")
                    break
            flush(step)
    finally:
        mngr.wait_until_finished()
        mngr.close()
        if pbar is not None:
            pbar.close()
    return TrainResult(
        state=state,
        step=step,
        preempted=stopped_by is not None,
        workdir=workdir,
        signal=stopped_by,
    )
