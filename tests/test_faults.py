"""`recon train` survives faults: a SIGKILL at a random moment, and a non-finite loss.

(a) A run SIGKILLed after its first checkpoint and restarted with the same command ends with the
    parameters of an uninterrupted run, and its metrics.csv has every step once (with the same
    losses). tests/test_train.py covers the in-process SIGTERM path; this is a real SIGKILL.
(b) Data whose commands are huge but finite (the reader only rejects non-finite ones) overflow the
    loss to inf on the first step: training stops with one stderr line naming the last good
    checkpoint, which is kept and loads. tests/test_train.py covers the library-level NaN guard
    with an in-memory iterator; this goes through files and the CLI. The collect SIGKILL case is
    tests/test_sim_collect.py::test_kill_and_resume_gives_identical_files.

All runs are subprocesses sharing one persistent compilation cache, so only the first compiles.
"""

import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import time

import h5py
import jax
import numpy as np
import pytest
from flax import nnx

from recon_jax import checkpoint as ckpt
from recon_jax.data import synthetic

STEPS = 12


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("faults")
    data = root / "data"
    synthetic.write_synthetic_dataset(
        data, sessions=2, files_per_session=1, num_steps=24, image_hw=(32, 32)
    )
    config = root / "config.json"
    config.write_text(
        json.dumps({"train": {"val_every": 0, "checkpoint_every": 2, "log_every": 1}})
    )
    env = dict(
        os.environ,
        JAX_PLATFORMS="cpu",
        XLA_FLAGS="",
        JAX_COMPILATION_CACHE_DIR=str(root / "jax_cache"),
        JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
        JAX_DISABLE_MOST_OPTIMIZATIONS="1",  # compile time dominates at this size
    )
    return root, data, config, env


def _argv(data, workdir, config, steps=STEPS):
    return [sys.executable, "-m", "recon_jax.cli", "train", "--data", str(data),
            "--workdir", str(workdir), "--config", str(config), "--steps", str(steps),
            "--batch-size", "4", "--image-size", "32x32", "--width", "0.25", "--blocks", "4",
            "--seed", "0", "--no-progress"]  # fmt: skip


def _train(setup, workdir, data=None, steps=STEPS) -> subprocess.CompletedProcess:
    root, good, config, env = setup
    argv = _argv(data or good, workdir, config, steps)
    return subprocess.run(argv, env=env, capture_output=True, text=True, timeout=600)


def _params(workdir):
    model, _ = ckpt.load_model(workdir)
    return jax.device_get(jax.tree.leaves(nnx.state(model, nnx.Param)))


def _rows(workdir):
    with (workdir / "metrics.csv").open() as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def straight(setup):
    workdir = setup[0] / "straight"
    res = _train(setup, workdir)
    assert res.returncode == 0, res.stderr[-3000:]
    return workdir


def test_sigkill_then_rerun_matches_uninterrupted(setup, straight):
    root, data, config, env = setup
    workdir = root / "killed"
    proc = subprocess.Popen(
        _argv(data, workdir, config),
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    ckdir = ckpt.checkpoints_dir(workdir)
    delay = float(np.random.default_rng().uniform(0.0, 0.3))  # a random moment after step 2
    try:
        deadline = time.monotonic() + 300
        while not (ckdir / "2").is_dir() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(delay)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait()
    assert proc.returncode == -signal.SIGKILL, (delay, proc.stderr.read()[-3000:])
    at_kill = ckpt.latest_step(workdir)
    assert at_kill is not None and 2 <= at_kill < STEPS, at_kill

    res = _train(setup, workdir)  # the same command again
    assert res.returncode == 0, res.stderr[-3000:]
    assert f"resumed from {ckdir}/{at_kill}" in res.stdout
    assert ckpt.latest_step(workdir) == STEPS
    for a, b in zip(_params(straight), _params(workdir), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)

    rows, ref = _rows(workdir), _rows(straight)
    assert [int(r["step"]) for r in rows] == list(range(1, STEPS + 1))  # each step once
    assert [int(r["step"]) for r in ref] == list(range(1, STEPS + 1))
    np.testing.assert_allclose(
        [float(r["loss"]) for r in rows], [float(r["loss"]) for r in ref], rtol=1e-5
    )


def test_nonfinite_loss_stops_and_keeps_the_last_good_checkpoint(setup, straight):
    root, data, _, _ = setup
    workdir = root / "nan"
    shutil.copytree(straight, workdir)
    bad = root / "huge_commands"
    shutil.copytree(data, bad)
    for path in bad.glob("*.hdf5"):
        with h5py.File(path, "r+") as f:
            f["commands/linear_velocity"][...] = f["commands/linear_velocity"][...] * 1e30
    res = _train(setup, workdir, data=bad, steps=STEPS + 4)
    ckdir = ckpt.checkpoints_dir(workdir)
    assert res.returncode == 2, res.stderr[-3000:]
    assert "Traceback" not in res.stdout + res.stderr
    assert res.stderr.splitlines() == [
        f"recon train: error: non-finite loss at step {STEPS + 1}; "
        f"last good checkpoint is step {STEPS} in {ckdir}"
    ]
    assert ckpt.latest_step(workdir) == STEPS
    for a, b in zip(_params(straight), _params(workdir), strict=True):
        np.testing.assert_array_equal(a, b)  # kept as it was and loadable
    assert [int(r["step"]) for r in _rows(workdir)] == list(range(1, STEPS + 1))
