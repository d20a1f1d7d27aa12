"""Random-walk collection: policy statistics, RECON layout, reader round trip, kill + resume."""

import dataclasses
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import h5py
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from recon_jax import cli
from recon_jax.sim import collect, scenes

ARGS = [
    "--worlds",
    "2",
    "--steps",
    "36",
    "--chunk-steps",
    "12",
    "--image-size",
    "64x48",
    "--seed",
    "3",
    "--no-progress",
]
N_FILES = 6


def _cli(out: Path, cache: Path, terminal: bool = False) -> subprocess.Popen:
    env = dict(
        os.environ,
        JAX_PLATFORMS="cpu",
        XLA_FLAGS="",
        JAX_COMPILATION_CACHE_DIR=str(cache),
        JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
    )
    return subprocess.Popen(
        [sys.executable, "-m", "recon_jax.cli", "collect", "--out", str(out), *ARGS],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        # as from a terminal: Ctrl-C handled (an xdist worker's children inherit it ignored)
        preexec_fn=(lambda: signal.signal(signal.SIGINT, signal.SIG_DFL)) if terminal else None,
    )


def _kill_after_first_file(proc: subprocess.Popen, out: Path, seen: list) -> None:
    while proc.poll() is None:
        files = sorted(p.name for p in out.glob("jackal_*.hdf5"))
        if files:
            proc.send_signal(signal.SIGKILL)
            break
        time.sleep(0.02)
    proc.wait()
    seen.extend(sorted(p.name for p in out.glob("jackal_*.hdf5")))


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """An uninterrupted run (in this process) and, meanwhile, a CLI run SIGKILLed after its
    first file, then restarted to completion."""
    full, resumed = tmp_path_factory.mktemp("full"), tmp_path_factory.mktemp("resumed")
    cache = tmp_path_factory.mktemp("jax_cache")
    b = _cli(resumed, cache)
    at_kill: list = []
    watcher = threading.Thread(target=_kill_after_first_file, args=(b, resumed, at_kill))
    watcher.start()
    worlds = scenes.generate_worlds(2, seed=3)
    spent: dict = {}
    t = time.perf_counter()
    collect.collect(
        full, worlds, steps=36, chunk_steps=12, seed=3, image_size=(64, 48), progress=False,
        timings=spent,
    )  # fmt: skip
    wall = time.perf_counter() - t
    watcher.join()
    c = _cli(resumed, cache)
    out = c.stdout.read().decode()
    assert c.wait() == 0, out[-2000:]
    return full, resumed, at_kill, spent, out, wall, cache


def test_timings_account_for_every_chunk(runs):
    # The three chunks of 12 steps ran with the next chunk simulated while the last one's files
    # were written (the byte-for-byte test below covers that this changes no file).
    spent, cli_out, wall = runs[3], runs[4], runs[5]
    assert spent["chunks"] == 3
    stages = ("build_s", "compile_s", "simulate_s", "write_s")
    assert set(spent) == {*stages, "chunks"}
    # No claim about speed (that is the benchmarks' business), only the invariant that the
    # stages are disjoint spans inside the call: together no more than its wall time.
    assert sum(spent[k] for k in stages) <= wall
    # the resumed CLI run reports its own (the chunks it had left) on one line
    assert "collect: " in cli_out and "for the device" in cli_out


def test_kill_and_resume_gives_identical_files(runs):
    full, resumed, at_kill = runs[:3]
    assert 1 <= len(at_kill) < N_FILES  # really interrupted mid-collection
    names = sorted(p.name for p in full.glob("jackal_*.hdf5"))
    assert len(names) == N_FILES
    assert sorted(p.name for p in resumed.glob("jackal_*.hdf5")) == names
    assert not list(resumed.glob(".*.tmp"))
    for n in names:
        assert (full / n).read_bytes() == (resumed / n).read_bytes(), n


def test_layout_and_labels(runs):
    full = runs[0]
    from PIL import Image

    sessions = set()
    for p in sorted(full.glob("jackal_*.hdf5")):
        stem = p.stem.split("_")
        assert len(stem) == 4 and stem[3] == "r00" and len(stem[1]) == 19
        sessions.add(stem[1])
        with h5py.File(p, "r", locking=False) as f:
            t = f["collision/any"].shape[0]
            assert t == 12
            for k in (
                "commands/linear_velocity",
                "commands/angular_velocity",
                "jackal/yaw",
                "jackal/linear_velocity",
                "jackal/angular_velocity",
                "collision/physical",
                "collision/stuck",
            ):
                assert f[k].shape == (t,), k
            assert f["jackal/position"].shape == (t, 3)
            img = Image.open(__import__("io").BytesIO(f["images/rgb_left"][0].tobytes()))
            assert img.size == (64, 48)
            anyc = f["collision/any"][:]
            np.testing.assert_array_equal(
                anyc, f["collision/physical"][:] | f["collision/stuck"][:]
            )
            v = f["commands/linear_velocity"][:]
            assert np.all(np.abs(v) <= 1.5 + 1e-6)
            # odometry agrees with the measured speed (0.25 s steps)
            pos = f["jackal/position"][:, :2]
            step = np.linalg.norm(np.diff(pos, axis=0), axis=1) * 4.0
            meas = np.abs(f["jackal/linear_velocity"][1:])
            assert np.all(np.abs(step - meas) < 0.35)
    assert len(sessions) == 2  # one session per world


