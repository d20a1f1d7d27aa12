"""Train step (sharded == single device, overfits), loop (resume, SIGTERM, SIGINT, NaN), CLI."""

import csv
import dataclasses
import json
import os
import signal

import grain
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from recon_jax import checkpoint as ckpt
from recon_jax import cli
from recon_jax import train as train_lib
from recon_jax import train_state as ts
from recon_jax.config import ModelConfig, TrainConfig
from recon_jax.data import synthetic
from recon_jax.errors import UserError

# blocks=4 (2026-12-25): a third of the 13-block model's compile time, the same layer types.
# Figures this file's comments quote as measured before that date came from the 13-block
# model; its assertions were rerun with 4 blocks and pass.
MODEL = ModelConfig(image_width=32, image_height=32, width=0.25, blocks=4)
B = 8


def random_batch(seed, b=B, hw=(32, 32)):
    rng = np.random.default_rng(seed)
    return {
        "obs": rng.integers(0, 256, (b, *hw, 3), dtype=np.uint8),
        "goal": rng.integers(0, 256, (b, *hw, 3), dtype=np.uint8),
        "action": rng.normal(0, 0.5, (b, 2)).astype(np.float32),
        "distance": rng.integers(0, 20, b).astype(np.float32),
        # as ReconSource makes them; all False = every example has an action target
        "negative": np.zeros(b, np.bool_),
    }


def fake_iterator_fn(batches):
    """An in-memory grain iterator (checkpointable) cycling over the given batches."""
    return lambda split, seed: iter(grain.MapDataset.source(batches).repeat().to_iter_dataset())


@pytest.fixture(autouse=True, scope="module")
def _fast_compile():
    # XLA:CPU compiles of the two MobileNets dominate these tests; skipping most optimisations
    # halves them (measured 22 s -> 10 s per step function) and costs little at these sizes.
    old = jax.config.read("jax_disable_most_optimizations")
    jax.config.update("jax_disable_most_optimizations", True)
    yield
    jax.config.update("jax_disable_most_optimizations", old)


def params_of(state):
    return jax.device_get(jax.tree.leaves((state.params, state.batch_stats)))


@pytest.fixture
def terminal_sigint():
    """SIGINT handled as in a terminal (Python's KeyboardInterrupt): a pytest-xdist worker
    starts with it ignored, which _StopFlag rightly keeps ignored."""
    before = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, before)


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("recon_data")
    synthetic.write_synthetic_dataset(d, sessions=3, files_per_session=1, num_steps=24)
    return d


# SGD for the equivalence test: Adam's first steps are ~lr * sign(grad), so parameters with a
# ~0 gradient flip direction on reduction-order noise (measured: 9 of 461k after one step, 20%
# off by > 1e-6 after two), which would hide real differences. SGD keeps errors proportional.
LR = 1e-7  # gradient norms at init are ~2e4; larger steps make SGD unstable


def sgd_recording_grads(lr):
    """optax.sgd(lr) (the same update, -lr * g) whose state is the gradient of the last step, so
    a test reads each step's gradient out of the compiled train step itself (no second compile)."""
    return optax.GradientTransformation(
        lambda params: jax.tree.map(jnp.zeros_like, params),
        lambda grads, state, params=None: (jax.tree.map(lambda g: -lr * g, grads), grads),
    )


SGD = sgd_recording_grads(LR)
_SGD_STEPS: dict = {}


def sgd_step(mesh):
    """The train step with SGD, compiled once per mesh for the whole session."""
    if mesh not in _SGD_STEPS:
        _SGD_STEPS[mesh] = ts.make_train_step(TrainConfig(batch_size=B), mesh, tx=SGD)
    return _SGD_STEPS[mesh]


def run_sgd_steps(mesh, batches):
    """(final state, per-step host metrics); metrics[i]["grads"]: leaves of step i's gradient."""
    state = ts.init_train_state(MODEL, TrainConfig(batch_size=B), tx=SGD)
    if mesh is not None:
        state = ts.replicate_state(state, mesh)
    metrics = []
    for b in batches:
        state, m = sgd_step(mesh)(state, b if mesh is None else ts.global_batch(b, mesh), 1.0)
        grads = [np.array(g) for g in jax.device_get(jax.tree.leaves(state.opt_state))]  # copies
        metrics.append(dict(jax.device_get(m), grads=grads))
    return state, metrics


