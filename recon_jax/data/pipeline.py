"""Grain input pipeline: RECON-layout files -> (obs, goal, action, distance) batches.

    scan (validate every file, cut trajectories, split sessions)
      -> ReconSource: random access over flat example ids (relabel.py index math)
      -> MapDataset.source(order.BatchOrder)    this host's batches of example ids: one global
                                                permutation per epoch, hosts interleaved
      -> map(_RelabelBatch)                     goals drawn from the stream position; one batch
      -> to_iter_dataset -> mp_prefetch (num_workers > 0)

Batches are numpy dicts: obs, goal uint8 [B, H, W, 3] at the model resolution, action float32
[B, 2] (linear, angular command at t), distance float32 [B] (g - t in steps). The iterator is a
grain DatasetIterator: `grain.checkpoint.CheckpointSave/Restore` (or get_state/set_state) resume
at exactly the next batch. Validation cycles one fixed permutation with fixed goals forever, so
every fresh val iterator yields the same batches.
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

from recon_jax.config import ModelConfig, TrainConfig
from recon_jax.data import cache, order, recon_h5, relabel
from recon_jax.data.source import ReconSource, _RelabelBatch
from recon_jax.data.split import split_sessions
from recon_jax.errors import UserError

log = logging.getLogger("recon_jax.data")


@dataclasses.dataclass
class DatasetSummary:
    """What a scan found. skipped: (file, reason) for each file not used."""

    files_ok: int = 0
    frames: int = 0  # steps in the files read OK (collision steps included)
    trajectories: int = 0  # segments after collision cuts
    sessions: int = 0
    skipped: list[tuple[str, str]] = dataclasses.field(default_factory=list)
    notes: list[str] = dataclasses.field(default_factory=list)
    examples: int = 0  # relabelling start steps t (sum of L - 1)
    train_sessions: int = 0
    val_sessions: int = 0
    train_examples: int = 0
    val_examples: int = 0

    def to_json_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["skipped"] = [{"file": f, "reason": r} for f, r in self.skipped]
        return d

    def format(self) -> str:
        lines = [
            f"files ok {self.files_ok}, skipped {len(self.skipped)}; frames {self.frames}; "
            f"trajectories {self.trajectories}; sessions {self.sessions} "
            f"(train {self.train_sessions}, val {self.val_sessions}); examples {self.examples} "
            f"(train {self.train_examples}, val {self.val_examples})"
        ]
        lines += [f"  note: {n}" for n in self.notes]
        lines += [f"  skipped {f}: {r}" for f, r in self.skipped]
        return "\n".join(lines)


_SCAN_MEMO: dict = {}


def _scan(
    data_dir, *, val_fraction: float, image_hw, check_images
) -> tuple[DatasetSummary, list[recon_h5.FileIndex], set[str]]:
    """Validates all files once per process (memoised on names, sizes and mtimes)."""
    root = Path(data_dir)
    if not root.is_dir():
        raise UserError(f"{data_dir}: no such data directory")
    files = recon_h5.list_files(root)
    if not files:
        raise UserError(f"{data_dir}: no .hdf5/.h5 files found")
    stamp = tuple((str(p), p.stat().st_size, p.stat().st_mtime_ns) for p in files)
    level = recon_h5.check_level(check_images)
    key = (str(root.resolve()), stamp, val_fraction, image_hw, level)
    if key in _SCAN_MEMO:
        return _SCAN_MEMO[key]
    summary, good = DatasetSummary(), []
    for p in files:
        try:
            idx = recon_h5.index_file(p, check_images=False)
            # A valid cache was decoded in full when written: no need to look at the JPEGs.
            if level != "none" and (
                image_hw is None or cache.open_cache(root, p, idx.num_steps, image_hw) is None
            ):
                recon_h5.verify_frames(p, idx.segments, level)
            good.append(idx)
        except recon_h5.BadFileError as e:
            summary.skipped.append((str(p), str(e)))
    if good:  # with none usable, build_source's one-line error names the first bad file instead
        for p, reason in summary.skipped:
            log.warning("%s: skipped: %s", p, reason)
    unnamed = [Path(f.path).name for f in good if not f.session_from_name]
    if unnamed:
        summary.notes.append(
            f"{len(unnamed)} file(s) not named jackal_<YYYY-MM-DD-HH-MM-SS>_<k>_r<NN>.hdf5: "
            f"each is its own session (e.g. {unnamed[0]})"
        )
    # The release's chunks of one drive carry their own timestamps: one drive, one side.
    drives = recon_h5.release_drives([Path(f.path).stem for f in good])
    good = [dataclasses.replace(f, session=drives.get(Path(f.path).stem, f.session)) for f in good]
    train, val = split_sessions([f.session for f in good], val_fraction)
    n_ex = {
        f.path: int(relabel.examples_per_segment([b - a for a, b in f.segments]).sum())
        for f in good
    }
    summary.files_ok = len(good)
    summary.frames = sum(f.num_steps for f in good)
    summary.trajectories = sum(len(f.segments) for f in good)
    summary.sessions = len(train) + len(val)
    summary.train_sessions, summary.val_sessions = len(train), len(val)
    summary.examples = sum(n_ex.values())
    summary.val_examples = sum(n_ex[f.path] for f in good if f.session in set(val))
    summary.train_examples = summary.examples - summary.val_examples
    result = (summary, good, set(val))
    _SCAN_MEMO[key] = result
    return result


def scan_dataset(
    data_dir,
    *,
    val_fraction: float = TrainConfig.val_fraction,
    image_hw: tuple[int, int] | None = None,
    check_images: bool | str = "quick",
) -> DatasetSummary:
    """Reads and validates every file under data_dir; bad files are skipped and listed, not raised.

    check_images: 'quick' (default: JPEG markers and headers, ~20 us a frame), 'full' (decode every
    frame, ~1 ms a 640x480 frame: 10 min for the 610k-frame release on one core) or 'none'.

    image_hw: the model resolution (H, W); files with a valid cache at it skip the JPEG check.
    Raises UserError only when data_dir is missing or holds no HDF5 file at all.
    """
    return _scan(data_dir, val_fraction=val_fraction, image_hw=image_hw, check_images=check_images)[
        0
    ]


def build_source(
    data_dir,
    model_cfg: ModelConfig,
    train_cfg: TrainConfig,
    *,
    split="train",
    seed=0,
    use_cache=True,
    check_images="quick",
) -> tuple[ReconSource, DatasetSummary]:
    """The random-access source of one split and the scan summary."""
    if split not in ("train", "val"):
        raise UserError(f"split {split!r}: expected 'train' or 'val'")
    hw = (model_cfg.image_height, model_cfg.image_width)
    summary, good, val = _scan(
        data_dir, val_fraction=train_cfg.val_fraction, image_hw=hw, check_images=check_images
    )
    if not good:
        first = summary.skipped[0]
        raise UserError(
            f"{data_dir}: no usable files ({len(summary.skipped)} skipped; {first[0]}: {first[1]})"
        )
    files = [f for f in good if (f.session in val) == (split == "val")]
    if not files:
        why = (
            "val_fraction 0 holds none out; set val_every 0 to train without validation"
            if split == "val" and train_cfg.val_fraction == 0
            else "validation needs >= 2"
        )
        raise UserError(f"{data_dir}: no {split} files ({summary.sessions} session(s); {why})")
    source = ReconSource(
        data_dir,
        files,
        hw,
        train_cfg.max_horizon,
        seed,
        use_cache,
        negative_fraction=train_cfg.negative_fraction,
        negative_distance=train_cfg.negative_distance,
        same_file_negatives=train_cfg.same_file_negatives,
        same_file_min_gap=train_cfg.same_file_min_gap,
        same_file_min_m=train_cfg.same_file_min_m,
        revisit=(
            train_cfg.revisit_positives,
            train_cfg.revisit_min_gap,
            train_cfg.revisit_max_m,
            train_cfg.revisit_m_per_step,
        ),
        goal_turn=(
            train_cfg.goal_turn_share,
            train_cfg.goal_turn_max_deg,
            train_cfg.goal_turn_fov_deg,
            train_cfg.goal_turn_deg_per_step,
        ),
        twin_share=train_cfg.twin_share,
    )
    if split == "train" and source.twin_share > 0 and not any(source.twins):
        raise UserError(
            f"{data_dir}: --twin-share {source.twin_share}: no file has a light twin (the same"
            " file name, length and poses in another folder: `recon collect --lighting L` with"
            " the same --seed, one folder per light)"
        )
    return source, summary


def build_iterator(
    data_dir,
    model_cfg: ModelConfig,
    train_cfg: TrainConfig,
    *,
    split: str = "train",
    seed: int = 0,
    process_index: int = 0,
    process_count: int = 1,
    num_workers: int = 0,
    use_cache: bool = True,
    read_threads: int = 2,
    check_images: str = "quick",
):
    """grain DatasetIterator of batches of B = batch_size // process_count (see module doc)."""
    import grain

    if process_count < 1 or not 0 <= process_index < process_count:
        raise UserError(f"process_index {process_index} / process_count {process_count}: invalid")
    if train_cfg.batch_size % process_count:
        raise UserError(
            f"batch_size {train_cfg.batch_size} is not divisible by {process_count} processes"
        )
    batch = train_cfg.batch_size // process_count
    source, _ = build_source(
        data_dir,
        model_cfg,
        train_cfg,
        split=split,
        seed=seed,
        use_cache=use_cache,
        check_images=check_images,
    )
    batches = order.BatchOrder(len(source), seed, batch, process_index, process_count,
                               reshuffle=split == "train")  # fmt: skip
    ds = grain.MapDataset.source(batches).map(_RelabelBatch(source, fixed_goals=split != "train"))
    it_ds = ds.to_iter_dataset(
        grain.ReadOptions(num_threads=read_threads, prefetch_buffer_size=max(2, read_threads))
    )
    if num_workers > 0:
        _absl_flags_parsed()
        it_ds = it_ds.mp_prefetch(
            grain.MultiprocessingOptions(num_workers=num_workers, per_worker_buffer_size=2),
            worker_init_fn=_workers_ignore_sigint,
        )
    it = iter(it_ds)
    # What the iterator's saved position (a count of batches) means: a resumed run with other
    # values would read another order from there (train.py checks it against the workdir's).
    it.data_order = {"split": split, "examples": len(source), "global_batch": train_cfg.batch_size,
                     "seed": int(seed)}  # fmt: skip
    it.data_fingerprint = files_fingerprint(data_dir, source.paths, source.num_steps)
    return it


def files_fingerprint(data_dir, paths, num_steps) -> int:
    """int64 digest of (path relative to data_dir, steps) of a split's files: the same on two
    hosts whose copies of the data agree, wherever each one mounts it (train.py compares)."""
    import hashlib

    root = Path(data_dir)
    text = "\n".join(
        f"{Path(p).relative_to(root)}:{int(n)}" for p, n in zip(paths, num_steps, strict=True)
    )
    return int.from_bytes(hashlib.sha256(text.encode()).digest()[:8], "big", signed=True)


def _workers_ignore_sigint(worker_index: int, worker_count: int) -> None:
    """Ctrl-C in a terminal reaches the whole process group: each grain worker raised
    KeyboardInterrupt and printed its traceback while the trainer was saving its checkpoint.
    The trainer alone handles SIGINT (train.py: save at the next step, then stop) and grain
    stops its workers when the iterator goes."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _absl_flags_parsed():
    """grain workers read an absl flag; under jax 0.10 that raises unless flags are parsed."""
    from absl import flags

    if not flags.FLAGS.is_parsed():
        flags.FLAGS.mark_as_parsed()
