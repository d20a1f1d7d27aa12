"""Rosbag import: write small ROS1 and ROS2 bags with rosbags' writers, import, read back.

The bags encode time in every message so the checks are exact: image k is a flat grey of value
10 * k, the command's linear.x is the publish time in s, odometry x is the time and its yaw 0.1 * t.
"""

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from recon_jax.cli import main
from recon_jax.data import recon_h5, rosbag
from recon_jax.errors import UserError

T0 = 1_570_000_000_000_000_000  # 2019-10-02 07:06:40 UTC
IMG_HZ, CMD_HZ, ODOM_HZ, SECONDS = 8, 10, 10, 3.0
H, W = 24, 32


def _stamp(ts, t_ns):
    return ts.types["builtin_interfaces/msg/Time"](sec=t_ns // 10**9, nanosec=t_ns % 10**9)


def _header(ts, t_ns, ros1):
    Header = ts.types["std_msgs/msg/Header"]
    kw = {"seq": 0} if ros1 else {}
    return Header(**kw, stamp=_stamp(ts, t_ns), frame_id="base")


def _messages(ts, ros1, compressed, stamped_cmd):
    """[(topic, msgtype, t_ns, msg)] for 3 s of driving."""
    T = ts.types
    v3 = T["geometry_msgs/msg/Vector3"]
    out = []
    for k in range(int(SECONDS * IMG_HZ)):
        t = T0 + k * 10**9 // IMG_HZ
        img = np.full((H, W, 3), 10 * k, np.uint8)
        if compressed:
            from recon_jax.data.synthetic import encode_jpeg

            msg = T["sensor_msgs/msg/CompressedImage"](
                header=_header(ts, t, ros1),
                format="jpeg",
                data=np.frombuffer(encode_jpeg(img), np.uint8),
            )
            out.append(("/cam/compressed", "sensor_msgs/msg/CompressedImage", t, msg))
        else:
            bgr = img[..., ::-1]
            msg = T["sensor_msgs/msg/Image"](
                header=_header(ts, t, ros1),
                height=H,
                width=W,
                encoding="bgr8",
                is_bigendian=0,
                step=W * 3,
                data=bgr.reshape(-1).copy(),
            )
            out.append(("/cam/image_raw", "sensor_msgs/msg/Image", t, msg))
    for k in range(int(SECONDS * CMD_HZ)):
        t = T0 + k * 10**9 // CMD_HZ
        tw = T["geometry_msgs/msg/Twist"](
            linear=v3(x=(t - T0) / 1e9, y=0.0, z=0.0), angular=v3(x=0.0, y=0.0, z=-0.5)
        )
        if stamped_cmd:
            msg = T["geometry_msgs/msg/TwistStamped"](header=_header(ts, t, ros1), twist=tw)
            out.append(("/cmd_vel", "geometry_msgs/msg/TwistStamped", t, msg))
        else:
            out.append(("/cmd_vel", "geometry_msgs/msg/Twist", t, tw))
    for k in range(int(SECONDS * ODOM_HZ)):
        t = T0 + k * 10**9 // ODOM_HZ + 10**9 // 40  # offset from the command grid
        s = (t - T0) / 1e9
        yaw = 0.1 * s
        pose = T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=s, y=2.0, z=0.0),
            orientation=T["geometry_msgs/msg/Quaternion"](
                x=0.0, y=0.0, z=np.sin(yaw / 2), w=np.cos(yaw / 2)
            ),
        )
        msg = T["nav_msgs/msg/Odometry"](
            header=_header(ts, t, ros1),
            child_frame_id="base_link",
            pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](
                twist=T["geometry_msgs/msg/Twist"](
                    linear=v3(x=0.9, y=0.0, z=0.0), angular=v3(x=0.0, y=0.0, z=0.2)
                ),
                covariance=np.zeros(36),
            ),
        )
        out.append(("/odometry/filtered", "nav_msgs/msg/Odometry", t, msg))
    return sorted(out, key=lambda m: m[2])


def write_ros1(path, **kw):
    from rosbags.rosbag1 import Writer

    ts = get_typestore(Stores.ROS1_NOETIC)
    with Writer(path) as w:
        conns = {}
        for topic, typ, t, msg in _messages(ts, True, **kw):
            if topic not in conns:
                conns[topic] = w.add_connection(topic, typ, typestore=ts)
            w.write(conns[topic], t, ts.serialize_ros1(msg, typ))
    return path


def write_ros2(path, **kw):
    from rosbags.rosbag2 import Writer

    ts = get_typestore(Stores.ROS2_HUMBLE)
    with Writer(path, version=9) as w:
        conns = {}
        for topic, typ, t, msg in _messages(ts, False, **kw):
            if topic not in conns:
                conns[topic] = w.add_connection(topic, typ, typestore=ts)
            w.write(conns[topic], t, ts.serialize_cdr(msg, typ))
    return path