def rel_l1(ref, got):
    """sum |got - ref| / sum |ref| over lists of arrays (one number for a whole gradient)."""
    num = sum(np.abs(np.float64(a) - b).sum() for a, b in zip(ref, got, strict=True))
    return num / sum(np.abs(np.float64(a)).sum() for a in ref)


def assert_updates_close(p0, pa, pb, tol=1e-3, elementwise=True):
    """Leaf lists: the total change since p0 agrees, sum |da - db| / sum |da| < tol, and
    (params) elementwise within rtol 1e-4 / atol 5e-5 (measured max 1.3e-5)."""
    num = sum(np.abs(x - y).sum() for x, y in zip(pa, pb, strict=True))
    den = sum(np.abs(x - x0).sum() for x0, x in zip(p0, pa, strict=True))
    assert den > 0 and num / den < tol, (num, den)
    if elementwise:
        for x, y in zip(pa, pb, strict=True):
            np.testing.assert_allclose(x, y, rtol=1e-4, atol=5e-5)


def assert_states_close(s0, a, b):
    """TrainStates: params elementwise + globally, running statistics globally only.

    Running statistics agree less well (measured 6.8% of their total change on 4 devices):
    BatchNorm's one-pass variance E[x^2] - E[x]^2 cancels in f32 and the sharded reduction
    order differs, and most entries barely move from their init, so the ratio is noise-led."""
    n = len(jax.tree.leaves(s0.params))
    p0, pa, pb = params_of(s0), params_of(a), params_of(b)
    assert_updates_close(p0[:n], pa[:n], pb[:n])
    assert_updates_close(p0[n:], pa[n:], pb[n:], tol=0.2, elementwise=False)


def test_sharded_step_matches_single_device():
    assert jax.device_count() == 4
    batches = [random_batch(i) for i in range(3)]
    s1, m1 = run_sgd_steps(None, batches)
    mesh = ts.data_mesh()
    assert len(ts.global_batch(batches[0], mesh)["obs"].sharding.device_set) == 4
    s4, m4 = run_sgd_steps(mesh, batches)
    assert int(s1.step) == int(s4.step) == 3
    for i, (a, b) in enumerate(zip(m1, m4, strict=True)):
        # Steps 2-3 start from parameters that already differ by f32 rounding (see below), and
        # these SGD steps on random labels have gradient norms of ~4e4, which amplify it: on a
        # 2-core Intel Xeon (2026-12-13) the step-3 loss differed by 1.0e-3 and the gradient
        # norms by 1.6e-3 in one run and 3.3e-2 in the next, against under 1e-4 / 1e-3 on the
        # AMD EPYC CI machine. Step 1 (same parameters) is the tight check.
        np.testing.assert_allclose(a["loss"], b["loss"], rtol=1e-4 if i == 0 else 3e-3)
        np.testing.assert_allclose(a["grad_norm"], b["grad_norm"], rtol=1e-3 if i == 0 else 0.1)
    # Step 1 (same parameters): the whole gradient agrees to 4.0e-5 (measured, L1-relative).
    # That is the f32 accuracy of this gradient, not a sharding error: against a float64
    # evaluation of the same step, 1 device is off by 6.2e-5 and 4 devices by 6.2e-5 (and 2
    # devices, or 2 processes, by 5.4e-5); BatchNorm over 8 examples and 27 layers is what
    # loses the digits. Later steps start from different parameters and drift further.
    # On a 2-core Intel Xeon with AVX-512 and AMX (2026-12-13) the same comparison gives 4.6e-4,
    # deterministically (the 4-way shards run the convolutions at batch 2, with other CPU
    # kernels); the bugs this guards against (unsynchronised BatchNorm statistics, shards out
    # of order) move the gradient by whole percents.
    assert rel_l1(m1[0]["grads"], m4[0]["grads"]) < 1e-3
    s0 = ts.init_train_state(MODEL, TrainConfig(batch_size=B), tx=SGD)
    # Params and BatchNorm running statistics after 3 steps: the whole update agrees within
    # 1e-3 (L1-relative) on both machines; elementwise (rtol 1e-4, atol 5e-5) only on the EPYC,
    # the Xeon has entries 5.2e-5 apart, so there only the global check applies.
    assert_updates_close(params_of(s0), params_of(s1), params_of(s4), elementwise=False)


