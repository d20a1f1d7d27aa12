"""Convert a robot's rosbag (ROS1 .bag, or ROS2 folder with metadata.yaml + .db3/.mcap) into one
RECON-layout HDF5 file, with the `rosbags` library (no ROS install).

- Time base: the bag's record timestamps for every topic (header stamps are absent on Twist and
  often unsynchronised between drivers; record time is what playback uses).
- Resampling: a grid t0 + k / rate from the first to the last image; each grid point takes the
  image nearest to it (an image is used at most once; grid points farther than half a period
  from every image are dropped, so a camera dropout leaves a gap rather than repeated frames).
- For each kept frame: the last cmd_vel (geometry_msgs/Twist or TwistStamped) at or before it
  gives commands/{linear,angular}_velocity = (linear.x, angular.z): the command the base was
  executing when the frame was taken (a zero-order hold; the nearest one could be a later
  command, a step early at low command rates). If that command is more than `cmd_timeout` s old
  (or there is none yet) the command is 0 (a base controller's watchdog would have stopped the
  robot). The nearest nav_msgs/Odometry gives jackal/position (pose xyz), jackal/yaw (from the
  quaternion) and jackal/{linear,angular}_velocity (twist linear.x, angular.z); farther than
  `odom_timeout` s from the frame they are NaN (a stale pose would pass for the robot's own, and
  same-file negatives and revisits compare positions: NaN matches nothing).
- Images: sensor_msgs/Image (rgb8, bgr8, mono8, rgba8, bgra8) and sensor_msgs/CompressedImage
  (JPEG/PNG); resized to --image-size if given and stored as JPEG (a compressed JPEG is copied
  through unchanged when no resize is asked).
- collision/any, collision/physical, collision/close: all False. A bag carries no collision
  labels; every file is one trajectory. Cut the bag yourself if it contains crashes.
- Output name `jackal_<session>_0_r<NN>.hdf5`, so the session split groups it like a release
  file. The session is the UTC time of the first frame (YYYY-MM-DD-HH-MM-SS) unless `session`
  names one: give the chunks of one drive (`rosbag record --split`) the same session so that they
  stay on one side of the train/val split. NN is the first piece number not yet taken, so a
  second chunk (or a bag starting in the same second) never overwrites an earlier file. Import
  the chunks of a session in time order: training takes piece NN + 1 to follow piece NN
  (relabel.session_timeline); a chunk older than a piece already there is imported with a
  warning.
"""

from __future__ import annotations

import datetime
import logging
import re
from pathlib import Path

import numpy as np

from recon_jax.errors import UserError

log = logging.getLogger("recon_jax.data")

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
CMD_TYPES = ("geometry_msgs/msg/Twist", "geometry_msgs/msg/TwistStamped")
ODOM_TYPES = ("nav_msgs/msg/Odometry",)


SESSION_NAME_RE = re.compile(r"^\d{4}-\d{2}-\d{2}-\d{2}-\d{2}-\d{2}$")


def _warn_if_out_of_order(out: Path, first_ns: int) -> None:
    """Log a warning when an earlier piece of out's session starts after first_ns."""
    import h5py

    for other in sorted(out.parent.glob(out.name.rsplit("_r", 1)[0] + "_r*.hdf5")):
        try:
            with h5py.File(other, "r", locking=False) as f:
                later = "time/stamp_ns" in f and int(f["time/stamp_ns"][0]) > first_ns
        except OSError:
            continue
        if later:
            msg = "%s: recorded before %s, which holds an earlier piece number: import a "
            log.warning(msg + "session's chunks in time order", out.name, other.name)
            return


def _free_piece(out_dir: Path, session: str) -> Path:
    """out_dir / jackal_<session>_0_r<NN>.hdf5 with the smallest NN not yet on disk."""
    out_dir.mkdir(parents=True, exist_ok=True)
    piece = 0
    while (out_dir / f"jackal_{session}_0_r{piece:02d}.hdf5").exists():
        piece += 1
    return out_dir / f"jackal_{session}_0_r{piece:02d}.hdf5"


def yaw_from_quaternion(x, y, z, w) -> np.ndarray:
    """Heading (rad) of a quaternion: atan2(2(wz + xy), 1 - 2(y^2 + z^2))."""
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def resample_indices(times_ns: np.ndarray, rate: float) -> np.ndarray:
    """Indices into sorted `times_ns` of the frames nearest a grid of `rate` Hz (see module doc)."""
    times = np.asarray(times_ns, np.int64)
    if len(times) == 0:
        return np.zeros(0, np.int64)
    period = int(round(1e9 / rate))
    grid = np.arange(times[0], times[-1] + 1, period, dtype=np.int64)
    right = np.clip(np.searchsorted(times, grid), 0, len(times) - 1)
    left = np.clip(right - 1, 0, len(times) - 1)
    pick = np.where(np.abs(times[left] - grid) <= np.abs(times[right] - grid), left, right)
    ok = np.abs(times[pick] - grid) <= period // 2
    pick = pick[ok]
    return np.unique(pick)  # sorted; an image is used at most once


