"""Relabelling index math, collision cuts and the session split, against brute force."""

import collections
from pathlib import Path

import numpy as np
import pytest

from recon_jax.data import order, recon_h5, relabel
from recon_jax.data.split import session_unit, split_sessions


def brute_examples(lengths):
    """[(segment, t)] in flat-id order: every step with a later step in its segment."""
    return [(s, t) for s, n in enumerate(lengths) for t in range(n - 1)]


def brute_pairs(lengths, horizon):
    return {
        (s, t, g)
        for s, n in enumerate(lengths)
        for t in range(n)
        for g in range(t + 1, n)
        if g - t <= horizon
    }


@pytest.mark.parametrize("lengths", [[2], [5, 1, 3, 0, 7], [30, 2, 2, 11]])
def test_locate_matches_enumeration(lengths):
    cum = relabel.example_offsets(lengths)
    expected = brute_examples(lengths)
    assert cum[-1] == len(expected)
    seg, t = relabel.locate(np.arange(cum[-1]), cum)
    assert list(zip(seg.tolist(), t.tolist(), strict=True)) == expected
    with pytest.raises(IndexError):
        relabel.locate([cum[-1]], cum)


def test_goal_count_hand_values():
    # L = 10, H = 3: t = 0..6 have 3 goals, t = 7 has 2, t = 8 has 1.
    assert relabel.goal_count(10, np.arange(9), 3).tolist() == [3] * 7 + [2, 1]


def test_relabel_covers_exactly_the_admissible_pairs():
    lengths, horizon = [6, 2, 9], 4
    cum = relabel.example_offsets(lengths)
    ids = np.tile(np.arange(cum[-1]), 400)
    draws = np.arange(len(ids))  # stream positions: fresh goals each pass
    seg, t, g = relabel.relabel(ids, draws, lengths, horizon, seed=3)
    got = set(zip(seg.tolist(), t.tolist(), g.tolist(), strict=True))
    assert got == brute_pairs(lengths, horizon)


@pytest.mark.parametrize("seed", [0, 3, 2**63 + 5, -1])
def test_scalar_relabeler_matches_vectorised(seed):
    lengths, horizon = [6, 2, 9, 1, 40], 7
    one = relabel.ScalarRelabeler(lengths, horizon, seed)
    cum = relabel.example_offsets(lengths)
    rng = np.random.default_rng(0)
    ids = rng.integers(0, cum[-1], 500)
    draws = rng.integers(0, 2**62, 500)
    seg, t, g = relabel.relabel(ids, draws, lengths, horizon, seed)
    got = [one(int(i), int(d)) for i, d in zip(ids, draws, strict=True)]
    assert got == list(zip(seg.tolist(), t.tolist(), g.tolist(), strict=True))
    assert all(isinstance(v, int) for v in got[0])
    assert relabel._mix64(12345) == int(relabel.splitmix64(np.uint64(12345)))
    with pytest.raises(IndexError):
        one(int(cum[-1]), 0)


