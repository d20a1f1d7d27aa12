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

import collections
import dataclasses
import logging
import threading
from pathlib import Path

import numpy as np

from recon_jax.config import ModelConfig, TrainConfig
from recon_jax.data import cache, order, recon_h5, relabel
from recon_jax.data.split import split_sessions
from recon_jax.errors import UserError

log = logging.getLogger("recon_jax.data")
MAX_SUBSTITUTIONS = 64  # consecutive undecodable examples before giving up
MAX_OPEN_FILES = 64  # LRU of h5py handles: the release has ~11k files, ulimit -n is often 1024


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


class ReconSource:
    """Grain random-access source: flat example id -> {obs, goal, action, distance}.

    Picklable for grain's spawn workers: h5py handles and cache memmaps are opened lazily per
    process and dropped by __getstate__ (ecosystem.md 1). The lock covers only the h5py read of the
    raw JPEG bytes (h5py serialises anyway); decoding happens outside it so reader threads overlap.
    """

    def __init__(
        self,
        data_dir,
        files,
        image_hw,
        max_horizon: int,
        seed: int,
        use_cache=True,
        negative_fraction: float = 0.0,
        negative_distance: float = 40.0,
        same_file_negatives: float = 0.0,
        same_file_min_gap: int = 40,
        same_file_min_m: float = 4.0,
        revisit=(0.0, 3, 1.0, 0.375),
        goal_turn=(0.0, 60.0, 170.0, 28.6),
    ):
        """revisit: (share, min_gap, max_m, m_per_step) of TrainConfig.revisit_*; goal_turn:
        (share, max_deg, fov_deg, deg_per_step) of TrainConfig.goal_turn_*."""
        self.data_dir = str(data_dir)
        self.paths = [f.path for f in files]
        self.num_steps = np.array([f.num_steps for f in files], np.int64)
        self.commands = [f.commands for f in files]
        segs = [(i, a, b) for i, f in enumerate(files) for a, b in f.segments]
        self.seg_file = np.array([s[0] for s in segs], np.int64)
        self.seg_start = np.array([s[1] for s in segs], np.int64)
        self.seg_len = np.array([s[2] - s[1] for s in segs], np.int64)
        self.cum = relabel.example_offsets(self.seg_len)
        self.image_hw = tuple(image_hw)
        self.max_horizon = int(max_horizon)
        self.seed = int(seed)
        self.use_cache = use_cache
        self.negative_fraction = float(negative_fraction)
        self.negative_distance = float(negative_distance)
        self.same_file = (
            float(same_file_negatives),
            int(same_file_min_gap),
            float(same_file_min_m),
        )
        self.positions = [f.positions for f in files]
        self.revisit = (float(revisit[0]), int(revisit[1]), float(revisit[2]), float(revisit[3]))
        self.goal_turn = tuple(float(v) for v in goal_turn)
        # Each file's usable steps (inside its segments), for same-file negatives.
        self.file_frames = [
            np.concatenate([np.arange(a, b) for a, b in f.segments]).astype(np.int64) for f in files
        ]
        if not 0.0 <= self.negative_fraction < 1.0:
            raise UserError(f"negative_fraction {negative_fraction}: must be in [0, 1)")
        if self.negative_fraction > 0 and len(self.seg_len) < 2:
            raise UserError(f"{data_dir}: negative mining needs >= 2 trajectory segments")
        self._relabel = relabel.ScalarRelabeler(self.seg_len, self.max_horizon, self.seed)
        self._init_runtime()

    def _init_runtime(self):
        self._lock = threading.Lock()
        self._handles: collections.OrderedDict = collections.OrderedDict()
        self._caches: dict[int, np.ndarray | None] = {}
        self._bad_files: set[int] = set()

    def __getstate__(self):
        d = dict(self.__dict__)
        for k in ("_lock", "_handles", "_caches", "_bad_files"):
            d.pop(k)
        return d

    def __setstate__(self, d):
        self.__dict__.update(d)
        self._init_runtime()

    def __repr__(self):
        return (
            f"ReconSource({self.data_dir!r}, files={len(self.paths)}, examples={len(self)}, "
            f"hw={self.image_hw}, H={self.max_horizon}, seed={self.seed})"
        )

    def __len__(self) -> int:
        return int(self.cum[-1])

    def __getitem__(self, index: int) -> dict:
        return self.example(int(index), int(index))

    def _frames(self, file_id: int, steps: tuple[int, int]) -> list[np.ndarray] | tuple:
        """Decoded frames, or (file_id, steps, reason) when one does not decode."""
        if file_id not in self._caches:
            arr = None
            if self.use_cache:
                arr = cache.open_cache(
                    self.data_dir, self.paths[file_id], int(self.num_steps[file_id]), self.image_hw
                )
            # A plain ndarray view of the memmap: np.memmap's per-index subclass hooks cost
            # more than copying a 160x120 frame.
            self._caches[file_id] = None if arr is None else arr.view(np.ndarray)
        arr = self._caches[file_id]
        if arr is not None:  # read-only views: batching copies them once, into the batch
            return [arr[s] for s in steps]
        import h5py

        with self._lock:
            f = self._handles.pop(file_id, None)
            if f is None:
                f = h5py.File(self.paths[file_id], "r", locking=False)
            self._handles[file_id] = f  # most recently used last
            while len(self._handles) > MAX_OPEN_FILES:
                self._handles.popitem(last=False)[1].close()
            raw = [f[recon_h5.IMAGE_KEY][s] for s in steps]
        try:
            return [recon_h5.decode_frame(r, self.image_hw) for r in raw]
        except recon_h5.BadFileError as e:
            return (file_id, steps, str(e))  # the caller substitutes another example

    def example(self, example_id: int, draw: int) -> dict:
        """Example `example_id` with its goal drawn by hash(seed, draw).

        A frame that passed the scan's quick check but fails to decode (corrupt entropy data) is
        never used: it is logged once per file and the example is replaced, deterministically, by
        the next example id, so the run neither crashes nor changes batch shapes.
        """
        n = len(self)
        for attempt in range(MAX_SUBSTITUTIONS):
            out = self._example(int((example_id + attempt) % n), draw)
            if isinstance(out, dict):
                return out
            file_id, steps, reason = out
            if file_id not in self._bad_files:
                self._bad_files.add(file_id)
                log.warning(
                    "%s: frames %s skipped at run time: %s", self.paths[file_id], steps, reason
                )
        raise UserError(f"{self.data_dir}: {MAX_SUBSTITUTIONS} undecodable examples in a row")

    def _example(self, example_id: int, draw: int):
        seg, t, g = self._relabel(example_id, draw)
        file_id, start = int(self.seg_file[seg]), int(self.seg_start[seg])
        neg = relabel.negative_goal(self.seed, draw, seg, self.seg_len, self.negative_fraction)
        share, gap, min_m = self.same_file
        own = None  # a same-file goal step; None keeps the other-file negative (or a positive)
        if neg is not None and relabel.is_same_file_negative(self.seed, draw, share):
            own = relabel.same_file_negative(
                self.seed, draw, start + t, self.file_frames[file_id],
                self.positions[file_id], gap, min_m,
            )  # fmt: skip
        r_share, r_gap, r_max_m, r_m_per_step = self.revisit
        back = None  # a revisit positive: (goal step, metres), TrainConfig.revisit_*
        if neg is None:
            back = relabel.revisit_goal(
                self.seed, draw, start + t, self.file_frames[file_id], self.positions[file_id],
                r_share, r_gap, r_max_m,
            )  # fmt: skip
        if back is not None:
            frames = self._frames(file_id, (start + t, back[0]))
        elif own is not None:
            frames = self._frames(file_id, (start + t, own))
        elif neg is None:
            frames = self._frames(file_id, (start + t, start + g))
        else:  # o_g from another segment (possibly of the same file): one read per file
            nseg, ng = neg
            nfile, nstart = int(self.seg_file[nseg]), int(self.seg_start[nseg])
            frames = self._frames(file_id, (start + t,))
            if isinstance(frames, list):
                other = self._frames(nfile, (nstart + ng,))
                frames = other if isinstance(other, tuple) else frames + other
        if isinstance(frames, tuple):
            return frames
        obs, goal = frames
        if back is not None:  # the drive there: no recorded action leads to it
            distance, no_action = back[1] / r_m_per_step, True
        elif neg is None:
            distance, no_action = g - t, False
        else:
            distance, no_action = self.negative_distance, True
        turn = None if neg is not None else relabel.goal_turn_deg(
            self.seed, draw, self.goal_turn[0], self.goal_turn[1]
        )  # fmt: skip
        if turn is not None:  # the goal photo as if turned by `turn` degrees: the turn's time
            _, _, fov_deg, deg_per_step = self.goal_turn
            goal = relabel.shift_image(goal, round(turn * self.image_hw[1] / fov_deg))
            distance, no_action = distance + abs(turn) / deg_per_step, True
        return {
            "obs": obs,
            "goal": goal,
            "action": self.commands[file_id][start + t].astype(np.float32),
            "distance": np.float32(distance),
            # "negative" = no action target (losses.target_weights): negatives and revisits
            "negative": np.bool_(no_action),
        }


