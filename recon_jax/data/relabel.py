"""Hindsight relabelling of trajectories into (o_t, o_g, a_t, d) examples: pure index math.

An example is a step t of a trajectory (segment) of length L with at least one later frame:
t in [0, L - 2], so a segment contributes L - 1 examples. Its goal g is drawn uniformly from
t + 1 .. t + min(H, L - 1 - t) (H = TrainConfig.max_horizon), d = g - t in steps and a_t is the
command executed at t. Draws are a hash of (seed, draw index), so an example's goal is a pure
function of its index: deterministic, order-free, identical in every worker process.

Negative mining (TrainConfig.negative_fraction): hash(seed, draw) decides whether an example's
goal is replaced by a frame of another segment, drawn by a second hash (negative_goal).

Same-file negatives (TrainConfig.same_file_negatives): that share of the negatives takes its goal
from the example's own file instead (same world, same session), at least `min_gap` steps away in
time and, where the file has odometry, at least `min_m` metres away (same_file_negative).

Example ids are flat: segment s owns ids cum[s] .. cum[s + 1] - 1, with cum the running sum of
examples per segment (cum[0] = 0).
"""

from __future__ import annotations

import bisect
from pathlib import Path

import numpy as np

from recon_jax.data import recon_h5

_M64 = 0xFFFFFFFFFFFFFFFF
_MASK64 = np.uint64(_M64)


def examples_per_segment(lengths) -> np.ndarray:
    """int64 [S]: examples of each segment, max(L - 1, 0)."""
    return np.maximum(np.asarray(lengths, np.int64) - 1, 0)


def example_offsets(lengths) -> np.ndarray:
    """int64 [S + 1]: cum, the first flat example id of each segment (cum[-1] = total)."""
    return np.concatenate([[0], np.cumsum(examples_per_segment(lengths))]).astype(np.int64)


