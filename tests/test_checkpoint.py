"""Checkpoint round trips (train state + grain iterator, model-only), bad dirs, `recon predict`."""

import json
import logging
import re
import shutil
import subprocess
import sys

import grain
import jax
import numpy as np
import pytest
from flax import nnx
from PIL import Image

from recon_jax import checkpoint as ckpt
from recon_jax import cli
from recon_jax import train_state as ts
from recon_jax.commands import predict as predict_cmd
from recon_jax.config import ModelConfig, TrainConfig
from recon_jax.errors import UserError
from recon_jax.models.goal_model import LatentGoalModel

MODEL = ModelConfig(image_width=32, image_height=32, width=0.25, blocks=4)


@pytest.fixture(autouse=True, scope="module")
def _fast_compile():
    old = jax.config.read("jax_disable_most_optimizations")
    jax.config.update("jax_disable_most_optimizations", True)
    yield
    jax.config.update("jax_disable_most_optimizations", old)


def leaves(tree):
    return jax.device_get(jax.tree.leaves(tree))


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    """A model-only checkpoint whose BatchNorm statistics are not the init values."""
    model = LatentGoalModel(MODEL, rngs=nnx.Rngs(3))
    stats = nnx.state(model, nnx.BatchStat)
    rng = np.random.default_rng(0)
    nnx.update(model, jax.tree.map(lambda x: x + rng.uniform(0.1, 1, x.shape), stats))
    path = ckpt.save_model_only(model, MODEL, tmp_path_factory.mktemp("m") / "model")
    return path, model


def test_save_model_only_round_trip(model_dir):
    path, original = model_dir
    loaded, cfg = ckpt.load_model(path)
    assert cfg == MODEL
    for a, b in zip(leaves(nnx.state(original)), leaves(nnx.state(loaded)), strict=True):
        np.testing.assert_array_equal(a, b)
    assert loaded.decoder_net.layers[0].bn.use_running_average  # eval mode


def test_save_agent_round_trip_and_overwrite(model_dir, tmp_path):
    """A split agent whose params moved (as fine-tuning moves them) saves and loads exactly."""
    from recon_jax import agent_model as am

    _, original = model_dir
    agent = am.split_model(original)
    agent = agent.replace(params=jax.tree.map(lambda x: x + 0.5, agent.params))
    path = tmp_path / "finetuned"
    ckpt.save_agent(agent, MODEL, path)
    with pytest.raises(ValueError):  # orbax refuses to overwrite unless asked
        ckpt.save_agent(agent, MODEL, path)
    ckpt.save_agent(agent, MODEL, path, overwrite=True)
    assert [p.name for p in tmp_path.iterdir()] == ["finetuned"]  # swapped in, nothing left
    loaded, cfg = ckpt.load_model(path)
    assert cfg == MODEL
    want = leaves(agent.params)
    got = leaves(nnx.state(loaded, nnx.Param))
    for a, b in zip(want, got, strict=True):
        np.testing.assert_array_equal(a, b)
    stats = leaves(nnx.state(original, nnx.BatchStat))
    for a, b in zip(stats, leaves(nnx.state(loaded, nnx.BatchStat)), strict=True):
        np.testing.assert_array_equal(a, b)