def check_imported(path, image_hw):
    assert path.name == "jackal_2019-10-02-07-06-40_0_r00.hdf5"
    assert recon_h5.session_of(path) == ("2019-10-02-07-06-40", True)
    idx = recon_h5.index_file(path)
    import h5py

    with h5py.File(path, "r", locking=False) as f:
        stamps = (f["time/stamp_ns"][()] - T0) / 1e9
        frames = recon_h5.read_frames(f, range(idx.num_steps), None)
        pos, yaw = f["jackal/position"][()], f["jackal/yaw"][()]
        collision = f["collision/any"][()]
    # 4 Hz grid over the 0 .. 2.875 s of images: 0, 0.25, ..., 2.75 (12 frames), exact here
    # because 8 Hz images land on every grid point.
    np.testing.assert_allclose(stamps, np.arange(12) * 0.25, atol=1e-9)
    assert idx.segments == ((0, 12),) and not collision.any()
    assert frames.shape == (12, *image_hw, 3)
    # image k (value 10 k) was taken at k / 8 s, so frame j is image 2 j.
    np.testing.assert_allclose(frames.mean(axis=(1, 2, 3)), 20 * np.arange(12), atol=2.0)
    # the last command (10 Hz) at or before each frame, the one being executed: linear.x = its
    # own time, from 0 to 0.1 s before the frame (frame 0.25 s -> the command of 0.2 s)
    lag = stamps - idx.commands[:, 0]
    assert np.all(lag >= -1e-6) and np.all(lag < 0.1 + 1e-6)
    np.testing.assert_allclose(idx.commands[:, 0], np.floor(stamps * 10 + 1e-6) / 10, atol=1e-6)
    np.testing.assert_allclose(idx.commands[:, 1], -0.5)
    # nearest odometry (10 Hz, offset 25 ms): x = time, yaw = 0.1 time
    assert np.all(np.abs(pos[:, 0] - stamps) <= 0.05 + 1e-6)
    np.testing.assert_allclose(yaw, 0.1 * pos[:, 0], atol=1e-5)
    np.testing.assert_allclose(pos[:, 1], 2.0)


def test_ros1_raw_bgr_images(tmp_path):
    bag = write_ros1(tmp_path / "drive.bag", compressed=False, stamped_cmd=False)
    out = rosbag.import_rosbag(
        bag,
        image_topic="/cam/image_raw",
        cmd_topic="/cmd_vel",
        odom_topic="/odometry/filtered",
        out_dir=tmp_path / "out",
    )
    check_imported(out, (H, W))


def test_chunks_of_one_drive_share_a_session_and_never_overwrite(tmp_path):
    bag = write_ros1(tmp_path / "drive.bag", compressed=True, stamped_cmd=False)
    kw = dict(image_topic="/cam/compressed", cmd_topic="/cmd_vel",
              odom_topic="/odometry/filtered", out_dir=tmp_path / "out")  # fmt: skip
    first = rosbag.import_rosbag(bag, **kw)
    second = rosbag.import_rosbag(bag, **kw)  # same first-frame second: the next piece
    assert first.name == "jackal_2019-10-02-07-06-40_0_r00.hdf5"
    assert second.name == "jackal_2019-10-02-07-06-40_0_r01.hdf5"
    assert recon_h5.index_file(first).num_steps == 12  # the first file is intact
    named = rosbag.import_rosbag(bag, session="2020-01-02-03-04-05", **kw)
    assert recon_h5.session_of(named) == ("2020-01-02-03-04-05", True)
    with pytest.raises(UserError, match="--session 'drive-1'"):
        rosbag.import_rosbag(bag, session="drive-1", **kw)


def test_stale_odometry_is_nan_and_chunks_out_of_time_order_warn(tmp_path, caplog):
    import h5py

    bag = write_ros1(tmp_path / "drive.bag", compressed=True, stamped_cmd=False)
    kw = dict(image_topic="/cam/compressed", cmd_topic="/cmd_vel",
              odom_topic="/odometry/filtered", out_dir=tmp_path / "out")  # fmt: skip
    # odometry is 25 ms from every frame: within 30 ms it is kept, within 10 ms it is not
    first = rosbag.import_rosbag(bag, odom_timeout=0.03, **kw)
    assert np.isfinite(recon_h5.index_file(first).positions).all()
    stale = rosbag.import_rosbag(bag, odom_timeout=0.01, **kw)
    assert np.isnan(recon_h5.index_file(stale).positions).all()
    assert "12 of 12 frames have no odometry within 0.01 s" in caplog.text
    # r00 made to start an hour later: the next chunk, recorded before it, is flagged
    with h5py.File(first, "r+") as f:
        f["time/stamp_ns"][...] += 3600 * 10**9
    caplog.clear()
    rosbag.import_rosbag(bag, **kw)
    assert "import a session's chunks in time order" in caplog.text


