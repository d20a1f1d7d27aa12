"""RECON-layout files: synthetic writer, reader, collision cuts and every kind of bad input."""

import logging

import h5py
import numpy as np
import pytest

from recon_jax.config import ModelConfig, TrainConfig
from recon_jax.data import recon_h5, synthetic
from recon_jax.data.pipeline import build_source, scan_dataset
from recon_jax.errors import UserError

HW = (48, 64)


def test_written_file_has_release_layout(tmp_path):
    path = synthetic.write_recon_file(tmp_path / "a.hdf5", 12, image_hw=HW, collision_at=9)
    with h5py.File(path, "r", locking=False) as f:
        assert f["images/rgb_left"].dtype.kind == "S" and f["images/rgb_left"].shape == (12,)
        assert f["images/rgb_left"][0][:2] == b"\xff\xd8"  # JPEG SOI marker
        for key in (
            "commands/linear_velocity",
            "commands/angular_velocity",
            "jackal/yaw",
            "jackal/linear_velocity",
            "jackal/angular_velocity",
            "collision/any",
            "collision/physical",
            "collision/close",
        ):
            assert f[key].shape == (12,), key
        assert f["jackal/position"].shape == (12, 3)
        assert f["collision/any"][()].tolist() == [False] * 9 + [True] * 3
        pos, yaw = f["jackal/position"][()], f["jackal/yaw"][()]
        frames = recon_h5.read_frames(f, range(12), None)
    # Frames are the rendered pose plus JPEG error only.
    for t in (0, 5):
        ref = synthetic.render_frame(pos[t, 0], pos[t, 1], yaw[t], HW).astype(float)
        assert np.abs(frames[t] - ref).mean() < 6.0  # JPEG 4:2:0 chroma error
    # ... and depend on the pose: consecutive frames differ, more so further apart.
    d1 = np.abs(frames[1].astype(float) - frames[0]).mean()
    d8 = np.abs(frames[8].astype(float) - frames[0]).mean()
    assert 0.5 < d1 < d8


def test_decode_resizes_bilinear_to_model_resolution(tmp_path):
    img = synthetic.render_frame(1.0, 2.0, 0.3, (96, 128))
    jpeg = synthetic.encode_jpeg(img, quality=95)
    out = recon_h5.decode_frame(jpeg, (48, 64))
    assert out.shape == (48, 64, 3) and out.dtype == np.uint8
    ref = synthetic.render_frame(1.0, 2.0, 0.3, (48, 64)).astype(float)
    assert np.abs(out - ref).mean() < 4.0


def test_index_file_cuts_at_collisions(tmp_path):
    path = synthetic.write_recon_file(tmp_path / "c.hdf5", 20, image_hw=HW, collision_at=[5, 6, 12])
    idx = recon_h5.index_file(path)
    # collisions at 5-6 and 12 command a back-up only on those steps, so runs restart right after.
    assert idx.segments == ((0, 5), (7, 12), (13, 20))
    assert idx.num_steps == 20 and idx.commands.shape == (20, 2)
    assert idx.session == "c" and not idx.session_from_name


def _good(d, name, steps=16, seed=0):
    return synthetic.write_recon_file(
        d / name, steps, image_hw=HW, collision_at=steps - 2, seed=seed
    )


def _truncated(p):
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 3])


def _garbage(p):
    p.write_bytes(b"this is not an hdf5 file" * 10)


def _missing_key(p):
    with h5py.File(p, "a") as f:
        del f["commands/angular_velocity"]


def _mismatched(p):
    with h5py.File(p, "a") as f:
        del f["jackal/yaw"]
        f["jackal/yaw"] = np.zeros(7, np.float32)


def _bad_jpeg(p):
    with h5py.File(p, "a") as f:
        imgs = [bytes(b) for b in f["images/rgb_left"][()]]
        imgs[3] = b"\x00\x01 definitely not a jpeg"
        del f["images/rgb_left"]
        f["images/rgb_left"] = synthetic.jpeg_dataset_array(imgs)


