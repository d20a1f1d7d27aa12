"""Grain pipeline: labels against the files, determinism, resume, host sharding, cache, workers."""

import collections
import os
import signal
from pathlib import Path

import h5py
import numpy as np
import pytest

from recon_jax.config import ModelConfig, TrainConfig
from recon_jax.data import cache, order, pipeline, recon_h5, relabel, source, synthetic
from recon_jax.errors import UserError

MC = ModelConfig(image_width=64, image_height=48, width=0.25)
TC = TrainConfig(batch_size=8, max_horizon=4, val_fraction=0.3)
HW = (MC.image_height, MC.image_width)


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("recon")
    # Stored at 96x128 so the pipeline really resizes to the model's 64x48.
    synthetic.write_synthetic_dataset(
        d, sessions=4, files_per_session=2, num_steps=14, image_hw=(96, 128)
    )
    return d


@pytest.fixture(scope="module")
def reference(data_dir):
    """Brute-force view of the data: command (linear, angular) -> (file, step, frames, segment)."""
    ref = {}
    for path in recon_h5.list_files(data_dir):
        idx = recon_h5.index_file(path)
        with h5py.File(path, "r", locking=False) as f:
            frames = recon_h5.read_frames(f, range(idx.num_steps), HW)
        for a, b in idx.segments:
            for t in range(a, b):
                ref[tuple(idx.commands[t].tolist())] = (str(path), t, frames, (a, b), idx.session)
    return ref


def take(it, n):
    return [next(it) for _ in range(n)]


def check_batch(batch, reference, horizon):
    """Every example equals the brute-force relabelling of its file; returns (file, t) keys."""
    b = TC.batch_size
    assert batch["obs"].shape == (b, *HW, 3) and batch["obs"].dtype == np.uint8
    assert batch["goal"].shape == (b, *HW, 3) and batch["goal"].dtype == np.uint8
    assert batch["action"].shape == (b, 2) and batch["action"].dtype == np.float32
    assert batch["distance"].shape == (b,) and batch["distance"].dtype == np.float32
    keys = []
    for i in range(b):
        path, t, frames, (a, e), session = reference[tuple(batch["action"][i].tolist())]
        d = int(batch["distance"][i])
        assert d == batch["distance"][i] and 1 <= d <= horizon and t + d < e
        np.testing.assert_array_equal(batch["obs"][i], frames[t])
        np.testing.assert_array_equal(batch["goal"][i], frames[t + d])
        keys.append((path, t, session))
    return keys


def test_train_batches_match_brute_force_relabelling(data_dir, reference):
    it = pipeline.build_iterator(data_dir, MC, TC, split="train", seed=1)
    summary = pipeline.scan_dataset(data_dir, val_fraction=TC.val_fraction)
    per_epoch = summary.train_examples // TC.batch_size
    keys = [k for batch in take(it, per_epoch) for k in check_batch(batch, reference, 4)]
    # one epoch of a shuffled permutation: no example twice, only train sessions
    assert len(set(keys)) == len(keys) == per_epoch * TC.batch_size
    val_keys = [
        k
        for batch in take(pipeline.build_iterator(data_dir, MC, TC, split="val"), 3)
        for k in check_batch(batch, reference, 4)
    ]
    assert {s for _, _, s in keys}.isdisjoint({s for _, _, s in val_keys})


def test_seed_changes_order_and_goals_change_across_epochs(data_dir):
    a = next(pipeline.build_iterator(data_dir, MC, TC, seed=0))
    b = next(pipeline.build_iterator(data_dir, MC, TC, seed=1))
    assert not np.array_equal(a["action"], b["action"])
    src, _ = pipeline.build_source(data_dir, MC, TC)
    n = len(src)
    relabel_fn = source._Relabel(src, fixed_goals=False)
    goals = {int(relabel_fn(epoch * n + 3, 3)["distance"]) for epoch in range(20)}
    assert len(goals) > 1  # train goals are redrawn each epoch