def test_train_state_and_iterator_round_trip(tmp_path):
    tcfg = TrainConfig(batch_size=2, seed=5)
    state = ts.init_train_state(MODEL, tcfg)
    state = state.replace(step=state.step + 7)
    data = grain.MapDataset.range(100).seed(1).shuffle().batch(2).repeat()
    it = iter(data.to_iter_dataset())
    for _ in range(3):
        next(it)
    mngr = ckpt.manager(tmp_path)
    ckpt.save(mngr, 7, state, MODEL, tcfg, it)
    mngr.wait_until_finished()
    expected_next = next(it)
    assert ckpt.latest_step(tmp_path) == 7

    fresh = iter(data.to_iter_dataset())
    abstract = ts.abstract_train_state(MODEL, tcfg)
    device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    restored = ckpt.restore_train_state(mngr, 7, abstract, device, fresh)
    mngr.close()
    np.testing.assert_array_equal(next(fresh), expected_next)  # data resumes at the next batch
    assert int(restored.step) == 7
    assert jax.tree.structure(restored.opt_state) == jax.tree.structure(state.opt_state)
    for a, b in zip(
        leaves((state.params, state.batch_stats, state.opt_state)),
        leaves((restored.params, restored.batch_stats, restored.opt_state)),
        strict=True,
    ):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(jax.random.key_data(restored.rng), jax.random.key_data(state.rng))
    assert ckpt.read_configs(tmp_path) == (MODEL, tcfg)
    # inference users may point at the workdir, its checkpoints/ or the step directory
    for where in (tmp_path, tmp_path / "checkpoints", tmp_path / "checkpoints" / "7"):
        model, cfg = ckpt.load_model(where)
        assert cfg == MODEL
        np.testing.assert_array_equal(
            jax.device_get(model.encoder_head.kernel[...]),
            jax.device_get(state.params["encoder_head"]["kernel"][...]),
        )


def test_bad_checkpoint_dirs(tmp_path, model_dir):
    with pytest.raises(UserError, match="checkpoint directory not found"):
        ckpt.load_model(tmp_path / "missing")
    (tmp_path / "file").write_text("x")
    with pytest.raises(UserError, match="not a directory"):
        ckpt.load_model(tmp_path / "file")
    (tmp_path / "empty").mkdir()
    with pytest.raises(UserError, match="no checkpoint found"):
        ckpt.load_model(tmp_path / "empty")
    # a checkpoint whose stored config no longer matches its arrays
    bad = tmp_path / "bad"
    shutil.copytree(model_dir[0], bad)
    meta = bad / "config" / "metadata"
    cfg = json.loads(meta.read_text())
    cfg["model"]["latent_dim"] = 16
    meta.write_text(json.dumps(cfg))
    with pytest.raises(UserError, match="does not match its config") as e:
        ckpt.load_model(bad)
    assert "\n" not in str(e.value) and "Truncating/padding" not in str(e.value)
    # The reads orbax abandoned are garbage collected at exit, where each printed "Exception
    # ignored in: <coroutine ...>" and a TensorStore spec: `recon predict` prints one line.
    obs, goal = _png(tmp_path / "obs.png", 0), _png(tmp_path / "goal.png", 1)
    argv = ["predict", "--checkpoint", str(bad), "--obs", str(obs), "--goal", str(goal)]
    run = subprocess.run([sys.executable, "-m", "recon_jax.cli", *argv], capture_output=True,
                         text=True, timeout=120)  # fmt: skip
    assert run.returncode == 2
    err = run.stderr.splitlines()  # which array fails first varies
    assert len(err) == 1, run.stderr[-3000:]
    assert err[0].startswith(f"recon predict: error: {bad}: checkpoint does not match its config")
    meta.write_text("{not json")
    with pytest.raises(UserError, match="unreadable checkpoint config"):
        ckpt.load_model(bad)


def _png(path, seed, size=(64, 48)):
    rng = np.random.default_rng(seed)
    Image.fromarray(rng.integers(0, 256, (size[1], size[0], 3), dtype=np.uint8)).save(path)
    return path