def nearest(times_ns: np.ndarray, query_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(index of the nearest time in sorted times_ns, |dt| in s) for each query time."""
    right = np.clip(np.searchsorted(times_ns, query_ns), 0, len(times_ns) - 1)
    left = np.clip(right - 1, 0, len(times_ns) - 1)
    dl, dr = np.abs(times_ns[left] - query_ns), np.abs(times_ns[right] - query_ns)
    idx = np.where(dl <= dr, left, right)
    return idx, np.minimum(dl, dr) / 1e9


def latest(times_ns: np.ndarray, query_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(index of the last time <= the query in sorted times_ns, its age in s) for each query
    time; age inf where no time is at or before the query (index 0 then)."""
    idx = np.searchsorted(times_ns, query_ns, side="right") - 1
    age = np.where(idx >= 0, (query_ns - times_ns[np.maximum(idx, 0)]) / 1e9, np.inf)
    return np.maximum(idx, 0), age


def image_to_array(msg, msgtype: str, topic: str) -> np.ndarray:
    """sensor_msgs Image / CompressedImage -> uint8 [H, W, 3] RGB."""
    if msgtype.endswith("CompressedImage"):
        from recon_jax.data.recon_h5 import BadFileError, decode_frame

        try:
            return decode_frame(bytes(msg.data), None)
        except BadFileError as e:
            raise UserError(f"{topic}: {e}") from None
    enc = msg.encoding.lower()
    channels = {"rgb8": 3, "bgr8": 3, "mono8": 1, "8uc1": 1, "rgba8": 4, "bgra8": 4, "8uc3": 3}
    if enc not in channels:
        raise UserError(
            f"{topic}: image encoding {msg.encoding!r} not supported "
            "(rgb8, bgr8, mono8, rgba8, bgra8 or CompressedImage)"
        )
    c = channels[enc]
    rows = np.frombuffer(bytes(msg.data), np.uint8).reshape(msg.height, msg.step)
    img = rows[:, : msg.width * c].reshape(msg.height, msg.width, c)
    if c == 1:
        return np.repeat(img, 3, axis=-1)
    img = img[..., :3]
    return img[..., ::-1].copy() if enc.startswith("bgr") else img.copy()


def _check_topics(reader, bag, wanted: list[tuple[str, tuple[str, ...]]]):
    present = {c.topic: c.msgtype for c in reader.connections}
    listing = ", ".join(f"{t} ({m})" for t, m in sorted(present.items())) or "none"
    for topic, types in wanted:
        if topic not in present:
            raise UserError(f"{bag}: topic {topic} not in bag; topics present: {listing}")
        if present[topic] not in types:
            raise UserError(
                f"{bag}: topic {topic} has type {present[topic]}, expected one of {types}"
            )


def import_rosbag(
    bag: str | Path,
    *,
    image_topic: str,
    cmd_topic: str,
    odom_topic: str,
    out_dir: str | Path,
    rate: float = 4.0,
    image_size: tuple[int, int] | None = None,
    cmd_timeout: float = 0.5,
    session: str | None = None,
    odom_timeout: float = 0.5,
) -> Path:
    """Converts one bag; returns the written HDF5 path. image_size is (W, H) or None (native);
    session: YYYY-MM-DD-HH-MM-SS, or None for the first frame's UTC time (module doc)."""
    import h5py
    from rosbags.highlevel import AnyReader, AnyReaderError
    from rosbags.typesys import Stores, get_typestore

    from recon_jax.data.synthetic import encode_jpeg, jpeg_dataset_array

    bag = Path(bag)
    if not bag.exists():
        raise UserError(f"{bag}: no such bag file or folder")
    if rate <= 0:
        raise UserError(f"--rate {rate}: must be > 0")
    if session is not None and not SESSION_NAME_RE.match(session):
        raise UserError(f"--session {session!r}: expected YYYY-MM-DD-HH-MM-SS")
    try:
        reader = AnyReader([bag], default_typestore=get_typestore(Stores.LATEST))
        reader.open()
    except (AnyReaderError, OSError, ValueError) as e:
        raise UserError(f"{bag}: not a readable rosbag ({e})") from None
    try:
        _check_topics(
            reader,
            bag,
            [(image_topic, IMAGE_TYPES), (cmd_topic, CMD_TYPES), (odom_topic, ODOM_TYPES)],
        )
        # A ROS1 bag may hold several connections (publishers) of one topic.
        conns: dict[str, list] = {}
        for c in reader.connections:
            conns.setdefault(c.topic, []).append(c)
        # Pass 1: timestamps of all images, and the small messages in full.
        img_times, cmd, odom = [], [], []
        for conn, t, raw in reader.messages(connections=conns[cmd_topic] + conns[odom_topic]):
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.topic == cmd_topic:
                tw = msg.twist if conn.msgtype.endswith("TwistStamped") else msg
                cmd.append((t, tw.linear.x, tw.angular.z))
            else:
                p, q, tw = msg.pose.pose.position, msg.pose.pose.orientation, msg.twist.twist
                odom.append(
                    (
                        t,
                        p.x,
                        p.y,
                        p.z,
                        yaw_from_quaternion(q.x, q.y, q.z, q.w),
                        tw.linear.x,
                        tw.angular.z,
                    )
                )
        img_times = [t for _, t, _ in reader.messages(connections=conns[image_topic])]
        for name, rows in (("images", img_times), ("cmd_vel", cmd), ("odometry", odom)):
            if not rows:
                raise UserError(f"{bag}: no {name} messages")
        order = np.argsort(np.asarray(img_times, np.int64), kind="stable")
        img_sorted = np.asarray(img_times, np.int64)[order]
        keep = order[resample_indices(img_sorted, rate)]
        if len(keep) < 2:
            raise UserError(f"{bag}: only {len(keep)} frame(s) at {rate} Hz; need at least 2")
        keep_set = {int(k): j for j, k in enumerate(sorted(keep, key=lambda k: img_times[k]))}
        # Pass 2: decode only the kept images.
        jpegs: list[bytes | None] = [None] * len(keep_set)
        frame_times = np.zeros(len(keep_set), np.int64)
        for k, (conn, t, raw) in enumerate(reader.messages(connections=conns[image_topic])):
            if k not in keep_set:
                continue
            j = keep_set[k]
            frame_times[j] = t
            msg = reader.deserialize(raw, conn.msgtype)
            fmt = getattr(msg, "format", "").lower()
            if conn.msgtype.endswith("CompressedImage") and "jpeg" in fmt and not image_size:
                jpegs[j] = bytes(msg.data)
                continue
            img = image_to_array(msg, conn.msgtype, image_topic)
            if image_size:
                from PIL import Image

                img = np.asarray(Image.fromarray(img).resize(image_size, Image.BILINEAR))
            jpegs[j] = encode_jpeg(img)
    finally:
        reader.close()
    cmd_a = np.asarray(sorted(cmd), np.float64)
    odom_a = np.asarray(sorted(odom), np.float64)
    ci, age = latest(cmd_a[:, 0].astype(np.int64), frame_times)
    commands = np.where((age <= cmd_timeout)[:, None], cmd_a[ci, 1:3], 0.0).astype(np.float32)
    oi, odt = nearest(odom_a[:, 0].astype(np.int64), frame_times)
    o = np.where((odt <= odom_timeout)[:, None], odom_a[oi], np.nan)
    if not np.all(odt <= odom_timeout):
        log.warning("%s: %d of %d frames have no odometry within %g s (stored as NaN)",
                    bag, int(np.sum(odt > odom_timeout)), len(odt), odom_timeout)  # fmt: skip
    n = len(frame_times)
    if session is None:
        start = datetime.datetime.fromtimestamp(frame_times[0] / 1e9, tz=datetime.UTC)
        session = f"{start:%Y-%m-%d-%H-%M-%S}"
    out = _free_piece(Path(out_dir), session)
    _warn_if_out_of_order(out, int(frame_times[0]))
    with h5py.File(out, "x") as f:  # "x": fails rather than overwrite (a racing import)
        f["images/rgb_left"] = jpeg_dataset_array(jpegs)
        f["commands/linear_velocity"] = commands[:, 0]
        f["commands/angular_velocity"] = commands[:, 1]
        f["jackal/position"] = o[:, 1:4].astype(np.float32)
        f["jackal/yaw"] = o[:, 4].astype(np.float32)
        f["jackal/linear_velocity"] = o[:, 5].astype(np.float32)
        f["jackal/angular_velocity"] = o[:, 6].astype(np.float32)
        f["time/stamp_ns"] = frame_times
        for key in ("collision/any", "collision/physical", "collision/close"):
            f[key] = np.zeros(n, bool)
    log.info("%s: %d frames at %.2f Hz -> %s", bag, n, rate, out)
    return out