def test_ros2_compressed_images_stamped_cmd_resized(tmp_path):
    bag = write_ros2(tmp_path / "drive_ros2", compressed=True, stamped_cmd=True)
    out = rosbag.import_rosbag(
        bag,
        image_topic="/cam/compressed",
        cmd_topic="/cmd_vel",
        odom_topic="/odometry/filtered",
        out_dir=tmp_path / "out",
        image_size=(16, 12),
    )
    check_imported(out, (12, 16))


def test_missing_topic_lists_present_topics(tmp_path, capsys):
    bag = write_ros1(tmp_path / "drive.bag", compressed=False, stamped_cmd=False)
    with pytest.raises(UserError, match="topic /camera not in bag; topics present: /cam/image_raw"):
        rosbag.import_rosbag(
            bag,
            image_topic="/camera",
            cmd_topic="/cmd_vel",
            odom_topic="/odometry/filtered",
            out_dir=tmp_path / "out",
        )
    rc = main(
        [
            "data",
            "import-rosbag",
            str(bag),
            "--image-topic",
            "/cam/image_raw",
            "--cmd-topic",
            "/odom_typo",
            "--odom-topic",
            "/odometry/filtered",
            "--out",
            str(tmp_path / "o"),
        ]
    )
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "\n" not in err and "/odom_typo not in bag" in err and "/cmd_vel" in err
    rc = main(
        [
            "data",
            "import-rosbag",
            str(bag),
            "--image-topic",
            "/cmd_vel",
            "--cmd-topic",
            "/cmd_vel",
            "--odom-topic",
            "/odometry/filtered",
            "--out",
            str(tmp_path / "o"),
        ]
    )
    assert rc == 2 and "expected one of" in capsys.readouterr().err


def test_resample_and_nearest_hand_values():
    ms = 10**6
    times = np.array([0, 90, 260, 500, 510, 1400]) * ms
    # 4 Hz grid 0, 250, ..., 1250 (and 1400 is the last image): nearest within 125 ms each;
    # 750 and 1000 have no image near -> gap; 1250 -> 1400 is 150 ms away -> dropped.
    assert rosbag.resample_indices(times, 4.0).tolist() == [0, 2, 3]
    idx, dt = rosbag.nearest(np.array([0, 100, 200]) * ms, np.array([40, 60, 1000]) * ms)
    assert idx.tolist() == [0, 1, 2] and np.allclose(dt, [0.04, 0.04, 0.8])
    # the last time at or before: 40 ms -> 0 (40 ms old), 60 -> 0, 100 -> 100 (same time),
    # 1000 -> 200; before the first time there is none (age inf)
    idx, age = rosbag.latest(np.array([0, 100, 200]) * ms, np.array([40, 60, 100, 1000, -5]) * ms)
    assert idx.tolist()[:4] == [0, 0, 1, 2]
    assert np.allclose(age[:4], [0.04, 0.06, 0.0, 0.8]) and age[4] == np.inf
    assert np.isclose(rosbag.yaw_from_quaternion(0, 0, np.sin(0.4), np.cos(0.4)), 0.8)


def test_raw_image_encodings_and_row_padding():
    from types import SimpleNamespace

    rgb = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)

    def msg(enc, pixels, channels, pad=2):
        rows = pixels.reshape(2, 3 * channels)
        padded = np.concatenate([rows, np.full((2, pad), 255, np.uint8)], axis=1)
        return SimpleNamespace(
            encoding=enc, height=2, width=3, step=3 * channels + pad, data=padded.reshape(-1)
        )

    topic, typ = "/cam", "sensor_msgs/msg/Image"
    np.testing.assert_array_equal(rosbag.image_to_array(msg("rgb8", rgb, 3), typ, topic), rgb)
    bgr = rgb[..., ::-1]
    np.testing.assert_array_equal(rosbag.image_to_array(msg("bgr8", bgr, 3), typ, topic), rgb)
    rgba = np.concatenate([rgb, np.zeros((2, 3, 1), np.uint8)], axis=-1)
    np.testing.assert_array_equal(rosbag.image_to_array(msg("rgba8", rgba, 4), typ, topic), rgb)
    grey = rgb[..., 0]
    out = rosbag.image_to_array(msg("mono8", grey, 1), typ, topic)
    np.testing.assert_array_equal(out, np.repeat(grey[..., None], 3, axis=-1))
    with pytest.raises(UserError, match="/cam: image encoding '16UC1' not supported"):
        rosbag.image_to_array(msg("16UC1", rgb, 3), typ, topic)