def test_cli_predict(model_dir, tmp_path, capsys):
    path, _ = model_dir
    obs, goal = _png(tmp_path / "obs.png", 0), _png(tmp_path / "goal.jpg", 1)
    argv = ["predict", "--checkpoint", str(path), "--obs", str(obs), "--goal", str(goal)]
    assert cli.main(argv + ["--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) == {"distance", "linear", "angular", "prior_logpdf"}

    # same numbers from the library on images resized independently with Pillow
    def resized(p):
        return np.asarray(Image.open(p).convert("RGB").resize((32, 32), Image.BILINEAR))

    model, _ = ckpt.load_model(path)
    ref = predict_cmd.predict(model, resized(obs), resized(goal))
    assert out == pytest.approx(ref, rel=1e-6)
    # log N(z; 0, I) is at most its value at z = 0, -(64 / 2) log(2 pi)
    assert out["prior_logpdf"] <= -32 * np.log(2 * np.pi) + 1e-4

    assert cli.main(argv) == 0
    assert "distance" in capsys.readouterr().out

    (tmp_path / "junk.png").write_text("not an image")
    for bad in (tmp_path / "nope.png", tmp_path / "junk.png"):
        bad_argv = ["predict", "--checkpoint", str(path), "--obs", str(bad), "--goal", str(goal)]
        assert cli.main(bad_argv) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and str(bad) in err


def _record(msg, exc=None):
    exc_info = (type(exc), exc, exc.__traceback__) if exc is not None else None
    return logging.LogRecord("asyncio", logging.ERROR, __file__, 1, msg, None, exc_info)


def test_abandoned_read_reports_are_dropped_and_others_pass():
    try:
        raise ValueError('OUT_OF_RANGE: Error opening "zarr" driver (tensorstore_spec=...)')
    except ValueError as e:
        read_failure = e
    assert not ckpt._drop_abandoned_read_reports(_record("Task exception was never retrieved"))
    assert not ckpt._drop_abandoned_read_reports(_record("Task failed", read_failure))
    assert ckpt._drop_abandoned_read_reports(_record("Exception in callback Foo.bar()"))
    assert ckpt._drop_abandoned_read_reports(_record("Task failed", RuntimeError("socket closed")))


def test_a_failed_restore_silences_its_unawaited_read_warnings():
    # After a failed restore, orbax's reads that never started are destroyed unawaited and
    # Python warns at exit ("sys:1: RuntimeWarning: coroutine '_read_array_index_and_device_put'
    # was never awaited"): two lines after `recon predict`'s one-line error, now and then.
    # That warning is dropped after a failure; another coroutine's still shows.
    import warnings

    def failing():
        raise ValueError("restore failed")

    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        with pytest.raises(ValueError, match="restore failed"):
            ckpt._restore_quietly(failing)
        warnings.warn_explicit("coroutine '_read_array_index_and_device_put' was never awaited",
                               RuntimeWarning, "sys", 1)  # fmt: skip
        warnings.warn_explicit("coroutine 'mine' was never awaited", RuntimeWarning, "sys", 1)
    assert [str(w.message) for w in seen] == ["coroutine 'mine' was never awaited"]


# --- damaged files: one line naming the step directory and the array, no TensorStore dumps


def _truncate_biggest_data_file(step_dir, item="model"):
    """What a full disk or a killed copy leaves: the largest OCDBT data file of `item`, cut."""
    files = [p for p in (step_dir / item / "ocdbt.process_0" / "d").iterdir() if p.is_file()]
    big = max(files, key=lambda p: p.stat().st_size)
    big.write_bytes(big.read_bytes()[:100])


def _zero_middle_of_biggest_data_file(step_dir, item="model"):
    """Bit rot: the middle half of the largest data file zeroed, its size kept. (64 zeroed
    bytes, as this was until session 40, went unnoticed at 6 of 25 offsets of that file on the
    2-core CPU: the stored arrays carry no checksums, and which array lies mid-file varies with
    the write order, so the test failed now and then in CI. A zeroed half always fails to
    decode: 0 of 11 offsets loaded.)"""
    files = [p for p in (step_dir / item / "ocdbt.process_0" / "d").iterdir() if p.is_file()]
    big = max(files, key=lambda p: p.stat().st_size)
    data = bytearray(big.read_bytes())
    data[len(data) // 4 : 3 * len(data) // 4] = bytes(3 * len(data) // 4 - len(data) // 4)
    big.write_bytes(bytes(data))


def _assert_clean_one_line(msg):
    assert "\n" not in msg, msg
    for junk in ("pybind", "TensorStore details", "slice(", "'driver'", "Traceback"):
        assert junk not in msg, msg


def _assert_names_an_array(msg, params, batch_stats):
    """msg names an array of the model as orbax stores it (params.decoder_head.kernel)."""
    found = re.search(r"\b((?:params|batch_stats)\.[\w.]*\w)", msg)
    assert found, msg
    node = {"params": params.to_pure_dict(), "batch_stats": batch_stats.to_pure_dict()}
    for part in found.group(1).split("."):
        node = node[int(part)] if part.isdigit() and int(part) in node else node[part]
    assert hasattr(node, "shape"), (msg, found.group(1))


@pytest.mark.parametrize("damage", [_truncate_biggest_data_file, _zero_middle_of_biggest_data_file])
def test_damaged_model_weights_are_reported_as_damage(model_dir, tmp_path, capsys, damage):
    path, model = model_dir
    bad = tmp_path / "bad"
    shutil.copytree(path, bad)
    damage(bad)
    with pytest.raises(UserError) as e:
        ckpt.load_model(bad)
    msg = str(e.value)
    assert msg.startswith(f"{bad}: damaged checkpoint"), msg
    assert "does not match" not in msg  # not a config mismatch
    _assert_clean_one_line(msg)
    _, params, batch_stats = nnx.split(model, nnx.Param, nnx.BatchStat)
    _assert_names_an_array(msg, params, batch_stats)
    # `recon predict` prints it as one line, nothing else on stderr
    obs, goal = _png(tmp_path / "obs.png", 0), _png(tmp_path / "goal.png", 1)
    capsys.readouterr()
    argv = ["predict", "--checkpoint", str(bad), "--obs", str(obs), "--goal", str(goal)]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert err.startswith(f"recon predict: error: {bad}: damaged checkpoint (")
    _assert_clean_one_line(err)


def test_damaged_or_incomplete_train_checkpoint_says_what_and_where(tmp_path, capfd):
    tcfg = TrainConfig(batch_size=2)
    state = ts.init_train_state(MODEL, tcfg)
    data = grain.MapDataset.range(100).batch(2).repeat()
    it = iter(data.to_iter_dataset())
    mngr = ckpt.manager(tmp_path)
    for step in (1, 2):
        next(it)
        ckpt.save(mngr, step, state, MODEL, tcfg, it)
    mngr.wait_until_finished()
    ckdir = ckpt.checkpoints_dir(tmp_path)
    _truncate_biggest_data_file(ckdir / "2")
    abstract = ts.abstract_train_state(MODEL, tcfg)
    device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    capfd.readouterr()
    with pytest.raises(UserError) as e:
        ckpt.restore_train_state(mngr, 2, abstract, device, iter(data.to_iter_dataset()))
    msg = str(e.value)
    assert msg.startswith(f"{ckdir / '2'}: damaged checkpoint ("), msg
    _assert_clean_one_line(msg)
    _assert_names_an_array(msg, state.params, state.batch_stats)
    assert "step 1" in msg  # the earlier complete checkpoint is named ...
    assert (ckdir / "2").is_dir() and ckpt.latest_step(tmp_path) == 2  # ... nothing deleted
    assert "Traceback" not in capfd.readouterr().err
    # step 1 is whole: the fallback the message offers works
    restored = ckpt.restore_train_state(mngr, 1, abstract, device, iter(data.to_iter_dataset()))
    assert int(restored.step) == int(state.step)
    # a step without its optimizer state says so, not "does not match the configured model"
    shutil.rmtree(ckdir / "1" / "opt")
    with pytest.raises(UserError) as e:
        ckpt.restore_train_state(mngr, 1, abstract, device, iter(data.to_iter_dataset()))
    msg = str(e.value)
    mngr.close()
    assert msg.startswith(f"{ckdir / '1'}: incomplete checkpoint"), msg
    assert "opt/" in msg and "does not match" not in msg and "\n" not in msg
    assert "no earlier checkpoint" in msg and f"--init-from {ckdir / '1'}" in msg  # its weights