class _Relabel:
    """(stream position, example id) -> one example: the per-example form of _RelabelBatch, which
    the tests hold the batches to."""

    def __init__(self, source: ReconSource, fixed_goals: bool):
        self.source, self.fixed_goals = source, fixed_goals

    def __call__(self, index: int, example_id: int) -> dict:
        draw = example_id if self.fixed_goals else index
        return self.source.example(int(example_id), int(draw))


class _RelabelBatch:
    """grain map fn: {"ids", "positions"} of one host batch (order.BatchOrder) -> the batch.

    Goals are drawn from the stream position (train: new goals each epoch) or from the example id
    (validation: fixed goals). Frames are copied once, straight into the batch arrays: grain's
    per-element map and np.stack over dicts cost more than the examples themselves.
    """

    def __init__(self, source: ReconSource, fixed_goals: bool):
        self.source, self.fixed_goals = source, fixed_goals

    def __call__(self, order: dict) -> dict:
        ids = [int(i) for i in order["ids"]]
        draws = ids if self.fixed_goals else [int(p) for p in order["positions"]]
        n, (h, w) = len(ids), self.source.image_hw
        out = {
            "obs": np.empty((n, h, w, 3), np.uint8),
            "goal": np.empty((n, h, w, 3), np.uint8),
            "action": np.empty((n, 2), np.float32),
            "distance": np.empty((n,), np.float32),
            "negative": np.empty((n,), np.bool_),
        }
        for j, (example_id, draw) in enumerate(zip(ids, draws, strict=True)):
            example = self.source.example(example_id, draw)
            for key, arr in out.items():
                arr[j] = example[key]
        return out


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
        raise UserError(
            f"{data_dir}: no {split} files ({summary.sessions} session(s); validation needs >= 2)"
        )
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
            grain.MultiprocessingOptions(num_workers=num_workers, per_worker_buffer_size=2)
        )
    return iter(it_ds)


def _absl_flags_parsed():
    """grain workers read an absl flag; under jax 0.10 that raises unless flags are parsed."""
    from absl import flags

    if not flags.FLAGS.is_parsed():
        flags.FLAGS.mark_as_parsed()
