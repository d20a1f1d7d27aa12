"""Reader for the RECON release layout: one HDF5 file per trajectory piece.

Keys (reference/recon-family.md 1.2): `images/rgb_left` (T,) JPEG byte strings,
`commands/{linear,angular}_velocity` (T,), `collision/any` (T,) bool, plus odometry
(`jackal/position` (T, 3), `jackal/yaw`, `jackal/{linear,angular}_velocity`) which training does not
need but which must have the same T when present.

Collision cuts. A trajectory is a maximal run of steps with `collision/any == False`:
- the collision steps themselves (any == True) are never used, neither as observation nor as goal:
  the frame shows the obstacle at contact and the command is the scripted reaction;
- the steps right after a collision run whose commanded linear velocity is negative are dropped too:
  that is the back-up manoeuvre, which the release does not always label as collision, and its
  commands are a reset, not navigation behaviour; the trajectory restarts at the first forward step;
- pieces shorter than 2 steps are dropped (no (t, g) pair with g > t exists).

Sessions: `jackal_<YYYY-MM-DD-HH-MM-SS>_<k>_r<NN>.hdf5` -> the timestamp; any other name -> the file
stem (with a note), so a user's own files each form a session of their own. The release's names
come from `rosbag record --split --duration 60`: chunk k of a drive is stamped with its own start,
k minutes after the drive's (2019-12-19-15-34-51_15, 15-35-51_16, 15-36-51_17 in the public
trajectory lists), so one drive's chunks carry as many timestamps; `release_drives` joins them.
"""

from __future__ import annotations

import dataclasses
import io
import re
from pathlib import Path

import numpy as np

IMAGE_KEY = "images/rgb_left"
LINEAR_KEY = "commands/linear_velocity"
ANGULAR_KEY = "commands/angular_velocity"
POSITION_KEY = "jackal/position"
COLLISION_KEY = "collision/any"
REQUIRED_KEYS = (IMAGE_KEY, LINEAR_KEY, ANGULAR_KEY, COLLISION_KEY)
# Checked for length when present; absent is fine (training does not read them).
OPTIONAL_KEYS = (
    "jackal/position",
    "jackal/yaw",
    "jackal/linear_velocity",
    "jackal/angular_velocity",
    "collision/physical",
    "collision/close",
)
SUFFIXES = (".hdf5", ".h5")
SESSION_RE = re.compile(r"^jackal_(\d{4}-\d{2}-\d{2}-\d{2}-\d{2}-\d{2})_(\d+)_r(\d+)$")


class BadFileError(Exception):
    """A data file that cannot be used; the message is the one-line reason (no file name)."""


@dataclasses.dataclass(frozen=True)
class FileIndex:
    """What the pipeline needs to know about one good file, without its pixels.

    segments: (start, end) half-open step ranges of the trajectories after collision cuts.
    session_from_name: False when the name did not match the release pattern.
    commands: float32 [T, 2] (linear, angular) commanded velocities, kept in memory (8 bytes a
      step) so the hot path never does tiny h5py reads.
    positions: float32 [T, 2] odometry (x, y) from jackal/position when the file has it, else
      None: lets same-file negatives skip frames that are near in space (pipeline).
    """

    path: str
    session: str
    num_steps: int
    segments: tuple[tuple[int, int], ...]
    session_from_name: bool = True
    commands: np.ndarray | None = dataclasses.field(default=None, compare=False, repr=False)
    positions: np.ndarray | None = dataclasses.field(default=None, compare=False, repr=False)


def session_of(path: str | Path) -> tuple[str, bool]:
    """Recording session of a file: (timestamp, True) for release names, else (stem, False)."""
    stem = Path(path).stem
    m = SESSION_RE.match(stem)
    return (m.group(1), True) if m else (stem, False)


CHUNK_S = 60  # rosbag --split --duration of the release's recordings
DRIVE_TOLERANCE_S = 2  # chunk stamps are whole seconds and a split can land a second late