def test_reader_reads_collected_files(runs):
    full = runs[0]
    from recon_jax.data import recon_h5

    files = recon_h5.list_files(full)
    assert len(files) == N_FILES
    for p in files:
        idx = recon_h5.index_file(p, check_images="full")
        assert idx.num_steps == 12 and idx.segments
        with h5py.File(p, "r", locking=False) as f:
            col = f["collision/any"][:]
        for a, b in idx.segments:
            assert not col[a:b].any()


def test_walk_is_time_correlated_and_batch_independent():
    keys = jax.random.split(jax.random.key(0), 8)
    ws = collect.walk_init(keys, 1.5, 2.0)
    step = jax.jit(lambda ws, k: collect.walk_step(ws, k, 1.5, 2.0))
    cmds = []
    fold = jax.jit(jax.vmap(jax.random.fold_in, in_axes=(0, None)))
    for t in range(300):
        a, ws = step(ws, fold(keys, t))
        cmds.append(np.asarray(a))
    c = np.stack(cmds)  # [T, N, 2]
    assert c[..., 0].min() >= 0 and c[..., 0].max() <= 1.5 and np.abs(c[..., 1]).max() <= 2.0
    w = c[..., 1] - c[..., 1].mean(0)
    lag1 = (w[1:] * w[:-1]).mean() / (w * w).mean()
    assert lag1 > 0.7  # commands persist (a uniform random policy has lag1 ~ 0)
    assert np.abs(c[..., 1]).mean() > 0.3  # and it turns rather than driving straight
    # world 0's commands do not depend on the batch size
    ws2 = collect.walk_init(keys[:2], 1.5, 2.0)
    a2, _ = collect.walk_step(ws2, jax.vmap(lambda k: jax.random.fold_in(k, 0))(keys[:2]), 1.5, 2.0)
    np.testing.assert_allclose(np.asarray(a2[0]), c[0, 0], atol=1e-6)


def test_spin_targets_turn_in_place_and_leave_the_default_walk_alone():
    keys = jax.random.split(jax.random.key(3), 64)
    plain = collect._draw_target(keys, 1.5, 2.0, collect.WalkConfig())
    zero = collect._draw_target(keys, 1.5, 2.0, collect.WalkConfig(spin_share=0.0))
    np.testing.assert_array_equal(np.asarray(plain), np.asarray(zero))
    cfg = collect.WalkConfig(spin_share=0.5, spin_frac=0.7)
    t = np.asarray(collect._draw_target(keys, 1.5, 2.0, cfg))
    spin = t[:, 0] == 0.0
    # About half the targets are spins at +-1.4 rad/s in both directions; the others are the
    # default walk's targets, unchanged (their own draws are not consumed by the spin's).
    assert 20 <= spin.sum() <= 44
    np.testing.assert_allclose(np.abs(t[spin, 1]), 1.4, rtol=1e-6)
    assert (t[spin, 1] > 0).any() and (t[spin, 1] < 0).any()
    np.testing.assert_array_equal(t[~spin], np.asarray(plain)[~spin])
    # Driven by the walk, a world under a spin target stays in place while its heading turns.
    ws = collect.WalkState(command=jnp.asarray(t), target=jnp.asarray(t))
    a, _ = collect.walk_step(ws, jax.random.split(jax.random.key(4), 64), 1.5, 2.0, cfg)
    a = np.asarray(a)
    # (a world may re-draw its target this step, p = 0.15, and start driving again)
    assert np.mean(a[spin, 0] < 0.2) > 0.7 and np.mean(np.abs(a[spin, 1]) > 0.8) > 0.7


@pytest.mark.parametrize(
    "argv, msg",
    [
        (["--steps", "1"], "--steps"),
        (["--steps", "10", "--spin-share", "2"], "--spin-share"),
        (["--steps", "10", "--worlds", "0"], "--worlds"),
        (["--steps", "10", "--image-size", "64by48"], "--image-size"),
        (["--steps", "10", "--split", "test"], "--split"),
        (["--steps", "10", "--family", "moon"], "--family"),
        (["--steps", "10", "--lighting", "snow"], "--lighting"),
    ],
)
def test_bad_flags_one_line(argv, msg, tmp_path, capsys):
    rc = cli.main(["collect", "--out", str(tmp_path), *argv])
    err = capsys.readouterr().err
    assert rc == 2 and msg in err and err.count("\n") == 1


