"""`recon data stats|cache|synth` through the real CLI entry point."""

import io
import json

import numpy as np

from recon_jax.cli import main
from recon_jax.data import cache


def test_synth_then_stats_json(tmp_path, capsys):
    d = tmp_path / "ds"
    rc = main(
        [
            "data",
            "synth",
            str(d),
            "--sessions",
            "2",
            "--files-per-session",
            "2",
            "--steps",
            "10",
            "--image-size",
            "64x48",
        ]
    )
    assert rc == 0
    (d / "broken.hdf5").write_bytes(b"nope")
    capsys.readouterr()
    assert main(["data", "stats", str(d), "--json"]) == 0
    out = capsys.readouterr().out
    obj = json.loads(out)  # exactly one JSON object on stdout
    assert out.strip().count("\n") == 0
    assert set(obj) == {"files_ok", "frames", "trajectories", "sessions", "skipped"}
    # synth files collide 3 steps before the end: 4 files x 10 frames, one trajectory each
    assert obj["files_ok"] == 4 and obj["frames"] == 40 and obj["trajectories"] == 4
    assert obj["sessions"] == 2
    assert len(obj["skipped"]) == 1 and obj["skipped"][0]["file"].endswith("broken.hdf5")
    assert "unreadable or truncated" in obj["skipped"][0]["reason"]
    assert main(["data", "stats", str(d)]) == 0
    text = capsys.readouterr().out
    assert "files ok 4, skipped 1" in text and "broken.hdf5" in text


def test_stats_missing_or_empty_dir_is_one_line_exit_2(tmp_path, capsys):
    assert main(["data", "stats", str(tmp_path / "nope")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no such data directory" in err
    assert main(["data", "stats", str(tmp_path), "--json"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no .hdf5/.h5 files" in err


def test_cache_verb_writes_model_resolution_frames(tmp_path, capsys):
    d = tmp_path / "ds"
    main(
        [
            "data",
            "synth",
            str(d),
            "--sessions",
            "1",
            "--files-per-session",
            "1",
            "--steps",
            "6",
            "--image-size",
            "64x48",
        ]
    )
    assert main(["data", "cache", str(d), "--image-size", "32x24"]) == 0
    assert "cached 1 file(s) at 32x24" in capsys.readouterr().out
    (path,) = sorted(d.glob("*.hdf5"))
    arr = cache.open_cache(d, path, 6, (24, 32))
    assert arr.shape == (6, 24, 32, 3) and arr.dtype == np.uint8 and arr.any()
    assert main(["data", "cache", str(d), "--image-size", "32by24"]) == 2


def test_empty_or_unreadable_cache_is_ignored_and_rewritten(tmp_path, capsys, caplog):
    d = tmp_path / "ds"
    args = ["--sessions", "1", "--files-per-session", "1", "--steps", "6", "--image-size", "64x48"]
    assert main(["data", "synth", str(d), *args]) == 0
    (path,) = sorted(d.glob("*.hdf5"))
    assert main(["data", "cache", str(d), "--image-size", "32x24"]) == 0
    target = cache.cache_path(d, path, (24, 32))
    good = target.read_bytes()
    archive = io.BytesIO()
    np.savez(archive, frames=np.zeros((6, 24, 32, 3), np.uint8))
    bads = (
        b"",  # empty: EOFError
        good[:128],  # the header only: truncated
        b"\x93NUMPY\x01\x00" + b"\xff" * 120,  # a garbled header
        b"PK\x03\x04" + b"\0" * 60,  # a broken zip: BadZipFile
        archive.getvalue(),  # an .npz archive, not one array
    )
    for bad in bads:
        target.write_bytes(bad)
        caplog.clear()
        assert cache.open_cache(d, path, 6, (24, 32)) is None
        assert "ignoring unreadable cache" in caplog.text
        capsys.readouterr()
        assert main(["data", "cache", str(d), "--image-size", "32x24"]) == 0
        assert "cached 1 file(s) at 32x24" in capsys.readouterr().out
        assert target.read_bytes() == good