def release_drives(stems) -> dict[str, str]:
    """{stem: drive} for the release-style names among stems: those whose timestamp carries one
    chunk index k (each chunk stamped with its own start). The drive is the stamp less k
    minutes, chunks whose drive starts agree within DRIVE_TOLERANCE_S joined, named by the
    earliest such start. A timestamp shared by several k (the simulator's collections, one
    stamp per world with chunks 0, 1, ...) is a drive of its own and is left out, as are names
    of other forms: for them the timestamp (or the stem) stays the session."""
    import datetime as dt

    parsed = {}
    for stem in stems:
        m = SESSION_RE.match(stem)
        if m:
            parsed[stem] = (m.group(1), int(m.group(2)))
    ks: dict[str, set] = {}
    for stamp, k in parsed.values():
        ks.setdefault(stamp, set()).add(k)
    starts = {}
    for stamp, chunk_ids in ks.items():
        if len(chunk_ids) == 1:
            t = dt.datetime.strptime(stamp, "%Y-%m-%d-%H-%M-%S")
            starts[stamp] = t - dt.timedelta(seconds=CHUNK_S * next(iter(chunk_ids)))
    drive, first, last = {}, None, None
    for stamp in sorted(starts, key=lambda st: (starts[st], st)):
        if last is None or (starts[stamp] - last).total_seconds() > DRIVE_TOLERANCE_S:
            first = starts[stamp].strftime("%Y-%m-%d-%H-%M-%S")
        drive[stamp], last = first, starts[stamp]
    return {stem: drive[stamp] for stem, (stamp, _) in parsed.items() if stamp in drive}


def list_files(data_dir: str | Path) -> list[Path]:
    """All HDF5 files under data_dir, recursively (e.g. `recon_release/`), sorted; dot folders
    (the frame cache) excluded."""
    root = Path(data_dir)
    files = [
        p
        for p in root.rglob("*")
        if p.suffix in SUFFIXES
        and p.is_file()
        and not any(q.startswith(".") for q in p.relative_to(root).parts)
    ]
    return sorted(files)


def collision_segments(
    collision: np.ndarray, linear_cmd: np.ndarray | None = None, min_len: int = 2
) -> list[tuple[int, int]]:
    """(start, end) half-open runs of non-collision steps, back-up steps after a collision dropped.

    collision: bool [T]; linear_cmd: float [T] commanded linear velocity (None: no back-up rule).
    """
    collision = np.asarray(collision, bool)
    usable = ~collision
    if linear_cmd is not None:
        after = np.zeros_like(usable)
        in_backup = False
        for t in range(len(usable)):
            if collision[t]:
                in_backup = True
            elif in_backup and linear_cmd[t] < 0:
                after[t] = True
            else:
                in_backup = False
        usable &= ~after
    segments, start = [], None
    for t, ok in enumerate(usable):
        if ok and start is None:
            start = t
        elif not ok and start is not None:
            segments.append((start, t))
            start = None
    if start is not None:
        segments.append((start, len(usable)))
    return [(a, b) for a, b in segments if b - a >= min_len]


def jpeg_bytes(raw) -> bytes:
    """One element of `images/rgb_left` -> bytes (fixed-length `S`, vlen bytes, or vlen uint8)."""
    if isinstance(raw, np.ndarray):
        return raw.tobytes()
    if isinstance(raw, str):
        raise BadFileError("images/rgb_left holds text, not JPEG bytes")
    return bytes(raw)


def decode_frame(raw, image_hw: tuple[int, int] | None) -> np.ndarray:
    """JPEG -> uint8 [H, W, 3] RGB at image_hw=(H, W) (None: native size).

    Pillow's JPEG draft mode first decodes at the smallest DCT scale (1/2, 1/4, 1/8) that still
    covers the target, then a bilinear resize finishes: 3-6x faster than a full 640x480 decode.
    Every path (pipeline, cache, rosbag import) uses this function, so pixels agree everywhere.
    Raises BadFileError on bytes that are not a complete JPEG/PNG image.
    """
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(io.BytesIO(jpeg_bytes(raw))) as img:
            if image_hw is not None:
                img.draft("RGB", (image_hw[1], image_hw[0]))
            img = img.convert("RGB")
            if image_hw is not None and img.size != (image_hw[1], image_hw[0]):
                img = img.resize((image_hw[1], image_hw[0]), Image.BILINEAR)
            return np.asarray(img, dtype=np.uint8)
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError) as e:
        raise BadFileError(f"undecodable image ({type(e).__name__}: {e})") from None


def _read_1d(f, key: str) -> np.ndarray:
    try:
        return np.asarray(f[key][()])
    except Exception as e:  # h5py raises a zoo of types on corrupted chunks
        raise BadFileError(f"cannot read {key} ({type(e).__name__}: {e})") from None