@pytest.mark.parametrize("split,host", [("train", (0, 1)), ("train", (1, 2)), ("val", (1, 2))])
def test_batches_are_the_per_example_stream(data_dir, split, host):
    """Batch-level relabelling yields, bit for bit, the per-example stream: example j of this
    host's batch b is global position p = index + (b * B + j) * count, the example
    perm_e[p mod n] of epoch e = p // n, its goal drawn from p (train) or its id (val)."""
    index, count = host
    tc = TrainConfig(batch_size=8, max_horizon=4, val_fraction=0.3, negative_fraction=0.3,
                     same_file_negatives=0.5)  # fmt: skip
    src, _ = pipeline.build_source(data_dir, MC, tc, split=split, seed=3)
    n, b = len(src), tc.batch_size // count
    orders = order.BatchOrder(n, 3, b, index, count, reshuffle=split == "train")
    per_example = source._Relabel(src, fixed_goals=split == "val")
    it = pipeline.build_iterator(data_dir, MC, tc, split=split, seed=3, process_index=index,
                                 process_count=count)  # fmt: skip
    for step in range(2 * n // b + 1):  # past two epoch boundaries
        batch = next(it)
        for j in range(b):
            p = index + (step * b + j) * count
            want = per_example(p, int(orders.permutation(p // n)[p % n]))
            for key in want:
                assert batch[key][j].dtype == np.asarray(want[key]).dtype
                np.testing.assert_array_equal(batch[key][j], want[key])


def test_val_is_a_fixed_repeating_sequence(data_dir):
    a = take(pipeline.build_iterator(data_dir, MC, TC, split="val", seed=0), 4)
    b = take(pipeline.build_iterator(data_dir, MC, TC, split="val", seed=0), 4)
    for x, y in zip(a, b, strict=True):
        for k in x:
            np.testing.assert_array_equal(x[k], y[k])
    n_val = pipeline.scan_dataset(data_dir, val_fraction=TC.val_fraction).val_examples
    stream = np.concatenate([x["action"] for x in a])
    assert 0 < n_val < len(stream)
    period = stream[:n_val]
    np.testing.assert_array_equal(stream[n_val : 2 * n_val], period[: len(stream) - n_val])


def test_state_restores_to_exactly_the_next_batch(data_dir, tmp_path):
    import grain
    import orbax.checkpoint as ocp

    it = pipeline.build_iterator(data_dir, MC, TC, seed=5)
    take(it, 3)
    mngr = ocp.CheckpointManager(tmp_path / "ckpt")
    mngr.save(3, args=ocp.args.Composite(data=grain.checkpoint.CheckpointSave(it)))
    mngr.wait_until_finished()
    expected = take(it, 2)
    fresh = pipeline.build_iterator(data_dir, MC, TC, seed=5)
    mngr.restore(3, args=ocp.args.Composite(data=grain.checkpoint.CheckpointRestore(fresh)))
    mngr.close()
    for x, y in zip(expected, take(fresh, 2), strict=True):
        for k in x:
            np.testing.assert_array_equal(x[k], y[k])


def test_host_shards_partition_the_global_batch(data_dir):
    big = TrainConfig(batch_size=16, max_horizon=4, val_fraction=0.3)
    glob = take(pipeline.build_iterator(data_dir, MC, big, seed=2), 3)
    hosts = [
        take(
            pipeline.build_iterator(data_dir, MC, big, seed=2, process_index=i, process_count=2), 3
        )
        for i in range(2)
    ]
    for step in range(3):
        assert hosts[0][step]["obs"].shape[0] == 8
        want = np.column_stack([glob[step]["action"], glob[step]["distance"]])
        got = np.column_stack(
            [
                np.concatenate([h[step]["action"] for h in hosts]),
                np.concatenate([h[step]["distance"] for h in hosts]),
            ]
        )
        assert sorted(map(tuple, want)) == sorted(map(tuple, got))


def test_cache_gives_identical_batches(data_dir, tmp_path):
    import shutil

    d = tmp_path / "copy"
    shutil.copytree(data_dir, d)
    plain = take(pipeline.build_iterator(d, MC, TC, seed=4), 2)
    written, skipped = cache.write_cache(d, HW)
    assert written == 8 and skipped == []
    src, _ = pipeline.build_source(d, MC, TC)
    assert cache.open_cache(d, src.paths[0], int(src.num_steps[0]), HW).shape == (14, *HW, 3)
    assert cache.open_cache(d, src.paths[0], int(src.num_steps[0]), (24, 32)) is None
    cached = take(pipeline.build_iterator(d, MC, TC, seed=4), 2)
    assert src._frames(0, (0,)) and src._caches[0] is not None  # the memmap is really used
    for x, y in zip(plain, cached, strict=True):
        for k in x:
            np.testing.assert_array_equal(x[k], y[k])


def test_cache_names_cannot_collide_and_a_replaced_source_is_not_read_from_it(tmp_path):
    # '/' -> '__' alone named a/b__c.hdf5 and a__b/c.hdf5 the same; the path hash keeps them
    # apart. A source replaced by another file with an OLDER mtime (cp -p, rsync -a) passed the
    # old "cache newer than source" rule; its size and mtime no longer match the stamp.
    import os

    one = synthetic.write_recon_file(tmp_path / "a" / "b__c.hdf5", 6, image_hw=HW, seed=1)
    two = synthetic.write_recon_file(tmp_path / "a__b" / "c.hdf5", 6, image_hw=HW, seed=2)
    assert cache.cache_path(tmp_path, one, HW) != cache.cache_path(tmp_path, two, HW)
    assert cache.write_cache(tmp_path, HW) == (2, [])
    with h5py.File(two, "r") as f:
        np.testing.assert_array_equal(cache.open_cache(tmp_path, two, 6, HW),
                                      recon_h5.read_frames(f, range(6), HW))  # fmt: skip
    old_ns = os.stat(one).st_mtime_ns - 10**9
    synthetic.write_recon_file(one, 6, image_hw=HW, seed=3)  # other frames ...
    os.utime(one, ns=(old_ns, old_ns))  # ... under an older mtime
    assert cache.open_cache(tmp_path, one, 6, HW) is None
    assert cache.open_cache(tmp_path, two, 6, HW) is not None  # untouched


def test_cache_in_worker_processes_writes_the_same_arrays(data_dir, tmp_path):
    import shutil

    serial, parallel = tmp_path / "serial", tmp_path / "parallel"
    shutil.copytree(data_dir, serial)
    shutil.copytree(data_dir, parallel)
    assert cache.write_cache(serial, HW) == (8, [])
    assert cache.write_cache(parallel, HW, workers=2) == (8, [])
    src, _ = pipeline.build_source(serial, MC, TC)
    for path, steps in zip(src.paths, src.num_steps, strict=True):
        rel = Path(path).relative_to(serial)
        a = cache.open_cache(serial, path, int(steps), HW)
        b = cache.open_cache(parallel, parallel / rel, int(steps), HW)
        assert a is not None and b is not None
        np.testing.assert_array_equal(a, b)
        assert a[..., 0].std() > 0  # real frames, not zeros


def _children_ignoring_sigint() -> dict[int, bool]:
    """{pid: SIGINT ignored?} for this process's live children (Linux /proc)."""
    out = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
            if int(fields[1]) == os.getpid():  # ppid
                status = (stat.parent / "status").read_text()
                ign = next(ln for ln in status.splitlines() if ln.startswith("SigIgn:"))
                out[int(stat.parent.name)] = bool(
                    int(ign.split()[1], 16) & (1 << (signal.SIGINT - 1))
                )
        except (OSError, IndexError, StopIteration):
            pass  # a process that ended meanwhile
    return out


def test_worker_process_gives_the_same_batches(data_dir):
    inproc = take(pipeline.build_iterator(data_dir, MC, TC, seed=7), 2)
    # SIGINT handled as in a terminal (an xdist worker starts with it ignored, which children
    # would inherit): grain's worker must ignore Ctrl-C itself, the trainer alone stops.
    outer = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        before = set(_children_ignoring_sigint())
        it = pipeline.build_iterator(data_dir, MC, TC, seed=7, num_workers=1)
        try:
            workers = take(it, 2)
            started = {p: ign for p, ign in _children_ignoring_sigint().items() if p not in before}
            assert started and all(started.values()), started
        finally:
            if hasattr(it, "close"):
                it.close()
    finally:
        signal.signal(signal.SIGINT, outer)
    for x, y in zip(inproc, workers, strict=True):
        for k in x:
            np.testing.assert_array_equal(x[k], y[k])


def test_negative_mining_pairs_frames_of_different_segments(data_dir, reference):
    tc = TrainConfig(batch_size=8, max_horizon=4, val_fraction=0.3, negative_fraction=0.5)
    frames_of = {}  # goal frame bytes -> segments holding that frame
    for path, t, frames, seg, _ in reference.values():
        frames_of.setdefault(frames[t].tobytes(), set()).add((path, seg))
    it = pipeline.build_iterator(data_dir, MC, tc, seed=0)
    negatives = 0
    for batch in take(it, 6):
        for i in range(tc.batch_size):
            path, t, frames, seg, _ = reference[tuple(batch["action"][i].tolist())]
            np.testing.assert_array_equal(batch["obs"][i], frames[t])
            if batch["negative"][i]:
                negatives += 1
                assert batch["distance"][i] == tc.negative_distance
                # A frame of another segment (synthetic walks all start at the same pose, so a
                # first frame may also occur in the example's own segment).
                assert frames_of[batch["goal"][i].tobytes()] - {(path, seg)}
            else:
                d = int(batch["distance"][i])
                assert 1 <= d <= tc.max_horizon
                np.testing.assert_array_equal(batch["goal"][i], frames[t + d])
    assert 12 <= negatives <= 36  # Binomial(48, 0.5): mean 24, sd 3.5


def test_negatives_from_the_examples_own_session_are_far_in_time(data_dir, reference):
    # Each session is two 14-step pieces (r00, r01), each cut at a collision 3 steps before its
    # end: usable steps 0-10 and 14-24 on the session's timeline. A negative from the example's
    # own session must be same_file_min_gap steps away on it; nearer draws are redrawn.
    def timeline_step(path, t):
        return 14 * int(Path(path).stem.rsplit("_r", 1)[1]) + t

    holders = {}  # goal frame bytes -> {(session, timeline step)}
    for path, t, frames, _, session in reference.values():
        holders.setdefault(frames[t].tobytes(), set()).add((session, timeline_step(path, t)))
    for gap in (20, 1):
        tc = TrainConfig(batch_size=8, max_horizon=4, val_fraction=0.3, negative_fraction=0.5,
                         same_file_min_gap=gap)  # fmt: skip
        apart = []  # steps between o_t and a goal frame that only o_t's session holds
        for batch in take(pipeline.build_iterator(data_dir, MC, tc, seed=1), 16):
            for i in np.flatnonzero(batch["negative"]):
                path, t, _, _, session = reference[tuple(batch["action"][i].tolist())]
                there = holders[batch["goal"][i].tobytes()]
                if all(s == session for s, _ in there):
                    apart.append(min(abs(st - timeline_step(path, t)) for _, st in there))
        if gap == 20:
            assert apart and min(apart) >= 20, apart
        else:  # without the rule, near frames of the session (the test above is not vacuous)
            assert any(d < 20 for d in apart), apart


def test_same_file_negatives_take_far_frames_of_the_examples_own_file(data_dir, reference):
    tc = TrainConfig(
        batch_size=8, max_horizon=4, val_fraction=0.3, negative_fraction=0.5,
        same_file_negatives=1.0, same_file_min_gap=6, same_file_min_m=0.0,
    )  # fmt: skip
    it = pipeline.build_iterator(data_dir, MC, tc, seed=0)
    usable = collections.defaultdict(set)  # each file's steps inside its segments
    for path, t, *_ in reference.values():
        usable[path].add(t)
    own = expected = variance = 0.0
    for batch in take(it, 20):
        for i in np.flatnonzero(batch["negative"]):
            path, t, frames, _, _ = reference[tuple(batch["action"][i].tolist())]
            assert batch["distance"][i] == tc.negative_distance
            far = [s for s in range(len(frames)) if abs(s - t) >= tc.same_file_min_gap]
            own += any(np.array_equal(batch["goal"][i], frames[s]) for s in far)
            # Else no far frame came up in SAME_FILE_TRIES uniform draws from the usable steps
            # and the other-file negative stays: P(own) = 1 - (1 - far share)^tries.
            share = np.mean([abs(s - t) >= tc.same_file_min_gap for s in usable[path]])
            p_own = 1.0 - (1.0 - share) ** relabel.SAME_FILE_TRIES
            expected, variance = expected + p_own, variance + p_own * (1.0 - p_own)
    assert expected >= 40 and abs(own - expected) <= 4 * np.sqrt(variance) + 1, (own, expected)


def test_revisit_positives_pair_the_same_place_without_an_action_target(data_dir, reference):
    tc = TrainConfig(
        batch_size=8, max_horizon=4, val_fraction=0.3, revisit_positives=1.0,
        revisit_min_gap=3, revisit_max_m=1.0, revisit_m_per_step=0.375,
    )  # fmt: skip
    positions = {}
    for path in recon_h5.list_files(data_dir):
        with h5py.File(path, "r", locking=False) as f:
            positions[str(path)] = np.asarray(f["jackal/position"][:, :2], np.float32)
    it = pipeline.build_iterator(data_dir, MC, tc, seed=0)
    revisits = plain = 0
    for batch in take(it, 6):
        for i in range(tc.batch_size):
            path, t, frames, (a, e), _ = reference[tuple(batch["action"][i].tolist())]
            if not batch["negative"][i]:  # no revisit for this step: the usual positive
                plain += 1
                np.testing.assert_array_equal(
                    batch["goal"][i], frames[t + int(batch["distance"][i])]
                )
                continue
            revisits += 1
            pos = positions[path]
            # The goal is a frame >= 3 steps away, within 1 m, labelled metres / 0.375.
            match = [
                s for s in range(len(frames))
                if abs(s - t) >= 3 and np.array_equal(batch["goal"][i], frames[s])
                and np.hypot(*(pos[s] - pos[t])) <= 1.0 + 1e-6
            ]  # fmt: skip
            assert match
            want = [np.hypot(*(pos[s] - pos[t])) / 0.375 for s in match]
            assert min(abs(batch["distance"][i] - w) for w in want) < 1e-4
    assert revisits > 0 and revisits + plain == 48


def test_goal_turns_shift_the_goal_photo_and_add_the_turns_time(data_dir, reference):
    tc = TrainConfig(batch_size=8, max_horizon=4, val_fraction=0.3, goal_turn_share=0.5,
                     goal_turn_max_deg=60.0)  # fmt: skip
    src, _ = pipeline.build_source(data_dir, MC, tc, seed=2)
    turned = 0
    for draw in range(200):
        ex = src.example(draw % len(src), draw)
        path, t, frames, _, _ = reference[tuple(ex["action"].tolist())]
        turn = relabel.goal_turn_deg(2, draw, 0.5, 60.0)
        if turn is None:
            assert not ex["negative"] and 1 <= ex["distance"] <= 4
            np.testing.assert_array_equal(ex["goal"], frames[t + int(ex["distance"])])
            continue
        turned += 1
        assert -60.0 <= turn <= 60.0 and ex["negative"]  # no action target
        d = int(round(ex["distance"] - abs(turn) / tc.goal_turn_deg_per_step))
        assert 1 <= d <= 4
        assert ex["distance"] == pytest.approx(d + abs(turn) / 28.6, abs=1e-5)
        k = round(turn * MC.image_width / 170.0)  # 64 px across 170 degrees
        np.testing.assert_array_equal(ex["goal"], relabel.shift_image(frames[t + d], k))
    assert 70 <= turned <= 130  # Binomial(200, 0.5): sd 7


def test_shift_image_by_hand():
    img = np.arange(2 * 4 * 1).reshape(2, 4, 1)  # rows [0 1 2 3], [4 5 6 7]
    assert relabel.shift_image(img, 1)[..., 0].tolist() == [[0, 0, 1, 2], [4, 4, 5, 6]]
    assert relabel.shift_image(img, -2)[..., 0].tolist() == [[2, 3, 3, 3], [6, 7, 7, 7]]
    assert relabel.shift_image(img, 0) is img
    assert relabel.shift_image(img, 9)[..., 0].tolist() == [[0, 0, 0, 0], [4, 4, 4, 4]]


@pytest.fixture(scope="module")
def twin_dir(tmp_path_factory):
    """Two folders holding the same walks, the second with inverted pictures ("another
    light"), plus one walk without a twin."""
    d = tmp_path_factory.mktemp("twins")
    synthetic.write_synthetic_dataset(d / "sunny", sessions=3, files_per_session=1, num_steps=14)
    for path in sorted((d / "sunny").glob("*.hdf5")):
        other = d / "dark" / path.name
        other.parent.mkdir(exist_ok=True)
        other.write_bytes(path.read_bytes())
        with h5py.File(other, "r+") as f:
            frames = recon_h5.read_frames(f, range(14), None)
            del f["images/rgb_left"]
            f["images/rgb_left"] = synthetic.jpeg_dataset_array(
                [synthetic.encode_jpeg(255 - fr) for fr in frames]
            )
    synthetic.write_recon_file(d / "sunny" / "jackal_2019-01-01-00-00-00_0_r00.hdf5", 14, seed=9,
                               image_hw=(48, 64), collision_at=11)  # fmt: skip
    return d


def test_twin_goals_come_from_the_same_walk_under_the_other_light(twin_dir):
    files = [recon_h5.index_file(p) for p in recon_h5.list_files(twin_dir)]
    twins = relabel.twin_files([f.path for f in files], [f.num_steps for f in files],
                               [f.positions for f in files])  # fmt: skip
    names = [Path(f.path).name for f in files]
    for i, tw in enumerate(twins):  # the twin is the same name in the other folder, or none
        assert [names[j] for j in tw] == ([names[i]] if names.count(names[i]) == 2 else [])
    tc = TrainConfig(batch_size=8, max_horizon=4, val_fraction=0.0, twin_share=0.5)
    src = source.ReconSource(twin_dir, files, HW, 4, 3, use_cache=False, twin_share=0.5)
    frames = {}
    for f in files:
        with h5py.File(f.path, "r") as h:
            frames[f.path] = recon_h5.read_frames(h, range(f.num_steps), HW)
    twinned = plain = 0
    for draw in range(300):
        ex = src.example(draw % len(src), draw)
        # Which file o_t came from: the frame that equals it (the pictures differ per folder;
        # within one, every walk starts with the same frame, so step 0 matches several files).
        d = int(ex["distance"])
        found = []
        for path, fr in frames.items():
            for t in range(len(fr) - d):
                if np.array_equal(fr[t], ex["obs"]):
                    twin = Path(path).parents[1] / ("dark" if "sunny" in path else "sunny")
                    twin_frames = frames.get(str(twin / Path(path).name))
                    own = np.array_equal(ex["goal"], fr[t + d])
                    other = twin_frames is not None and np.array_equal(
                        ex["goal"], twin_frames[t + d]
                    )
                    if own or other:
                        found.append((own, other))
        assert found, draw
        own, other = found[0]
        assert own != other  # exactly one of: its own file's frame, its twin's
        twinned += other
        plain += own
        if other:
            assert relabel.use_twin(3, draw, 0.5)
    assert 100 <= twinned <= 170 and twinned + plain == 300
    # Off by default: no twin is read.
    src0 = source.ReconSource(twin_dir, files, HW, 4, 3, use_cache=False)
    assert all(tw == () for tw in src0.twins)
    # The config reaches the source through the pipeline.
    built, _ = pipeline.build_source(twin_dir, MC, tc, seed=3, use_cache=False)
    split_names = [Path(q).name for q in built.paths]  # a session may be held out for val
    paired = sum(split_names.count(n) == 2 for n in split_names)
    assert built.twin_share == 0.5 and paired >= 2
    assert sum(len(tw) > 0 for tw in built.twins) == paired


def test_twin_share_without_any_twin_is_refused(twin_dir):
    # One light's folder alone: --twin-share would silently train on plain pairs.
    tc = TrainConfig(batch_size=8, max_horizon=4, val_fraction=0.0, twin_share=0.5)
    with pytest.raises(UserError, match=r"sunny: --twin-share 0.5: no file has a light twin"):
        pipeline.build_source(twin_dir / "sunny", MC, tc, seed=3, use_cache=False)
    built, _ = pipeline.build_source(twin_dir, MC, tc, seed=3, use_cache=False)  # both: fine
    assert any(built.twins)


def test_pick_twin_follows_use_twin_and_spreads_over_the_twins():
    twins = (4, 9, 11)
    picks = [relabel.pick_twin(7, draw, twins, 0.5) for draw in range(3000)]
    # Whether: exactly use_twin's stream; which: every twin, about equally often.
    assert [p is not None for p in picks] == [relabel.use_twin(7, d, 0.5) for d in range(3000)]
    counts = {t: picks.count(t) for t in twins}
    assert sum(counts.values()) == sum(p is not None for p in picks)
    assert all(400 <= c <= 600 for c in counts.values()), counts
    assert picks == [relabel.pick_twin(7, draw, twins, 0.5) for draw in range(3000)]
    assert picks != [relabel.pick_twin(8, draw, twins, 0.5) for draw in range(3000)]  # seeded
    assert all(relabel.pick_twin(7, d, (), 1.0) is None for d in range(50))  # no twin
    assert all(relabel.pick_twin(7, d, twins, 0.0) is None for d in range(50))  # off


def test_links_of_one_name_in_two_folders_get_their_own_caches(twin_dir, tmp_path):
    # A training folder of symlinks to two collections whose files share names (one folder per
    # light): each link's cache holds its own collection's frames.
    for light in ("sunny", "dark"):
        (tmp_path / light).mkdir()
        for path in sorted((twin_dir / light).glob("*.hdf5")):
            (tmp_path / light / path.name).symlink_to(path)
    cache.write_cache(tmp_path, HW)
    name = sorted(p.name for p in (twin_dir / "dark").glob("*.hdf5"))[0]  # in both folders
    paths = {light: tmp_path / light / name for light in ("sunny", "dark")}
    caches = {k: cache.cache_path(tmp_path, p, HW) for k, p in paths.items()}
    assert caches["sunny"] != caches["dark"] and all(c.exists() for c in caches.values())
    for path in paths.values():
        with h5py.File(path, "r") as f:
            want = recon_h5.read_frames(f, range(14), HW)
        got = cache.open_cache(tmp_path, path, 14, HW)
        np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("key", ["jackal/position", "images/rgb_left"])
def test_a_corrupt_dataset_skips_its_file_in_stats_and_cache(tmp_path, key):
    # A chunk that fails h5py's filter: `recon data stats` and `recon data cache` name the
    # file and go on with the others (both raised OSError through the whole command).
    from damaged_files import corrupt_hdf5_dataset

    paths = [
        synthetic.write_recon_file(tmp_path / f"jackal_2019-10-0{i}-12-00-00_0_r00.hdf5", 16,
                                   image_hw=(48, 64), collision_at=14, seed=i)
        for i in (1, 2, 3)
    ]  # fmt: skip
    corrupt_hdf5_dataset(paths[2], key)
    summary = pipeline.scan_dataset(tmp_path)
    assert summary.files_ok == 2
    assert [(f, r.split(" (")[0]) for f, r in summary.skipped] == [
        (str(paths[2]), f"cannot read {key}")
    ]
    written, skipped = cache.write_cache(tmp_path, (48, 64))
    assert written == 2 and len(skipped) == 1 and skipped[0][0] == str(paths[2])
    assert f"cannot read {key}" in skipped[0][1]
