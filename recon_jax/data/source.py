"""Random access over RECON-layout files: flat example id -> {obs, goal, action, distance}.

ReconSource reads an example (relabel.py index math, the cache or the JPEGs, negatives, revisits
and virtual goal turns); _RelabelBatch fills a whole batch from order.BatchOrder's ids, the map
the grain pipeline (pipeline.py) runs; _Relabel is its per-example form, the tests' reference.
"""

from __future__ import annotations

import collections
import logging
import threading

import numpy as np

from recon_jax.data import cache, recon_h5, relabel
from recon_jax.errors import UserError

log = logging.getLogger("recon_jax.data")
MAX_SUBSTITUTIONS = 64  # consecutive undecodable examples before giving up
MAX_OPEN_FILES = 64  # LRU of h5py handles: the release has ~11k files, ulimit -n is often 1024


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
        twin_share: float = 0.0,
    ):
        """revisit: (share, min_gap, max_m, m_per_step) of TrainConfig.revisit_*; goal_turn:
        (share, max_deg, fov_deg, deg_per_step) of TrainConfig.goal_turn_*; twin_share:
        TrainConfig.twin_share."""
        self.data_dir = str(data_dir)
        self.paths = [f.path for f in files]
        self.num_steps = np.array([f.num_steps for f in files], np.int64)
        self.commands = [f.commands for f in files]
        segs = [(i, a, b) for i, f in enumerate(files) for a, b in f.segments]
        self.seg_file = np.array([s[0] for s in segs], np.int64)
        self.seg_start = np.array([s[1] for s in segs], np.int64)
        self.seg_len = np.array([s[2] - s[1] for s in segs], np.int64)
        self.seg_frame0 = np.concatenate([[0], np.cumsum(self.seg_len)])  # for negative_goal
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
        self.twin_share = float(twin_share)
        self.twins = (
            relabel.twin_files(self.paths, self.num_steps, self.positions)
            if self.twin_share > 0
            else [()] * len(self.paths)
        )
        # Files on one recording timeline (pieces of a session, light twins): negatives drawn
        # from them must be same_file_min_gap steps away in time (relabel.session_timeline).
        self.timeline, self.timeline_offset = relabel.session_timeline(self.paths, self.num_steps)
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
        return self._relabel.cum[-1]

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

    def _negative(self, draw: int, seg: int, file_id: int, step: int, min_gap: int):
        """negative_goal's (segment, step), redrawn while it lies on the example's timeline less
        than min_gap steps from `step` (the frame after a collision cut is the same place);
        None when the example is a positive or NEGATIVE_TRIES draws all were that near (it
        stays a positive)."""
        for attempt in range(relabel.NEGATIVE_TRIES):
            neg = relabel.negative_goal(
                self.seed, draw, seg, self.seg_len, self.negative_fraction, attempt,
                starts=self.seg_frame0,
            )  # fmt: skip
            if neg is None:
                return None
            nfile = int(self.seg_file[neg[0]])
            if self.timeline[nfile] != self.timeline[file_id]:
                return neg
            there = self.timeline_offset[nfile] + self.seg_start[neg[0]] + neg[1]
            if abs(int(there) - int(self.timeline_offset[file_id] + step)) >= min_gap:
                return neg
        return None

    def _example(self, example_id: int, draw: int):
        seg, t, g = self._relabel(example_id, draw)
        file_id, start = int(self.seg_file[seg]), int(self.seg_start[seg])
        share, gap, min_m = self.same_file
        neg = self._negative(draw, seg, file_id, start + t, gap)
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
            goal_step = back[0]
        elif own is not None:
            goal_step = own
        elif neg is None:
            goal_step = start + g
        else:
            goal_step = None  # o_g from another segment (possibly of the same file)
        twin = None  # the same walk under another light, to read the goal photo from
        if goal_step is not None:
            twin = relabel.pick_twin(self.seed, draw, self.twins[file_id], self.twin_share)
        if goal_step is not None and twin is None:
            frames = self._frames(file_id, (start + t, goal_step))
        else:  # o_g from another file: one read per file
            if twin is not None:
                goal_file, goal_frame = twin, goal_step
            else:
                nseg, ng = neg
                goal_file = int(self.seg_file[nseg])
                goal_frame = int(self.seg_start[nseg]) + ng
            frames = self._frames(file_id, (start + t,))
            if isinstance(frames, list):
                other = self._frames(goal_file, (goal_frame,))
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
        self.one = _Relabel(source, fixed_goals)

    def __call__(self, order: dict) -> dict:
        ids, positions = order["ids"], order["positions"]
        n, (h, w) = len(ids), self.one.source.image_hw
        out = {
            "obs": np.empty((n, h, w, 3), np.uint8),
            "goal": np.empty((n, h, w, 3), np.uint8),
            "action": np.empty((n, 2), np.float32),
            "distance": np.empty((n,), np.float32),
            "negative": np.empty((n,), np.bool_),
        }
        for j, (position, example_id) in enumerate(zip(positions, ids, strict=True)):
            example = self.one(position, example_id)
            for key, arr in out.items():
                arr[j] = example[key]
        return out