def test_negatives_reach_the_train_step_and_carry_no_action_target():
    # ReconSource marks mined negatives / revisits / turned goals "negative": the sharded train
    # step must see the flag, so their recorded commands (which drove toward some other goal)
    # get no gradient. Two batches that differ only in the negatives' actions -> equal gradients;
    # the same change on examples with an action target changes them.
    mesh = ts.data_mesh()
    base = random_batch(7)
    negative = np.zeros(B, np.bool_)
    negative[: B // 2] = True
    other_actions = base["action"].copy()
    other_actions[: B // 2] += 3.0
    assert "negative" in ts.global_batch(dict(base, negative=negative), mesh)

    initial = ts.replicate_state(
        ts.init_train_state(MODEL, TrainConfig(batch_size=B), tx=SGD), mesh
    )

    def grads_of(action, negative):
        state = jax.tree.map(jnp.copy, initial)  # the step donates its input state
        batch = ts.global_batch(dict(base, action=action, negative=negative), mesh)
        state, _ = sgd_step(mesh)(state, batch, 1.0)
        return [np.asarray(g) for g in jax.device_get(jax.tree.leaves(state.opt_state))]

    def max_difference(a, b):
        return max(float(np.max(np.abs(x - y))) for x, y in zip(a, b, strict=True))

    g_base = grads_of(base["action"], negative)
    scale = max(float(np.max(np.abs(g))) for g in g_base)
    assert max_difference(g_base, grads_of(other_actions, negative)) <= 1e-6 * scale
    unflagged = np.zeros(B, np.bool_)
    g_unflagged = grads_of(base["action"], unflagged)
    assert max_difference(g_unflagged, grads_of(other_actions, unflagged)) > 1e-3 * scale


# Adam's rate for the fixed-batch fits: the 4-block test model fits a batch slower than the
# 13-block one did at the paper's 1e-4 (after 100 steps loss x0.48, KL x0.67; at 1e-3 x0.14,
# x0.06; measured 2026-12-25, 2-core CPU).
FIT = TrainConfig(batch_size=B, learning_rate=1e-3)


def test_overfits_a_fixed_batch():
    tcfg = FIT  # beta 1; the photometric test below shares this compiled step
    mesh = ts.data_mesh()
    step, _ = ts.cached_steps(tcfg, mesh)
    state = ts.replicate_state(ts.init_train_state(MODEL, tcfg), mesh)
    batch = ts.global_batch(random_batch(7), mesh)
    history = []
    for _ in range(100):
        state, m = step(state, batch, jnp.float32(1.0))
        history.append(m)
    history = jax.device_get(history)

    def mean(key, sl):
        return float(np.mean([h[key] for h in history[sl]]))

    # measured (32x32, width 0.25, 4 blocks, batch 8): loss 38 -> 5.4, nll x0.21, kl x0.06
    assert mean("loss", slice(-5, None)) < 0.25 * mean("loss", slice(0, 5))
    assert mean("nll", slice(-5, None)) < 0.5 * mean("nll", slice(0, 5))
    assert mean("kl", slice(-5, None)) < 0.25 * mean("kl", slice(0, 5))


def test_bf16_compute_tracks_float32_and_learns():
    # bf16 sets the compute dtype only: params stay float32, and a fixed batch is fitted as in
    # float32. The first losses are not compared: at this size (4 examples, 1x1 maps in the
    # last layers) train-mode BatchNorm subtracts a batch mean from nearly equal bf16-rounded
    # activations, and at init the loss is exponential in the predicted log-stds: over seeds
    # 0-3 the first bf16 loss was -8% to +67% off float32's (measured 2026-12-24, CPU).
    mesh = ts.data_mesh()
    batch = ts.global_batch(random_batch(7), mesh)
    losses = {}
    for bf16 in (False, True):
        tcfg = TrainConfig(batch_size=B, bf16=bf16)
        step, _ = ts.cached_steps(tcfg, mesh)
        state = ts.replicate_state(ts.init_train_state(MODEL, tcfg), mesh)
        assert all(p.dtype == jnp.float32 for p in jax.tree.leaves(state.params))
        hist = []
        for _ in range(30):
            state, m = step(state, batch, jnp.float32(1.0))
            hist.append(float(m["loss"]))
        assert np.isfinite(hist).all(), (bf16, hist)
        losses[bf16] = hist
    assert np.mean(losses[True][-3:]) < 0.5 * np.mean(losses[True][:3])
    # ... and about as far as float32 got in the same 30 steps (measured, last 3 steps:
    # float32 24.2, bf16 31.6).
    assert np.mean(losses[True][-3:]) < 1.5 * np.mean(losses[False][-3:]) + 0.5


def test_warmup_schedules_follow_the_step_counter():
    # kl_warmup 4, beta 2: the effective beta is 2 * min(1, (step + 1) / 4) per update;
    # variance_warmup 2: the first two updates fit unit-variance Gaussians, i.e. their nll is
    # 0.5 * sq. error + 1.5 log(2 pi) >= 1.5 log(2 pi) ~ 2.757, after which log-std is learned.
    tcfg = TrainConfig(batch_size=B, kl_warmup_steps=4, variance_warmup_steps=2)
    step = ts.make_train_step(tcfg, None, tx=SGD)
    state = ts.init_train_state(MODEL, tcfg, tx=SGD)
    batch = random_batch(11)
    seen = []
    for _ in range(5):
        state, m = step(state, batch, jnp.float32(2.0))
        seen.append(jax.device_get(m))
    np.testing.assert_allclose([m["beta"] for m in seen], [0.5, 1.0, 1.5, 2.0, 2.0], rtol=1e-6)
    for m in seen:  # the loss uses the ramped beta
        np.testing.assert_allclose(m["loss"], m["nll"] + m["beta"] * m["kl"], rtol=1e-5)
    assert all(m["nll"] >= 1.5 * np.log(2 * np.pi) for m in seen[:2])


def _cfg(steps, **kw):
    base = dict(
        batch_size=B, steps=steps, checkpoint_every=4, val_every=3, val_batches=2, log_every=2
    )
    return TrainConfig(**(base | kw))


def test_resume_after_sigterm_matches_uninterrupted(data_dir, tmp_path):
    straight = train_lib.train(data_dir, tmp_path / "a", MODEL, _cfg(6), progress=False)
    assert straight.step == 6 and not straight.preempted

    def kill_at_3(step, _metrics):
        if step == 3:
            os.kill(os.getpid(), signal.SIGTERM)

    first = train_lib.train(
        data_dir, tmp_path / "b", MODEL, _cfg(6), progress=False, on_step=kill_at_3
    )
    assert first.preempted and first.step == 3 and first.signal == signal.SIGTERM
    assert ckpt.latest_step(tmp_path / "b") == 3
    said = []
    resumed = train_lib.train(
        data_dir, tmp_path / "b", MODEL, _cfg(6), progress=False, log=said.append
    )
    assert resumed.step == 6 and not resumed.preempted
    assert any("resumed from" in m for m in said) and not any("changed" in m for m in said)
    assert not any("checksum" in m for m in said)  # step 3 has its manifest, checked
    steps = sorted(ckpt.checkpoints_dir(tmp_path / "b").iterdir())
    assert [p.name for p in steps] == ["3", "4", "6"]
    assert all(ckpt.check_checksums(p) for p in steps)  # each with a manifest that holds
    for a, b in zip(params_of(straight.state), params_of(resumed.state), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)

    with (tmp_path / "b" / "metrics.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [int(r["step"]) for r in rows] == [2, 3, 4, 6]
    assert all(np.isfinite(float(r["samples_per_s"])) for r in rows)  # logged, not judged
    val_rows = [r for r in rows if r["val_loss"]]
    assert [int(r["step"]) for r in val_rows] == [3, 6]
    saved = json.loads((tmp_path / "b" / "config.json").read_text())
    assert saved["model"]["image_width"] == 32 and saved["train"]["steps"] == 6

    # inference users load the latest step of the workdir in eval mode
    model, cfg = ckpt.load_model(tmp_path / "b")
    assert cfg == MODEL
    np.testing.assert_array_equal(
        jax.device_get(model.decoder_head.kernel[...]),
        jax.device_get(resumed.state.params["decoder_head"]["kernel"][...]),
    )

    with pytest.raises(UserError, match="different model config: width=0.5"):
        train_lib.train(data_dir, tmp_path / "b", MODEL.__class__(32, 32, 0.5), _cfg(8))
    # grain's saved position depends on the worker count: another count is refused in one line
    # (it failed deep in grain's restore, reported as a checkpoint/config mismatch)
    config_before = (tmp_path / "b" / "config.json").read_text()
    with pytest.raises(UserError, match=r"saved the data position of 0 grain worker\(s\), this "
                       r"run asks for 1; resume with \"num_workers\": 0"):  # fmt: skip
        train_lib.train(data_dir, tmp_path / "b", MODEL, _cfg(8, num_workers=1))
    assert (tmp_path / "b" / "config.json").read_text() == config_before


def _signal_at(at_step, signum, times=1):
    """on_step hook: send this process `signum` `times` times after step `at_step`."""

    def hook(step, _metrics):
        if step == at_step:
            for _ in range(times):
                os.kill(os.getpid(), signum)

    return hook


def test_sigint_saves_at_the_next_step_and_a_second_one_aborts(data_dir, tmp_path, terminal_sigint):
    # Ctrl-C is SIGINT: like SIGTERM it stops at the next step boundary with a checkpoint
    # (checkpoint_every=4: without it, steps 1-3 would be lost), and the handler is put back.
    before = signal.getsignal(signal.SIGINT)
    first = train_lib.train(
        data_dir, tmp_path, MODEL, _cfg(6), progress=False, on_step=_signal_at(3, signal.SIGINT)
    )
    assert first.preempted and first.step == 3 and first.signal == signal.SIGINT
    assert ckpt.latest_step(tmp_path) == 3
    assert signal.getsignal(signal.SIGINT) is before
    # A second Ctrl-C does not wait for the step boundary: KeyboardInterrupt at once, nothing
    # saved past the last checkpoint (step 4 would have been one), which stays resumable.
    with pytest.raises(KeyboardInterrupt):
        train_lib.train(
            data_dir, tmp_path, MODEL, _cfg(6), progress=False,
            on_step=_signal_at(4, signal.SIGINT, times=2),
        )  # fmt: skip
    assert signal.getsignal(signal.SIGINT) is before
    assert ckpt.latest_step(tmp_path) == 3
    said = []
    resumed = train_lib.train(data_dir, tmp_path, MODEL, _cfg(6), progress=False, log=said.append)
    assert resumed.step == 6 and not resumed.preempted and resumed.signal is None
    assert f"resumed from {ckpt.checkpoints_dir(tmp_path)}/3" in said


def test_stop_flag_waits_for_a_save_on_a_second_sigint_and_keeps_an_ignored_one(terminal_sigint):
    # Ctrl-C twice in quick succession often lands while the stop's checkpoint is written: that
    # one waits for the save (an abort there leaves a half-written step and tensorstore
    # tracebacks); a third aborts even then, and outside a save the second aborts at once.
    before = signal.getsignal(signal.SIGINT)
    with train_lib._StopFlag() as stop:
        assert not stop.set
        os.kill(os.getpid(), signal.SIGINT)
        assert stop.signum == signal.SIGINT
        with stop.saving():
            os.kill(os.getpid(), signal.SIGINT)
            with pytest.raises(KeyboardInterrupt):
                os.kill(os.getpid(), signal.SIGINT)
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)
    assert signal.getsignal(signal.SIGINT) is before
    # An ignored SIGINT (a script's background job) stays ignored; SIGTERM still stops.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        with train_lib._StopFlag() as stop:
            os.kill(os.getpid(), signal.SIGINT)
            assert not stop.set and signal.getsignal(signal.SIGINT) is signal.SIG_IGN
            os.kill(os.getpid(), signal.SIGTERM)
            assert stop.signum == signal.SIGTERM
    finally:
        signal.signal(signal.SIGINT, before)


def test_cli_train_interrupted_exits_nonzero_and_resumes(
    data_dir, tmp_path, monkeypatch, capsys, terminal_sigint
):
    # A scheduler must not read a stopped run as finished: 128 + the signal's number, said in
    # the last line, and the saved checkpoint resumes.
    plain = train_lib.train

    def train_with(hook):
        return lambda *a, **kw: plain(*a, **kw, on_step=hook)

    workdir = tmp_path / "w"
    args = ["train", "--data", str(data_dir), "--workdir", str(workdir), "--steps", "4"]
    args += ["--image-size", "32x32", "--width", "0.25", "--blocks", "4", "--batch-size", "8"]
    args += ["--no-progress"]
    for at, signum, code in ((2, signal.SIGINT, 130), (3, signal.SIGTERM, 143)):
        monkeypatch.setattr(train_lib, "train", train_with(_signal_at(at, signum)))
        capsys.readouterr()
        assert cli.main(args) == code
        last = capsys.readouterr().out.strip().splitlines()[-1]
        name = signal.Signals(signum).name
        assert f"stopped by {name} at step {at}" in last and f"exit status {code}" in last, last
        assert "rerun" in last
        assert ckpt.latest_step(workdir) == at
    monkeypatch.setattr(train_lib, "train", plain)
    assert cli.main(args) == 0
    out = capsys.readouterr().out
    assert f"resumed from {ckpt.checkpoints_dir(workdir)}/3" in out and "done at step 4" in out
    assert ckpt.latest_step(workdir) == 4


def test_nonfinite_loss_stops_without_saving(tmp_path):
    batches = [random_batch(i) for i in range(6)]
    batches[4]["action"][:] = np.nan  # step 5 consumes batch index 4
    with pytest.raises(UserError) as e:
        train_lib.train(
            None,
            tmp_path,
            MODEL,
            _cfg(8, checkpoint_every=2, val_every=0, log_every=1),
            iterator_fn=fake_iterator_fn(batches),
            progress=False,
        )
    ckdir = ckpt.checkpoints_dir(tmp_path)
    assert str(e.value) == f"non-finite loss at step 5; last good checkpoint is step 4 in {ckdir}"
    assert ckpt.latest_step(tmp_path) == 4


def test_cli_train_and_conflicting_resume(data_dir, tmp_path, capsys):
    args = ["train", "--data", str(data_dir), "--workdir", str(tmp_path / "w")]
    small = ["--image-size", "32x32", "--width", "0.25", "--blocks", "4", "--batch-size", "8"]
    assert cli.main(args + small + ["--steps", "2", "--no-progress"]) == 0
    assert ckpt.latest_step(tmp_path / "w") == 2
    # resume: the model comes from the checkpoint; only --steps changes
    capsys.readouterr()
    assert cli.main(args + ["--steps", "3", "--batch-size", "8", "--no-progress"]) == 0
    assert ckpt.latest_step(tmp_path / "w") == 3
    out = capsys.readouterr().out  # the changed setting is named, and only it
    assert "training settings changed since that checkpoint: steps=3 (checkpoint: 2)\n" in out
    assert cli.main(args + ["--steps", "4", "--width", "0.5"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--width 0.5" in err and "0.25" in err
    assert ckpt.latest_step(tmp_path / "w") == 3
    # Another batch size: the saved position (a count of batches) would land elsewhere in the
    # epoch, skipping examples; refused in one line naming the record, nothing trained.
    assert json.loads((tmp_path / "w" / "data_order.json").read_text())["global_batch"] == 8
    assert cli.main(args + ["--steps", "4", "--batch-size", "4", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "data_order.json" in err and "global_batch 8 -> 4" in err
    assert ckpt.latest_step(tmp_path / "w") == 3


def test_cli_init_from_starts_at_the_given_weights(data_dir, tmp_path, capsys):
    base = ["train", "--data", str(data_dir), "--batch-size", "8", "--no-progress"]
    small = ["--image-size", "32x32", "--width", "0.25", "--blocks", "4", "--seed", "3"]
    assert cli.main(base + small + ["--workdir", str(tmp_path / "src"), "--steps", "1"]) == 0
    src, _ = ckpt.load_model(tmp_path / "src")
    # fine-tune in a new workdir: the model config comes from --init-from (no size flags)
    ft = ["--workdir", str(tmp_path / "ft"), "--init-from", str(tmp_path / "src"), "--steps", "1"]
    assert cli.main(base + ft) == 0
    assert "initialised from the weights" in capsys.readouterr().out
    tuned, cfg = ckpt.load_model(tmp_path / "ft")
    assert cfg == MODEL
    a = jax.device_get(src.decoder_head.kernel[...])
    b = jax.device_get(tuned.decoder_head.kernel[...])
    # one Adam step moves each weight by at most about lr (1e-4); a fresh init (seed 0, not the
    # source's seed 3) would differ by the init scale
    assert np.abs(a - b).max() < 2e-4 and np.abs(a).max() > 1e-2
    fresh = train_lib.ts.init_train_state(MODEL, TrainConfig())
    assert np.abs(a - jax.device_get(fresh.params["decoder_head"]["kernel"][...])).max() > 1e-2
    # a model config that differs from the source's is refused in one line, nothing written
    bad = [
        "--workdir",
        str(tmp_path / "bad"),
        "--init-from",
        str(tmp_path / "src"),
        "--width",
        "0.5",
    ]
    assert cli.main(base + bad + ["--steps", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--init-from" in err and "width" in err
    assert ckpt.latest_step(tmp_path / "bad") is None


def test_opening_a_deterministic_models_bottleneck(tmp_path):
    # The opened model's posterior means are the deterministic model's latents, its log-std is
    # OPENED_LOG_STD for every input, and the rest of the network is unchanged.
    from flax import nnx

    from recon_jax.models.goal_model import LatentGoalModel

    det_cfg = dataclasses.replace(MODEL, bottleneck=False)
    det = LatentGoalModel(det_cfg, rngs=nnx.Rngs(4))
    det.eval()
    ckpt.save_model_only(det, det_cfg, tmp_path / "det")
    train_lib._check_init_config(tmp_path / "det", MODEL)  # only the bottleneck differs: allowed
    with pytest.raises(UserError, match="width"):
        train_lib._check_init_config(tmp_path / "det", dataclasses.replace(MODEL, width=0.5))
    state = train_lib.ts.init_train_state(MODEL, TrainConfig())
    state = train_lib._with_weights_of(state, tmp_path / "det", MODEL)
    opened = nnx.merge(state.graphdef, state.params, state.batch_stats)
    opened.eval()
    rng = np.random.default_rng(0)
    obs, goal = (rng.integers(0, 256, (3, 32, 32, 3), dtype=np.uint8) for _ in range(2))
    z_det, _ = det.encode(obs, goal)
    mean, log_std = opened.encode(obs, goal)
    np.testing.assert_allclose(mean, z_det, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(log_std, np.full((3, MODEL.latent_dim), np.log(0.1)), rtol=1e-6)
    np.testing.assert_allclose(opened.decode(mean, obs)[0], det.decode(z_det, obs)[0], rtol=1e-5)


def test_late_fusion_starts_from_an_early_models_decoder_trunk(tmp_path):
    # An early-fusion (deterministic) checkpoint starts a late-fusion bottleneck model: the
    # late encoder's trunk is the checkpoint's decoder trunk (params and statistics), the
    # decoder is kept, the pair head is the new state's own init.
    from flax import nnx

    from recon_jax.models.goal_model import LatentGoalModel

    early_cfg = dataclasses.replace(MODEL, bottleneck=False)
    src = LatentGoalModel(early_cfg, rngs=nnx.Rngs(5))
    stem_bn = src.decoder_net.layers[0].bn
    stem_bn.mean.set_value(jnp.full_like(stem_bn.mean[...], 0.3))  # statistics travel too
    ckpt.save_model_only(src, early_cfg, tmp_path / "early")
    late_cfg = dataclasses.replace(MODEL, encoder_fusion="late")
    train_lib._check_init_config(tmp_path / "early", late_cfg)  # allowed
    state = train_lib.ts.init_train_state(late_cfg, TrainConfig())
    head0 = jax.device_get(state.params["encoder_head"]["out"]["kernel"][...])
    state = train_lib._with_weights_of(state, tmp_path / "early", late_cfg)
    late = nnx.merge(state.graphdef, state.params, state.batch_stats)
    get = lambda v: jax.device_get(v[...])
    same = lambda a, b: np.testing.assert_array_equal(get(a), get(b))
    for mine, theirs in zip(late.encoder_net.layers, src.decoder_net.layers, strict=True):
        same(mine.conv.kernel, theirs.conv.kernel)
        same(mine.bn.mean, theirs.bn.mean)
    same(late.decoder_head.kernel, src.decoder_head.kernel)
    same(late.decoder_net.layers[3].conv.kernel, src.decoder_net.layers[3].conv.kernel)
    np.testing.assert_array_equal(jax.device_get(late.encoder_head.out.kernel[...]), head0)
    # Copies: the train step donates its state, and one buffer cannot be donated twice.
    ptr = lambda net: state.params[net]["layers"][0]["conv"]["kernel"][...].unsafe_buffer_pointer()
    assert ptr("encoder_net") != ptr("decoder_net")
    # The other way round is refused.
    ckpt.save_model_only(late, late_cfg, tmp_path / "late")
    with pytest.raises(UserError, match="encoder_fusion"):
        train_lib._check_init_config(tmp_path / "late", MODEL)


def test_train_command_adds_gpu_command_buffers_unless_told_not_to():
    from recon_jax.commands.train import COMMAND_BUFFER_FLAGS, with_command_buffers

    assert with_command_buffers({}) == " ".join(COMMAND_BUFFER_FLAGS)
    mine = "--xla_dump_to=/tmp/d"
    assert with_command_buffers({"XLA_FLAGS": mine}) == " ".join([mine, *COMMAND_BUFFER_FLAGS])
    # The user's own command-buffer setting wins, and RECON_COMMAND_BUFFERS=0 opts out.
    assert with_command_buffers({"XLA_FLAGS": "--xla_gpu_enable_command_buffer="}) is None
    assert with_command_buffers({"RECON_COMMAND_BUFFERS": "0"}) is None


def test_photometric_jitter_is_in_the_step_and_a_batch_is_still_fitted():
    # photometric_share > 0 is its own compiled step (the cache key holds the jitter); it sees
    # other pixels than the plain step from the same state, and still fits a fixed batch.
    mesh = ts.data_mesh()
    batch = ts.global_batch(random_batch(7), mesh)
    plain, _ = ts.cached_steps(FIT, mesh)
    jittered, _ = ts.cached_steps(dataclasses.replace(FIT, photometric_share=0.5), mesh)
    assert jittered is not plain
    first = {}
    for name, step in (("plain", plain), ("jittered", jittered)):
        state = ts.replicate_state(ts.init_train_state(MODEL, FIT), mesh)
        _, m = step(state, batch, jnp.float32(1.0))
        first[name] = float(m["loss"])
    assert first["plain"] != first["jittered"]
    state = ts.replicate_state(ts.init_train_state(MODEL, FIT), mesh)
    hist = []
    for _ in range(100):
        state, m = jittered(state, batch, jnp.float32(1.0))
        hist.append(float(m["loss"]))
    assert np.isfinite(hist).all()
    assert np.mean(hist[-5:]) < 0.5 * np.mean(hist[:5])


def test_init_from_may_switch_to_image_input_norm_and_not_back(tmp_path):
    from flax import nnx

    from recon_jax.models.goal_model import LatentGoalModel

    ckpt.save_model_only(LatentGoalModel(MODEL, rngs=nnx.Rngs(5)), MODEL, tmp_path / "unit")
    image_cfg = dataclasses.replace(MODEL, input_norm="image")
    train_lib._check_init_config(tmp_path / "unit", image_cfg)  # allowed: fine-tune to it
    ckpt.save_model_only(LatentGoalModel(image_cfg, rngs=nnx.Rngs(5)), image_cfg, tmp_path / "img")
    with pytest.raises(UserError, match="input_norm"):
        train_lib._check_init_config(tmp_path / "img", MODEL)
    # and the flag reaches the config of a new run started from the "unit" weights
    import argparse

    from recon_jax.commands.train import add_parser, resolve_configs

    parser = argparse.ArgumentParser()
    add_parser(parser.add_subparsers(dest="command"))
    init = ["--init-from", str(tmp_path / "unit"), "--input-norm", "image"]
    args = parser.parse_args(["train", "--data", "d", "--workdir", str(tmp_path / "w"), *init])
    assert resolve_configs(args)[0] == image_cfg