def test_resume_with_other_settings_is_refused(tmp_path):
    # A folder's collection.json fixes its settings: resuming with another walk or image size
    # would mix two datasets, so it is a one-line error; the same settings pass.
    import dataclasses

    from recon_jax.errors import UserError
    from recon_jax.sim import collect as C

    base = {"seed": 1, "image_size": [64, 48], "walk": dataclasses.asdict(C.WalkConfig())}
    (tmp_path / "collection.json").write_text(json.dumps(dict(base, sessions={})))
    C._check_same_collection(tmp_path / "collection.json", dict(base, sessions={"x": 1}))
    other = dict(base, walk=dataclasses.asdict(C.WalkConfig(angular_frac=0.3)))
    with pytest.raises(UserError, match=r"other settings \(walk\); use a new --out"):
        C._check_same_collection(tmp_path / "collection.json", other)
    with pytest.raises(UserError, match=r"image_size"):
        C._check_same_collection(tmp_path / "collection.json", dict(base, image_size=[32, 32]))
    # A manifest written before spin_share existed is the default walk: resuming it passes.
    old_walk = {k: v for k, v in base["walk"].items() if not k.startswith("spin")}
    (tmp_path / "collection.json").write_text(json.dumps(dict(base, walk=old_walk, sessions={})))
    C._check_same_collection(tmp_path / "collection.json", dict(base, sessions={}))
    # One written before --lighting existed was sunny: resuming it sunny passes, varied does not.
    C._check_same_collection(tmp_path / "collection.json", dict(base, lighting="sunny"))
    with pytest.raises(UserError, match=r"other settings \(lighting\)"):
        C._check_same_collection(tmp_path / "collection.json", dict(base, lighting="varied"))
    # Another --family under the same seed: the same file names, other worlds: refused. More
    # worlds (a session the old run did not have) pass, and the old sessions are returned.
    one = {"2019-01-01-00-00-00": {"family": "farmland", "world_index": 0, "world_seed": 5}}
    (tmp_path / "collection.json").write_text(json.dumps(dict(base, sessions=one)))
    swapped = {k: dict(v, family="junkyard", world_seed=9) for k, v in one.items()}
    with pytest.raises(UserError, match=r"worlds of 1 sessions, e.g. 2019-01-01-00-00-00"):
        C._check_same_collection(tmp_path / "collection.json", dict(base, sessions=swapped))
    more = {**one, "2019-01-01-01-00-00": {"family": "junkyard", "world_index": 1,
                                           "world_seed": 9}}  # fmt: skip
    assert C._check_same_collection(tmp_path / "collection.json", dict(base, sessions=more)) == one


def test_session_names_are_unique_and_bounded():
    from types import SimpleNamespace

    from recon_jax.sim import collect as C

    names = {C.session_name(SimpleNamespace(index=[i], split=split), 0, seed)
             for i in (0, 1, C.MAX_NAMED_WORLDS - 1) for split in ("train", "heldout")
             for seed in (0, 1)}  # fmt: skip
    assert len(names) == 12
    from recon_jax.errors import UserError

    with pytest.raises(UserError, match="at most 12000 worlds"):
        C.session_name(SimpleNamespace(index=[C.MAX_NAMED_WORLDS], split="train"), 0, 0)


def test_another_lighting_drives_the_same_trajectories(runs, tmp_path):
    # `--lighting` changes only the pictures: the same seed under twilight records the same
    # poses and commands as the sunny run, in darker frames (the eval of a goal photo taken
    # before a change pairs the two: experiments/eval_distance.py --goal-data).
    from recon_jax.data import recon_h5

    full = runs[0]
    worlds = scenes.generate_worlds(2, seed=3)
    collect.collect(
        tmp_path, worlds, steps=12, chunk_steps=12, seed=3, image_size=(64, 48), progress=False,
        lighting="twilight",
    )  # fmt: skip
    assert json.loads((tmp_path / "collection.json").read_text())["lighting"] == "twilight"
    names = sorted(p.name for p in tmp_path.glob("jackal_*.hdf5"))
    assert len(names) == 2
    for n in names:
        with h5py.File(full / n) as a, h5py.File(tmp_path / n) as b:
            for key in ("jackal/position", "jackal/yaw", "commands/linear_velocity"):
                np.testing.assert_array_equal(a[key][:], b[key][:])
            sunny = recon_h5.read_frames(a, range(12), (48, 64)).astype(float)
            dusk = recon_h5.read_frames(b, range(12), (48, 64)).astype(float)
        assert dusk.mean() < 0.75 * sunny.mean()