def index_file(path: str | Path, *, check_images: bool | str = True) -> FileIndex:
    """Validates one file and returns its trajectory index; raises BadFileError with the reason.

    check_images: 'full' (or True) decodes every used frame at 1/8 scale (~1 ms a 640x480 frame)
    so a corrupt JPEG is found now rather than mid-training; 'quick' checks markers and headers
    only (~20 us); 'none' (or False) skips the images.
    """
    import h5py

    path = Path(path)
    try:
        f = h5py.File(path, "r", locking=False)
    except Exception as e:
        raise BadFileError(f"unreadable or truncated HDF5 ({type(e).__name__}: {e})") from None
    with f:
        missing = [k for k in REQUIRED_KEYS if k not in f]
        if missing:
            raise BadFileError(f"missing required key(s) {', '.join(missing)}")
        lengths = {}
        for key in REQUIRED_KEYS + tuple(k for k in OPTIONAL_KEYS if k in f):
            ds = f[key]
            if not isinstance(ds, h5py.Dataset) or ds.ndim < 1:
                raise BadFileError(f"{key} is not an array indexed by step")
            lengths[key] = ds.shape[0]
        if len(set(lengths.values())) > 1:
            desc = ", ".join(f"{k}={n}" for k, n in lengths.items())
            raise BadFileError(f"keys have mismatched lengths ({desc})")
        num_steps = lengths[COLLISION_KEY]
        linear = _read_1d(f, LINEAR_KEY).astype(np.float64)
        angular = _read_1d(f, ANGULAR_KEY).astype(np.float64)
        collision = _read_1d(f, COLLISION_KEY).astype(bool)
        if linear.ndim != 1 or angular.ndim != 1:
            raise BadFileError("commands must be 1-D (T,) arrays")
        segments = collision_segments(collision, linear)
        used = np.zeros(num_steps, bool)
        for a, b in segments:
            used[a:b] = True
        if not np.all(np.isfinite(linear[used]) & np.isfinite(angular[used])):
            raise BadFileError("non-finite commanded velocity inside a trajectory")
        if not segments:
            raise BadFileError(
                f"no trajectory of >= 2 non-collision steps ({num_steps} steps, "
                f"{int(collision.sum())} in collision): too short to make one example"
            )
        _verify_frames(f, segments, check_level(check_images))
        positions = None
        if POSITION_KEY in f and f[POSITION_KEY].ndim == 2 and f[POSITION_KEY].shape[1] >= 2:
            positions = _read_1d(f, POSITION_KEY)[:, :2].astype(np.float32)
    session, matched = session_of(path)
    commands = np.stack([linear, angular], axis=-1).astype(np.float32)
    return FileIndex(
        str(path), session, int(num_steps), tuple(segments), matched, commands, positions
    )


CHECK_LEVELS = ("none", "quick", "full")


def check_level(check_images) -> str:
    """True -> 'full', False -> 'none', or one of CHECK_LEVELS."""
    level = {True: "full", False: "none"}.get(check_images, check_images)
    if level not in CHECK_LEVELS:
        raise ValueError(f"check_images must be one of {CHECK_LEVELS} or a bool, got {level!r}")
    return level


def quick_check_frame(raw) -> None:
    """Structure-only check (~20 us): JPEG SOI/EOI markers (or a PNG signature) and a parseable
    header. Catches garbage and truncated frames, not corrupt entropy data."""
    from PIL import Image, UnidentifiedImageError

    data = jpeg_bytes(raw).rstrip(b"\x00")
    is_png = data.startswith(b"\x89PNG")
    if not is_png and not (data.startswith(b"\xff\xd8") and data.endswith(b"\xff\xd9")):
        raise BadFileError("undecodable image (no JPEG start/end marker: garbage or truncated)")
    try:
        with Image.open(io.BytesIO(data)) as img:
            img.size  # noqa: B018 - parsing the header is the check
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError) as e:
        raise BadFileError(f"undecodable image ({type(e).__name__}: {e})") from None


def _verify_frames(f, segments, level: str = "full") -> None:
    if level == "none":
        return
    # One read of the whole column: per-element h5py reads cost more than the check itself.
    images = _read_1d(f, IMAGE_KEY)
    for a, b in segments:
        for t in range(a, b):
            try:
                if level == "quick":
                    quick_check_frame(images[t])
                else:
                    decode_frame(images[t], (8, 8))  # draft mode: a 1/8-scale decode
            except BadFileError as e:
                raise BadFileError(f"frame {t}: {e}") from None
            except Exception as e:
                raise BadFileError(f"frame {t}: cannot read ({type(e).__name__})") from None


def verify_frames(path: str | Path, segments, check_images="full") -> None:
    """Checks every frame inside `segments` ('quick': markers and header, 'full': decode);
    raises BadFileError naming the first bad frame."""
    import h5py

    try:
        with h5py.File(path, "r", locking=False) as f:
            _verify_frames(f, segments, check_level(check_images))
    except OSError as e:
        raise BadFileError(f"unreadable or truncated HDF5 ({type(e).__name__}: {e})") from None


def read_frames(f, indices, image_hw: tuple[int, int] | None) -> np.ndarray:
    """uint8 [N, H, W, 3] decoded frames `indices` of an open file."""
    images = f[IMAGE_KEY]
    return np.stack([decode_frame(images[int(t)], image_hw) for t in indices])