@pytest.mark.parametrize("n,batch,count", [(10, 3, 1), (10, 4, 2), (7, 16, 1), (5, 2, 3)])
def test_batch_order_reads_every_example_once_per_epoch(n, batch, count):
    hosts = [order.BatchOrder(n, 5, batch, i, count) for i in range(count)]
    steps = 4 * n // (batch * count) + 2
    # Interleaving the hosts' batches gives the global stream, position by position.
    stream = np.zeros(steps * batch * count, np.int64)
    for i, h in enumerate(hosts):
        for b in range(steps):
            got = h[b]
            assert got["ids"].dtype == np.int64 and got["ids"].shape == (batch,)
            want = i + (b * batch + np.arange(batch)) * count
            np.testing.assert_array_equal(got["positions"], want)
            stream[got["positions"]] = got["ids"]
    epochs = [stream[e * n : (e + 1) * n] for e in range(len(stream) // n)]
    assert all(sorted(e.tolist()) == list(range(n)) for e in epochs)  # a permutation each
    assert any(not np.array_equal(epochs[0], e) for e in epochs[1:])  # reshuffled
    fixed = order.BatchOrder(n, 5, batch, reshuffle=False)
    np.testing.assert_array_equal(fixed.permutation(0), fixed.permutation(3))
    other_seed = order.BatchOrder(n, 6, batch)
    assert not np.array_equal(other_seed.permutation(0), hosts[0].permutation(0))
    # Deterministic: a fresh copy (as grain's workers get, without the cache) reads the same.
    again = order.BatchOrder(n, 5, batch, 0, count)
    assert hosts[0].__getstate__()["_perms"] == {}
    np.testing.assert_array_equal(again[1]["ids"], hosts[0][1]["ids"])


def test_goal_offset_uniform_and_deterministic():
    n = 7
    off = relabel.goal_offset(11, np.arange(70_000), np.full(70_000, n))
    counts = collections.Counter(off.tolist())
    assert set(counts) == set(range(1, n + 1))
    # 10k expected per value; binomial sd ~ 93, allow 5 sd.
    assert all(abs(c - 10_000) < 470 for c in counts.values())
    again = relabel.goal_offset(11, np.arange(70_000), np.full(70_000, n))
    assert np.array_equal(off, again)
    other = relabel.goal_offset(12, np.arange(70_000), np.full(70_000, n))
    assert np.mean(off == other) < 0.25  # a different seed gives an unrelated draw (1/7 agree)


def test_fixed_draw_gives_fixed_goal():
    # The goal depends on (example, draw) alone: not on where the pair sits in the batch nor on
    # what else is in it; and other draws give other goals.
    lengths = [12]
    _, _, g1 = relabel.relabel([4, 4, 4], [9, 9, 9], lengths, 5, seed=0)
    assert len(set(g1.tolist())) == 1
    _, _, mixed = relabel.relabel([1, 4, 7], [3, 9, 5], lengths, 5, seed=0)
    assert mixed[1] == g1[0]
    _, _, alone = relabel.relabel([7], [5], lengths, 5, seed=0)
    assert alone[0] == mixed[2]
    _, _, draws = relabel.relabel([4] * 32, list(range(32)), lengths, 5, seed=0)
    assert len(set(draws.tolist())) > 1


def test_collision_segments_hand_computed():
    c = np.array([0, 0, 0, 1, 1, 0, 0, 0, 0, 1, 0, 0], bool)
    lin = np.array([1, 1, 1, -1, -1, -0.3, -0.2, 1, 1, -1, 1, 1], float)
    # steps 5, 6 back up after the collision at 3-4: dropped; the run restarts at 7.
    assert recon_h5.collision_segments(c, lin) == [(0, 3), (7, 9), (10, 12)]
    # without the back-up rule: plain runs of non-collision steps.
    assert recon_h5.collision_segments(c) == [(0, 3), (5, 9), (10, 12)]
    # single steps are dropped.
    assert recon_h5.collision_segments(np.array([0, 1, 0, 0, 1, 0], bool)) == [(2, 4)]
    assert recon_h5.collision_segments(np.ones(4, bool)) == []


def test_session_names():
    assert recon_h5.session_of("/x/jackal_2019-08-27-16-42-55_9_r00.hdf5") == (
        "2019-08-27-16-42-55",
        True,
    )
    assert recon_h5.session_of("a/b/my_robot_log.hdf5") == ("my_robot_log", False)


def test_split_by_session_invariants():
    sessions = [f"2019-09-{d:02d}-10-00-{s:02d}" for d in range(1, 29) for s in range(40)]
    train, val = split_sessions(sessions, 0.1)
    assert set(train).isdisjoint(val) and set(train) | set(val) == set(sessions)
    assert 0.07 < len(val) / len(sessions) < 0.13
    assert set(val) == {s for s in sessions if session_unit(s) < 0.1}
    # deterministic and stable: order does not matter; a new session moves no other one.
    assert split_sessions(reversed(sessions), 0.1) == (train, val)
    train2, val2 = split_sessions([*sessions, "new-session"], 0.1)
    assert set(val2) - {"new-session"} == set(val)


def test_split_small_cases():
    assert split_sessions(["only"], 0.5) == (["only"], [])
    for pair in (["a", "b"], ["x", "y"], ["s1", "s2"]):
        for frac in (0.01, 0.99):
            train, val = split_sessions(pair, frac)
            assert len(train) == 1 and len(val) == 1
        # 0: nothing held out (training without validation keeps every session)
        assert split_sessions(pair, 0.0) == (sorted(pair), [])


def test_negative_goals_come_from_other_segments_at_the_asked_rate():
    seg_len = np.array([5, 30, 1, 14, 50], np.int64)
    assert relabel.negative_goal(0, 7, 1, seg_len, 0.0) is None
    n, fraction = 20_000, 0.3
    picks = [relabel.negative_goal(3, d, d % 5, seg_len, fraction) for d in range(n)]
    negs = [(d % 5, p) for d, p in enumerate(picks) if p is not None]
    # Binomial(20000, 0.3): sd 65 examples; 4.4 sd.
    assert abs(len(negs) - fraction * n) < 290
    for own, (seg, step) in negs:
        assert seg != own and 0 <= step < seg_len[seg]
    # From segment 1, a goal frame is uniform over the 70 frames of the others: per segment
    # counts follow their lengths (chi-square, 3 dof, p = 0.001 critical value 16.3).
    from_1 = np.array([seg for own, (seg, _) in negs if own == 1])
    counts = np.bincount(from_1, minlength=5)[[0, 2, 3, 4]]
    expected = len(from_1) * np.array([5, 1, 14, 50]) / 70
    assert np.sum((counts - expected) ** 2 / expected) < 16.3
    # A pure function of (seed, draw): the same again, another seed differs.
    assert picks == [relabel.negative_goal(3, d, d % 5, seg_len, fraction) for d in range(n)]
    assert picks != [relabel.negative_goal(4, d, d % 5, seg_len, fraction) for d in range(n)]


def test_same_file_negatives_are_far_in_time_and_space():
    frames = np.arange(100, dtype=np.int64)
    positions = np.stack([0.1 * frames, np.zeros(100)], -1).astype(np.float32)  # 0.1 m a step
    for draw in range(200):
        t = draw % 100
        g = relabel.same_file_negative(5, draw, t, frames, positions, min_gap=10, min_m=4.0)
        if g is None:  # 8 tries can miss (from t = 50 only 20 of 100 frames are >= 4 m away)
            continue
        assert g in frames and abs(g - t) >= 40  # 4 m at 0.1 m a step: the space rule binds
        assert g == relabel.same_file_negative(5, draw, t, frames, positions, 10, 4.0)
    # Without odometry only the time gap applies.
    got = [relabel.same_file_negative(1, d, 0, frames, None, 10, 4.0) for d in range(50)]
    assert all(g is not None and g >= 10 for g in got)
    assert len(set(got)) > 20  # spread over the file, not one frame
    # No frame far enough: None (the caller keeps the other-file negative).
    assert relabel.same_file_negative(0, 3, 15, np.arange(30), None, 40, 0.0) is None
    # Frames without odometry (NaN, rosbag.py) are never taken: their distance is unknown.
    # Odd frames NaN: every pick is an even frame; with t's own position NaN, no pick at all.
    holes = positions.copy()
    holes[1::2] = np.nan
    picks = [relabel.same_file_negative(5, d, 0, frames, holes, 10, 4.0) for d in range(200)]
    assert {g % 2 for g in picks if g is not None} == {0}
    assert sum(g is not None for g in picks) > 100  # half the far frames remain
    assert all(
        relabel.same_file_negative(5, d, 1, frames, holes, 10, 4.0) is None for d in range(50)
    )
    # With the distance test off (min_m 0) unknown positions do not matter: odd frames return.
    picks = [relabel.same_file_negative(5, d, 0, frames, holes, 10, 0.0) for d in range(200)]
    assert {g % 2 for g in picks if g is not None} == {0, 1}
    share = np.mean([relabel.is_same_file_negative(2, d, 0.25) for d in range(20_000)])
    assert abs(share - 0.25) < 0.013  # Binomial sd 0.003
    assert not any(relabel.is_same_file_negative(2, d, 0.0) for d in range(100))


def test_revisit_goals_are_the_same_place_at_another_time():
    # A path that comes back: steps 0-9 out along x, 10-19 back; positions 0.5 m apart.
    x = np.concatenate([np.arange(10), np.arange(9, -1, -1)]) * 0.5
    positions = np.stack([x, np.zeros_like(x)], 1).astype(np.float32)
    frames = np.arange(20)
    seen = set()
    for draw in range(400):
        got = relabel.revisit_goal(3, draw, 4, frames, positions, 1.0, 3, 1.0)
        assert got is not None  # share 1: every draw is a revisit when one exists
        g, metres = got
        # By hand: the steps >= 3 away from t = 4 (x = 2.0) within 1 m are 13-17 on the way
        # back (x = 3.0 ... 1.0); steps 1 and 7 are 1.5 m away, step 6 is 1 m away at gap 2.
        assert g in (13, 14, 15, 16, 17) and metres == pytest.approx(abs(x[g] - 2.0))
        assert got == relabel.revisit_goal(3, draw, 4, frames, positions, 1.0, 3, 1.0)
        seen.add(g)
    assert seen == {13, 14, 15, 16, 17}  # uniform over the candidates: all are drawn
    share = np.mean([relabel.revisit_goal(1, d, 4, frames, positions, 0.3, 3, 1.0) is not None
                     for d in range(5000)])  # fmt: skip
    assert 0.27 < share < 0.33
    # No candidate, no positions or share 0: None.
    assert relabel.revisit_goal(0, 1, 0, frames[:4], positions, 1.0, 3, 1.0) is None
    assert relabel.revisit_goal(0, 1, 4, frames, None, 1.0, 3, 1.0) is None
    assert relabel.revisit_goal(0, 1, 4, frames, positions, 0.0, 3, 1.0) is None


def test_session_timeline_puts_pieces_back_to_back_and_twins_together():
    paths = [
        "sunny/jackal_2019-08-02-16-23-30_0_r01.hdf5",
        "sunny/jackal_2019-08-02-16-23-30_0_r00.hdf5",
        "dusk/jackal_2019-08-02-16-23-30_0_r00.hdf5",  # light twin of the file above
        "sunny/jackal_2019-08-02-16-23-30_1_r00.hdf5",  # another chunk: its own timeline
        "mine/run_a.hdf5",
        "mine/run_b.hdf5",
    ]
    timeline, offset = relabel.session_timeline(paths, [7, 30, 30, 12, 5, 9])
    assert timeline[0] == timeline[1] == timeline[2]
    assert len({int(timeline[i]) for i in (0, 3, 4, 5)}) == 4
    # By hand: r00 holds steps 0-29 of the session, r01 starts at 30; twins at the same offset.
    assert offset.tolist() == [30, 0, 0, 0, 0, 0]
    # Another attempt redraws the frame, not the decision: 0 is the first draw.
    seg_len = np.array([5, 30, 14], np.int64)
    for d in range(300):
        first = relabel.negative_goal(3, d, 1, seg_len, 0.4)
        assert first == relabel.negative_goal(3, d, 1, seg_len, 0.4, attempt=0)
        again = [relabel.negative_goal(3, d, 1, seg_len, 0.4, attempt=a) for a in range(1, 4)]
        assert all((g is None) == (first is None) for g in again)
        assert all(g is None or g[0] != 1 for g in again)


def test_release_drives_join_the_chunks_of_one_drive():
    # The release stamps chunk k of a drive with its own start, k minutes after the drive's
    # (names from the public trajectory lists): 15:34:51 less 15 minutes is 15:19:51, and so on.
    stems = [
        "jackal_2019-12-19-15-34-51_15_r01",
        "jackal_2019-12-19-15-35-51_16_r00",
        "jackal_2019-12-19-15-37-51_18_r02",
        "jackal_2019-12-19-15-38-52_19_r00",  # split a second late: still the same drive
        "jackal_2019-09-12-15-24-34_31_r02",
        "jackal_2019-09-12-15-32-34_39_r01",
        "jackal_2019-12-19-10-33-31_1_r00",
        "jackal_2019-12-19-10-33-31_1_r05",
        "jackal_2030-01-01-00-00-00_0_r00",  # the simulator: one stamp, chunks 0, 1, 2
        "jackal_2030-01-01-00-00-00_1_r00",
        "jackal_2030-01-01-00-00-00_2_r00",
        "my_robot_log",
    ]
    drives = recon_h5.release_drives(stems)
    assert drives == {
        **dict.fromkeys(stems[:4], "2019-12-19-15-19-51"),
        **dict.fromkeys(stems[4:6], "2019-09-12-14-53-34"),
        **dict.fromkeys(stems[6:8], "2019-12-19-10-32-31"),
    }
    # Starts 3 s apart are two drives.
    two = recon_h5.release_drives(
        ["jackal_2019-12-19-15-00-00_0_r00", "jackal_2019-12-19-15-01-03_1_r00"]
    )
    assert len(set(two.values())) == 2


def test_release_chunks_share_a_timeline_in_chunk_order():
    paths = [
        "a/jackal_2019-12-19-15-35-51_16_r00.hdf5",
        "a/jackal_2019-12-19-15-34-51_15_r01.hdf5",
        "a/jackal_2019-12-19-15-34-51_15_r00.hdf5",
        "a/jackal_2019-12-19-16-00-00_0_r00.hdf5",  # another drive
    ]
    timeline, offset = relabel.session_timeline(paths, [10, 7, 20, 5])
    assert timeline[0] == timeline[1] == timeline[2] != timeline[3]
    # By hand: chunk 15 r00 (20 steps) then r01 (7), then chunk 16 from step 27.
    assert offset.tolist() == [27, 20, 0, 0]


def test_the_split_keeps_a_drives_chunks_on_one_side(tmp_path):
    from recon_jax.data import pipeline, synthetic

    drive = [f"jackal_2019-12-19-15-{34 + k}-51_{15 + k}_r00.hdf5" for k in range(6)]
    others = [f"jackal_2019-12-{d}-10-00-00_0_r00.hdf5" for d in (20, 21, 22, 23)]
    for i, name in enumerate(drive + others):
        synthetic.write_recon_file(tmp_path / name, 12, image_hw=(16, 16), collision_at=9, seed=i)
    summary, good, val = pipeline._scan(
        tmp_path, val_fraction=0.4, image_hw=None, check_images="quick"
    )
    assert summary.sessions == 5
    side = {Path(f.path).name: f.session in val for f in good}
    assert len({side[n] for n in drive}) == 1, side