def locate(example_ids, cum: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Flat ids [N] -> (segment [N], t within segment [N]); ids must lie in [0, cum[-1])."""
    ids = np.asarray(example_ids, np.int64)
    if np.any(ids < 0) or np.any(ids >= cum[-1]):
        raise IndexError(f"example id out of range [0, {cum[-1]})")
    seg = np.searchsorted(cum, ids, side="right") - 1
    return seg, ids - cum[seg]


def goal_count(length, t, max_horizon: int) -> np.ndarray:
    """Number of admissible goals for step t of a segment of `length`: min(H, L - 1 - t)."""
    return np.minimum(np.int64(max_horizon), np.asarray(length, np.int64) - 1 - np.asarray(t))


def splitmix64(x) -> np.ndarray:
    """The splitmix64 finaliser on uint64 arrays: a cheap, well-mixed integer hash."""
    z = np.asarray(x, np.uint64)
    with np.errstate(over="ignore"):
        z = (z + np.uint64(0x9E3779B97F4A7C15)) & _MASK64
        z = ((z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)) & _MASK64
        z = ((z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)) & _MASK64
        return z ^ (z >> np.uint64(31))


def goal_offset(seed: int, draw, count) -> np.ndarray:
    """Uniform offset in 1..count (per element) from hash(seed, draw); count >= 1.

    The modulo bias is count / 2**64: negligible for horizons of tens of steps.
    """
    count = np.asarray(count, np.int64)
    if np.any(count < 1):
        raise ValueError("goal_offset needs count >= 1")
    key = splitmix64(np.uint64(seed & 0xFFFFFFFFFFFFFFFF)) ^ np.asarray(draw, np.uint64)
    h = splitmix64(key)
    return (h % count.astype(np.uint64)).astype(np.int64) + 1


def relabel(example_ids, draws, lengths, max_horizon: int, seed: int):
    """Flat example ids [N] -> (segment [N], t [N], g [N]) with 1 <= g - t <= max_horizon.

    draws [N]: the per-example random stream position (the example id itself for a fixed goal,
    or the position in the shuffled, repeated stream so each epoch sees new goals).
    """
    lengths = np.asarray(lengths, np.int64)
    cum = example_offsets(lengths)
    seg, t = locate(example_ids, cum)
    g = t + goal_offset(seed, draws, goal_count(lengths[seg], t, max_horizon))
    return seg, t, g


def _mix64(z: int) -> int:
    """splitmix64 on one Python int (equal to splitmix64 on uint64, tested)."""
    z = (z + 0x9E3779B97F4A7C15) & _M64
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _M64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _M64
    return z ^ (z >> 31)


class ScalarRelabeler:
    """`relabel` for one example at a time in plain Python ints: the input pipeline's hot path.

    Same (segment, t, g) as relabel([example_id], [draw], lengths, max_horizon, seed), bit for
    bit (tested); 130 -> 6 us per call under cProfile, because numpy's overhead on 1-element
    arrays (and relabel's cumsum over all segments) dominated a cached pipeline's time per
    sample (BENCHMARKS.md, input pipeline).
    """

    def __init__(self, lengths, max_horizon: int, seed: int):
        self.lengths = [int(v) for v in np.asarray(lengths, np.int64)]
        self.cum = [int(v) for v in example_offsets(self.lengths)]
        self.max_horizon = int(max_horizon)
        self.key = _mix64(seed & _M64)

    def __call__(self, example_id: int, draw: int) -> tuple[int, int, int]:
        if not 0 <= example_id < self.cum[-1]:
            raise IndexError(f"example id out of range [0, {self.cum[-1]})")
        seg = bisect.bisect_right(self.cum, example_id) - 1
        t = example_id - self.cum[seg]
        count = min(self.max_horizon, self.lengths[seg] - 1 - t)
        if count < 1:
            raise ValueError("goal_offset needs count >= 1")
        g = t + _mix64(self.key ^ (draw & _M64)) % count + 1
        return seg, t, g


_NEG_SALT = 0x5EED_0F_4E6A  # separates the negative-mining streams from the goal stream


def negative_goal(
    seed: int, draw: int, seg: int, seg_len, fraction: float, attempt: int = 0, starts=None
):
    """(segment, step) of a goal frame from a segment other than `seg`, or None (a positive).

    A pure function of (seed, draw), like the positive goal: with probability `fraction` the
    example is a negative; its goal is a uniformly drawn frame of the other segments (a frame
    index over all frames, skipping seg's own). seg_len: int64 [S] segment lengths. attempt:
    another draw of the frame for the same example (the decision stays the same), for callers
    that reject a frame too near in time (ReconSource, session_timeline). starts: int64 [S + 1]
    the segments' first frame indices (0, then the running sum of seg_len); callers drawing many
    examples pass it once instead of its being summed on every call.
    """
    if fraction <= 0.0:
        return None
    h = splitmix64(splitmix64(np.uint64((seed ^ _NEG_SALT) & 0xFFFFFFFFFFFFFFFF)) ^ np.uint64(draw))
    if float(h >> np.uint64(11)) / float(1 << 53) >= fraction:
        return None
    seg_len = np.asarray(seg_len, np.int64)
    if starts is None:
        starts = np.concatenate([[0], np.cumsum(seg_len)])
    others = int(starts[-1] - seg_len[seg])
    if others <= 0:
        return None
    k = int(splitmix64(h ^ np.uint64(attempt)) % np.uint64(others))
    if k >= starts[seg]:  # skip the example's own segment
        k += int(seg_len[seg])
    nseg = int(np.searchsorted(starts, k, side="right") - 1)
    return nseg, k - int(starts[nseg])


NEGATIVE_TRIES = 8


def session_timeline(paths, num_steps) -> tuple[np.ndarray, np.ndarray]:
    """(timeline int64 [F], offset int64 [F]): files on one timeline and each file's first step on
    it, so that frames (i, a) and (j, b) with timeline[i] == timeline[j] are
    |offset[i] + a - offset[j] - b| steps apart at most as far as the names tell.

    The release cuts a drive into one-minute chunks jackal_<stamp>_<k>_rNN, each stamped with its
    own start (recon_h5.release_drives joins them), and a chunk into pieces NN, in order: chunk k
    piece NN starts where the pieces before it end (taken as back to back, the nearest they can
    be, so a gap computed from it is never too large). Files of one name in several folders
    (light twins) share a timeline at the same offsets: the same walk. Any other name is a
    timeline of its own.
    Negatives drawn from another segment of the same timeline must be far from the example in
    time: consecutive segments of one file, split at a collision, or the end of piece r00 and
    the start of r01 are a few steps apart (the same place), not negative_distance.
    """
    drives = recon_h5.release_drives([Path(p).stem for p in paths])
    keys = []
    for path in paths:
        stem = Path(path).stem
        m = recon_h5.SESSION_RE.match(stem)
        if stem in drives:  # a release drive: its chunks k in order, each cut into pieces rNN
            keys.append(((drives[stem], ""), (int(m.group(2)), int(m.group(3)))))
        elif m:  # chunks of one stamp (the simulator's) restart elsewhere: timelines of their own
            keys.append(((m.group(1), m.group(2)), (0, int(m.group(3)))))
        else:
            keys.append((("", stem), (0, 0)))
    steps_of: dict = {}  # (session key, piece) -> steps (twins hold as many steps)
    for (key, piece), n in zip(keys, num_steps, strict=True):
        steps_of.setdefault((key, piece), int(n))
    start: dict = {}
    for key in sorted({k for k, _ in keys}):
        at = 0
        for piece in sorted(p for k, p in steps_of if k == key):
            start[(key, piece)] = at
            at += steps_of[(key, piece)]
    ids = {key: i for i, key in enumerate(sorted({k for k, _ in keys}))}
    timeline = np.array([ids[k] for k, _ in keys], np.int64)
    offset = np.array([start[kp] for kp in keys], np.int64)
    return timeline, offset


_SAME_FILE_SALT = 0x5A3E_F11E
SAME_FILE_TRIES = 8


def is_same_file_negative(seed: int, draw: int, share: float) -> bool:
    """Whether a negative example draws its goal from its own file (a pure function)."""
    if share <= 0.0:
        return False
    h = splitmix64(np.uint64((seed ^ _SAME_FILE_SALT) & 0xFFFFFFFFFFFFFFFF) ^ np.uint64(draw))
    return float(h >> np.uint64(11)) / float(1 << 53) < share


def _far_apart(positions, g: int, t: int, min_m: float) -> bool:
    """Whether steps g and t are known to lie >= min_m apart. A non-finite position (no
    odometry at that frame, rosbag.py stores NaN) proves nothing about the distance, so the
    pair counts as near (with `< min_m` as the test a NaN distance passed as far)."""
    pair = positions[[g, t]]
    return bool(np.all(np.isfinite(pair))) and float(np.hypot(*(pair[0] - pair[1]))) >= min_m


def same_file_negative(seed: int, draw: int, t: int, frames, positions, min_gap: int, min_m: float):
    """A goal step of the example's own file far from step t, or None when none is found.

    frames: int64 [F] the file's usable steps (those inside its segments); positions: float
    [T, 2] or None. A candidate is drawn by hash up to SAME_FILE_TRIES times and kept when
    |step - t| >= min_gap and (with positions) its distance to step t is >= min_m: the same
    world seen from somewhere else, the pair that graph edges between nodes are made of. A
    NaN position at either step refuses the candidate (the distance is unknown) unless
    min_m <= 0 turns the distance test off.
    """
    frames = np.asarray(frames, np.int64)
    h = splitmix64(np.uint64((seed ^ _SAME_FILE_SALT ^ 0xF00D) & 0xFFFFFFFFFFFFFFFF))
    h = splitmix64(h ^ np.uint64(draw))
    for _ in range(SAME_FILE_TRIES):
        h = splitmix64(h)
        g = int(frames[int(h % np.uint64(len(frames)))])
        if abs(g - t) < min_gap:
            continue
        if positions is not None and min_m > 0 and not _far_apart(positions, g, t, min_m):
            continue
        return g
    return None


_REVISIT_SALT = 0x5EE_A6A1


def revisit_goal(
    seed: int, draw: int, t: int, frames, positions, share: float, min_gap: int, max_m: float
):
    """(goal step, metres) of a revisit positive for step t, or None (a pure function).

    With probability `share` (hash of seed, draw) the goal is drawn uniformly from the file's
    usable steps g with |g - t| >= min_gap whose position is within max_m of step t's: the
    robot at the same place at another time, often facing elsewhere (a turn in place, or a
    path crossed again). None without positions or when no such step exists."""
    if share <= 0.0 or positions is None:
        return None
    h = splitmix64(np.uint64((seed ^ _REVISIT_SALT) & 0xFFFFFFFFFFFFFFFF) ^ np.uint64(draw))
    if float(h >> np.uint64(11)) / float(1 << 53) >= share:
        return None
    frames = np.asarray(frames, np.int64)
    metres = np.hypot(*(positions[frames] - positions[t]).T)
    ok = (np.abs(frames - t) >= min_gap) & (metres <= max_m)
    if not ok.any():
        return None
    k = int(splitmix64(h) % np.uint64(int(ok.sum())))
    g = int(frames[ok][k])
    return g, float(metres[ok][k])


_TURN_SALT = 0x7A2E_60A1


def goal_turn_deg(seed: int, draw: int, share: float, max_deg: float) -> float | None:
    """A virtual turn of the goal photo in degrees, uniform in [-max_deg, max_deg], for this
    share of the examples (a pure function of seed and draw), else None."""
    if share <= 0.0 or max_deg <= 0.0:
        return None
    h = _mix64(_mix64((seed ^ _TURN_SALT) & _M64) ^ (draw & _M64))
    if (h >> 11) / float(1 << 53) >= share:
        return None
    u = (_mix64(h) >> 11) / float(1 << 53)
    return (2.0 * u - 1.0) * max_deg


_TWIN_SALT = 0x7E1_A5E5


def use_twin(seed: int, draw: int, share: float) -> bool:
    """Whether this example reads its goal frame from a light twin of its file (a pure function
    of seed and draw; TrainConfig.twin_share)."""
    if share <= 0.0:
        return False
    h = _mix64(_mix64((seed ^ _TWIN_SALT) & _M64) ^ (draw & _M64))
    return (h >> 11) / float(1 << 53) < share


_TWIN_PICK_SALT = 0x7E1_91C4


def pick_twin(seed: int, draw: int, twins: tuple[int, ...], share: float) -> int | None:
    """The light twin (a file id from twin_files) this example reads its goal frame from, or None
    for its own file: use_twin decides whether, a second stream of (seed, draw) which one."""
    if not twins or not use_twin(seed, draw, share):
        return None
    h = _mix64(_mix64((seed ^ _TWIN_PICK_SALT) & _M64) ^ (draw & _M64))
    return twins[int(h % len(twins))]


def twin_files(paths, num_steps, positions) -> list[tuple[int, ...]]:
    """For each file, the other files holding the same walk: the same file name in another
    folder, as many steps, and (where both have odometry) the same positions to 1 mm. `recon
    collect --lighting L` with one seed writes the same walk under each light, so a folder per
    light makes every file's twins its other lights."""
    by_name: dict[str, list[int]] = {}
    for i, path in enumerate(paths):
        by_name.setdefault(Path(path).name, []).append(i)
    out = []
    for i, path in enumerate(paths):
        same = []
        for j in by_name[Path(path).name]:
            if j == i or num_steps[j] != num_steps[i]:
                continue
            a, b = positions[i], positions[j]
            if a is not None and b is not None and not np.allclose(a, b, atol=1e-3):
                continue
            same.append(j)
        out.append(tuple(same))
    return out


def shift_image(image: np.ndarray, k: int) -> np.ndarray:
    """image [H, W, C] shifted k pixels to the right (left for k < 0), the edge column repeated
    into the gap: what turning a fisheye camera in place does to the horizon, to first order."""
    w = image.shape[1]
    k = max(-w + 1, min(w - 1, int(k)))
    if k == 0:
        return image
    padded = np.pad(image, ((0, 0), (max(k, 0), max(-k, 0)), (0, 0)), mode="edge")
    return padded[:, :w] if k > 0 else padded[:, -w:]