def _cut_jpeg(p):
    with h5py.File(p, "a") as f:
        imgs = [bytes(b) for b in f["images/rgb_left"][()]]
        imgs[4] = imgs[4][: len(imgs[4]) // 2]  # truncated entropy data
        del f["images/rgb_left"]
        f["images/rgb_left"] = synthetic.jpeg_dataset_array(imgs)


def _too_short(p):
    with h5py.File(p, "a") as f:
        c = np.ones(f["collision/any"].shape, bool)
        c[5] = False  # one lone free step: no (t, g) pair
        f["collision/any"][...] = c


def _nan_command(p):
    with h5py.File(p, "a") as f:
        f["commands/linear_velocity"][2] = np.nan


BREAKERS = {
    "truncated": (_truncated, "unreadable or truncated"),
    "garbage": (_garbage, "unreadable or truncated"),
    "missing_key": (_missing_key, "missing required key(s) commands/angular_velocity"),
    "mismatched": (_mismatched, "mismatched lengths"),
    "bad_jpeg": (_bad_jpeg, "frame 3: undecodable image"),
    "cut_jpeg": (_cut_jpeg, "frame 4: undecodable image"),
    "too_short": (_too_short, "too short to make one example"),
    "nan_command": (_nan_command, "non-finite commanded velocity"),
}


@pytest.fixture(scope="module")
def broken_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("broken")
    for i in range(3):
        _good(d, f"jackal_2019-10-0{i + 1}-12-00-00_0_r00.hdf5", seed=i)
    for i, (name, (breaker, _)) in enumerate(BREAKERS.items()):
        path = _good(d, f"jackal_2019-11-01-12-00-{i:02d}_0_r00_{name}.hdf5", seed=10 + i)
        breaker(path)
    return d


def test_every_bad_file_is_skipped_with_its_reason(broken_dir, caplog):
    with caplog.at_level(logging.WARNING, logger="recon_jax.data"):
        summary = scan_dataset(broken_dir, val_fraction=0.3)
    assert summary.files_ok == 3
    assert summary.frames == 3 * 16 and summary.trajectories == 3
    reasons = {f.split("r00_")[1].removesuffix(".hdf5"): r for f, r in summary.skipped}
    assert set(reasons) == set(BREAKERS)
    for name, (_, expected) in BREAKERS.items():
        assert expected in reasons[name], (name, reasons[name])
        assert "\n" not in reasons[name]
        # one warning line per bad file, naming it and the reason
        assert any(name in m and expected in m for m in caplog.messages), name
    # the non-release names become their own session, noted in the summary
    assert summary.sessions == 3 + 0 and summary.notes == []


def test_bad_files_never_reach_the_source(broken_dir):
    mc = ModelConfig(image_width=64, image_height=48, width=0.25)
    tc = TrainConfig(batch_size=4, max_horizon=3, val_fraction=0.3)
    src_train, summary = build_source(broken_dir, mc, tc, split="train")
    src_val, _ = build_source(broken_dir, mc, tc, split="val")
    used = set(src_train.paths) | set(src_val.paths)
    assert len(used) == 3 and not any("r00_" in p for p in used)
    assert len(src_train) + len(src_val) == summary.examples == 3 * 13


def test_only_bad_files_is_a_user_error(tmp_path):
    _garbage(tmp_path / "x.hdf5")
    assert scan_dataset(tmp_path).files_ok == 0
    mc = ModelConfig(image_width=64, image_height=48)
    with pytest.raises(UserError, match="no usable files"):
        build_source(tmp_path, mc, TrainConfig())


def test_unnamed_files_get_a_note(tmp_path):
    _good(tmp_path, "robot_a.hdf5")
    _good(tmp_path, "robot_b.h5", seed=1)
    summary = scan_dataset(tmp_path)
    assert summary.sessions == 2 and summary.files_ok == 2
    assert len(summary.notes) == 1 and "own session" in summary.notes[0]


def _without_quant_table(jpeg: bytes) -> bytes:
    """Markers and frame header intact, the DQT segment removed: the header parses, only a
    real decode fails (libjpeg: quantization table not defined)."""
    k = jpeg.index(b"\xff\xdb")
    return jpeg[:k] + jpeg[k + 2 + int.from_bytes(jpeg[k + 2 : k + 4], "big") :]


def test_full_check_catches_what_quick_check_cannot(tmp_path):
    path = _good(tmp_path, "no_dqt.hdf5")
    with h5py.File(path, "a") as f:
        imgs = [bytes(b) for b in f["images/rgb_left"][()]]
        imgs[2] = _without_quant_table(imgs[2])
        del f["images/rgb_left"]
        f["images/rgb_left"] = synthetic.jpeg_dataset_array(imgs)
    recon_h5.quick_check_frame(imgs[2])  # passes: structure is fine
    with pytest.raises(recon_h5.BadFileError, match="frame 2: undecodable image"):
        recon_h5.index_file(path, check_images="full")
    assert scan_dataset(tmp_path, check_images="full").skipped[0][1].startswith("frame 2")


def test_run_time_decode_failure_substitutes_the_next_example(tmp_path, monkeypatch, caplog):
    for i in range(2):
        _good(tmp_path, f"jackal_2019-10-0{i + 1}-12-00-00_0_r00.hdf5", seed=i)
    mc = ModelConfig(image_width=64, image_height=48, width=0.25)
    tc = TrainConfig(batch_size=4, max_horizon=3, val_fraction=0.3)
    src, _ = build_source(tmp_path, mc, tc, split="train")
    with h5py.File(src.paths[0], "r", locking=False) as f:
        poisoned = bytes(f["images/rgb_left"][0])
    real = recon_h5.decode_frame

    def flaky(raw, hw):
        if bytes(raw) == poisoned:
            raise recon_h5.BadFileError("undecodable image (simulated)")
        return real(raw, hw)

    monkeypatch.setattr(recon_h5, "decode_frame", flaky)
    with caplog.at_level(logging.WARNING, logger="recon_jax.data"):
        ex = src.example(0, 0)  # example 0 is t = 0 of the first file: poisoned obs
    expected = src._example(1, 0)
    for k in ex:
        np.testing.assert_array_equal(ex[k], expected[k])
    assert any(src.paths[0] in m and "simulated" in m for m in caplog.messages)