def test_the_walk_restarts_from_rest_after_a_back_up():
    import jax.numpy as jnp

    from recon_jax.sim import collect as C

    ws = C.WalkState(command=jnp.array([[1.4, 0.5], [1.4, 0.5]]),
                     target=jnp.array([[1.5, 0.2], [1.5, 0.2]]))  # fmt: skip
    drawn = C.WalkState(command=jnp.full((2, 2), 9.0), target=jnp.full((2, 2), 7.0))
    out = C.restart_after_backup(ws, drawn, jnp.array([True, False]))
    np.testing.assert_array_equal(out.command, [[0.0, 0.0], [9.0, 9.0]])  # world 0 backing
    np.testing.assert_allclose(out.target, [[1.5, 0.2], [7.0, 7.0]], rtol=1e-6)
    # The first walk step after it starts from rest: theta * target plus noise, far below 1.5.
    cfg = C.WalkConfig(switch_prob=0.0, sigma_linear=0.0, sigma_angular=0.0)
    keys = jax.random.split(jax.random.key(0), 2)
    cmd, _ = C.walk_step(out, keys, 1.5, 2.0, cfg)
    np.testing.assert_allclose(cmd[0], cfg.theta * np.array([1.5, 0.2]), rtol=1e-6)


def test_resume_without_collection_json_checks_the_kept_files(runs, tmp_path):
    # With collection.json lost, the files a rerun would keep are checked from their own
    # metadata: the same settings resume (nothing to simulate here), another frame size or
    # another family under the same file names is refused in one line, before any work.
    import shutil

    from recon_jax.errors import UserError

    full = runs[0]
    kept = sorted(full.glob("jackal_*_0_r00.hdf5"))
    assert len(kept) == 2
    for p in kept:
        shutil.copy(p, tmp_path / p.name)
        with h5py.File(p) as f:  # new files record the walk and lighting they were made with
            assert f.attrs["lighting"] == "sunny"
            assert json.loads(f.attrs["walk"]) == json.loads(
                json.dumps(dataclasses.asdict(collect.WalkConfig()))
            )
    kw = dict(steps=12, chunk_steps=12, seed=3, progress=False)
    worlds = scenes.generate_worlds(2, seed=3)
    paths = collect.collect(tmp_path, worlds, image_size=(64, 48), **kw)
    assert sorted(paths) == sorted(tmp_path / p.name for p in kept)
    assert (tmp_path / "collection.json").exists()
    (tmp_path / "collection.json").unlink()
    with pytest.raises(
        UserError, match=r"_0_r00.hdf5: collected with other settings \(frames 64x48 != 32x24\)"
    ):
        collect.collect(tmp_path, worlds, image_size=(32, 24), **kw)
    assert not (tmp_path / "collection.json").exists()  # refused before writing anything
    other = scenes.generate_worlds(2, family="junkyard", seed=3)
    assert list(other.family) != list(worlds.family)
    with pytest.raises(UserError, match=r"family '.*' != 'junkyard'"):
        collect.collect(tmp_path, other, image_size=(64, 48), **kw)
    with pytest.raises(UserError, match=r"other settings \(lighting 'sunny' != 'twilight'\)"):
        collect.collect(tmp_path, worlds, image_size=(64, 48), lighting="twilight", **kw)
    # A damaged file is named, not a traceback.
    (tmp_path / kept[0].name).write_bytes(b"not hdf5")
    with pytest.raises(UserError, match=r"_0_r00.hdf5: unreadable .* no collection.json"):
        collect.collect(tmp_path, worlds, image_size=(64, 48), **kw)


def test_ctrl_c_keeps_the_written_files_and_prints_one_line(runs, tmp_path):
    # SIGINT with the next chunk on the device: exit 130, one line saying how to resume, and
    # no traceback (a normal exit tore the renderer down under the running chunk: MJX's
    # callback raised KeyError and JAX's exit handlers printed three tracebacks). The files
    # left are whole and those of the uninterrupted run.
    full, cache = runs[0], runs[-1]
    proc = _cli(tmp_path, cache, terminal=True)
    while proc.poll() is None and not list(tmp_path.glob("jackal_*.hdf5")):
        time.sleep(0.02)
    proc.send_signal(signal.SIGINT)
    out = proc.communicate(timeout=120)[0].decode()
    lines = [ln for ln in out.splitlines() if not ln.startswith("Warp CUDA warning")]
    kept = sorted(tmp_path.glob("jackal_*.hdf5"))
    assert proc.returncode == 130, out
    assert lines == [f"recon collect: interrupted; {len(kept)} file(s) in {tmp_path}; rerun the "
                     "same command to resume"], out  # fmt: skip
    assert 1 <= len(kept) < N_FILES
    for p in kept:
        assert p.read_bytes() == (full / p.name).read_bytes(), p.name
