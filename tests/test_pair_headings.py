"""experiments/pair_headings.py: heading changes of training pairs, against hand-made yaw."""

import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
import pair_headings  # noqa: E402

from recon_jax.data import synthetic  # noqa: E402


def _file_with_yaw(path, yaw_deg):
    synthetic.write_recon_file(path, len(yaw_deg), image_hw=(8, 8))
    with h5py.File(path, "r+") as f:
        del f["jackal/yaw"]
        f["jackal/yaw"] = np.radians(np.asarray(yaw_deg, np.float64)).astype(np.float32)
    return path


def test_heading_changes_wrap_and_stay_inside_segments():
    yaw = np.radians([179.0, -179.0, 179.0, 0.0, 10.0, 30.0])
    # across +-180 degrees the change is 2 degrees, not 358
    np.testing.assert_allclose(pair_headings.heading_changes(yaw, [(0, 3)], 1), [2, 2], atol=1e-4)
    # two segments: no pair straddles the cut at step 3
    np.testing.assert_allclose(
        pair_headings.heading_changes(yaw, [(0, 3), (3, 6)], 2), [0, 30], atol=1e-4
    )
    assert pair_headings.heading_changes(yaw, [(0, 2)], 2).size == 0


def test_table_by_hand(tmp_path):
    # 25 degrees a step: label 1 -> 25 deg, 2 -> 50, 3 -> 75, 4 -> 100
    a = _file_with_yaw(tmp_path / "a.hdf5", [25.0 * t for t in range(8)])
    no_yaw = synthetic.write_recon_file(tmp_path / "b.hdf5", 8, image_hw=(8, 8))
    with h5py.File(no_yaw, "r+") as f:
        del f["jackal/yaw"]
    broken = tmp_path / "c.hdf5"
    broken.write_bytes(b"not an hdf5 file")
    table = pair_headings.pair_heading_table([a, no_yaw, broken], max_label=4)
    assert table["files"] == 1
    assert sorted(Path(p).name for p, _ in table["skipped"]) == ["b.hdf5", "c.hdf5"]
    rows = {tuple(r["labels"]): r for r in table["bands"]}
    assert list(rows) == [(1, 1), (2, 2), (3, 3), (1, 3), (4, 4)]
    assert rows[(1, 1)]["pairs"] == 7 and rows[(3, 3)]["pairs"] == 5
    assert rows[(1, 1)]["over_deg"] == {15: 1.0, 30: 0.0, 60: 0.0, 90: 0.0}
    assert rows[(2, 2)]["over_deg"] == {15: 1.0, 30: 1.0, 60: 0.0, 90: 0.0}
    assert rows[(3, 3)]["over_deg"] == {15: 1.0, 30: 1.0, 60: 1.0, 90: 0.0}
    assert rows[(4, 4)]["over_deg"][90] == 1.0
    # labels 1-3 together: 7 + 6 + 5 pairs, of which 6 + 5 exceed 30 degrees
    assert rows[(1, 3)]["pairs"] == 18
    assert rows[(1, 3)]["over_deg"][30] == pytest.approx(11 / 18)
    assert rows[(1, 3)]["median_deg"] == pytest.approx(50.0, abs=1e-3)


def test_cli_prints_and_writes_json(tmp_path, capsys):
    _file_with_yaw(tmp_path / "data" / "a.hdf5", [10.0 * t for t in range(12)])
    out = tmp_path / "pairs.json"
    pair_headings.main(["--data", str(tmp_path / "data"), "--max-label", "10", "--out", str(out)])
    text = capsys.readouterr().out
    assert "1 files (0 skipped)" in text and "9-10" in text
    assert out.exists()


def test_bands_clip_to_max_label():
    assert pair_headings.bands(1) == [(1, 1)]
    assert pair_headings.bands(2) == [(1, 1), (2, 2), (1, 2)]
    assert pair_headings.bands(20)[-2:] == [(4, 8), (9, 20)]
