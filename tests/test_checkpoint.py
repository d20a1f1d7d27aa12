"""Checkpoint round trips (train state + grain iterator, model-only), bad dirs, `recon predict`."""

import hashlib
import json
import logging
import re
import shutil
import subprocess
import sys
from pathlib import Path

import grain
import jax
import numpy as np
import orbax.checkpoint as ocp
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


def _assert_manifest_of_final_bytes(step_dir):
    """step_dir's manifest lists each of its files (data of every item, orbax's metadata and
    commit markers) with the size and sha256 they have now that orbax has finished, so the
    manifest was written after orbax's last write (the commit time in _CHECKPOINT_METADATA)."""
    manifest = json.loads((step_dir / ckpt.MANIFEST).read_text())
    files = sorted(p for p in step_dir.rglob("*") if p.is_file() and p.name != ckpt.MANIFEST)
    assert sorted(manifest["files"]) == [p.relative_to(step_dir).as_posix() for p in files]
    for p in files:
        entry = manifest["files"][p.relative_to(step_dir).as_posix()]
        assert entry == {
            "size": p.stat().st_size,
            "sha256": hashlib.sha256(p.read_bytes()).hexdigest(),
        }
    meta = json.loads((step_dir / "_CHECKPOINT_METADATA").read_text())
    assert meta["commit_timestamp_nsecs"] and meta["custom_metadata"] == {
        "recon_checksums": ckpt.MANIFEST
    }
    assert not list(step_dir.parent.glob("*.orbax-checkpoint-tmp*"))  # nothing left in the making
    assert ckpt.check_checksums(step_dir) is True


def test_save_model_only_round_trip(model_dir):
    path, original = model_dir
    _assert_manifest_of_final_bytes(path)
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
    _assert_manifest_of_final_bytes(ckpt.checkpoints_dir(tmp_path) / "7")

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
    ckpt.write_manifest(bad)  # stamped again: else the checksums report the edit, not the config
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
    with pytest.raises(UserError, match="damaged checkpoint \\(config/metadata: 9 bytes"):
        ckpt.load_model(bad)
    ckpt.write_manifest(bad)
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


def _biggest_data_file(step_dir, item="model"):
    files = [p for p in (step_dir / item / "ocdbt.process_0" / "d").iterdir() if p.is_file()]
    return max(files, key=lambda p: p.stat().st_size)


def _as_legacy(step_dir):
    """step_dir as this project wrote it before checksums: no manifest, none promised."""
    (step_dir / ckpt.MANIFEST).unlink()
    meta_path = step_dir / "_CHECKPOINT_METADATA"
    meta = json.loads(meta_path.read_text())
    meta["custom_metadata"] = {}
    meta_path.write_text(json.dumps(meta))


def _flip_bit(data: bytes, at: int, bit: int = 0x01) -> bytes:
    return data[:at] + bytes([data[at] ^ bit]) + data[at + 1 :]


def _truncate_biggest_data_file(step_dir, item="model"):
    """What a full disk or a killed copy leaves: the largest OCDBT data file of `item`, cut."""
    big = _biggest_data_file(step_dir, item)
    big.write_bytes(big.read_bytes()[:100])


def _zero_middle_of_biggest_data_file(step_dir, item="model"):
    """Bit rot: the middle half of the largest data file zeroed, its size kept. (In a legacy
    checkpoint, without checksums, 64 zeroed bytes went unnoticed at 6 of 25 offsets of that
    file: which array lies mid-file varies with the write order. A zeroed half always fails to
    decode: 0 of 11 offsets loaded. With a manifest, see test_small_corruption_is_reported_...)"""
    big = _biggest_data_file(step_dir, item)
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
def test_damaged_legacy_model_weights_are_reported_as_damage(model_dir, tmp_path, capsys, damage):
    # Without a manifest only what TensorStore notices is found: the array that fails to read.
    path, model = model_dir
    bad = tmp_path / "bad"
    shutil.copytree(path, bad)
    _as_legacy(bad)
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
    cut = _biggest_data_file(ckdir / "2").relative_to(ckdir / "2").as_posix()
    _truncate_biggest_data_file(ckdir / "2")
    abstract = ts.abstract_train_state(MODEL, tcfg)
    device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    capfd.readouterr()
    with pytest.raises(UserError) as e:
        ckpt.restore_train_state(mngr, 2, abstract, device, iter(data.to_iter_dataset()))
    msg = str(e.value)
    assert msg.startswith(f"{ckdir / '2'}: damaged checkpoint ({cut}: 100 bytes, "), msg
    _assert_clean_one_line(msg)
    assert "step 1" in msg  # the earlier complete checkpoint is named ...
    assert (ckdir / "2").is_dir() and ckpt.latest_step(tmp_path) == 2  # ... nothing deleted
    assert "Traceback" not in capfd.readouterr().err
    # step 1 is whole: the fallback the message offers works
    restored = ckpt.restore_train_state(mngr, 1, abstract, device, iter(data.to_iter_dataset()))
    assert int(restored.step) == int(state.step)
    # one flipped byte of the optimizer state: named, and there is nothing earlier to go back to
    opt = _biggest_data_file(ckdir / "1", "opt")
    good = opt.read_bytes()
    opt.write_bytes(_flip_bit(good, len(good) // 2))
    with pytest.raises(UserError) as e:
        ckpt.restore_train_state(mngr, 1, abstract, device, iter(data.to_iter_dataset()))
    rel = opt.relative_to(ckdir / "1").as_posix()
    assert str(e.value) == (
        f"{ckdir / '1'}: damaged checkpoint ({rel}: sha256 differs from {ckpt.MANIFEST}); there is"
        " no earlier checkpoint: delete or move away this step directory to train from step 0"
    )
    opt.write_bytes(good)
    # a step without its optimizer state says so, not "does not match the configured model"
    shutil.rmtree(ckdir / "1" / "opt")
    with pytest.raises(UserError) as e:
        ckpt.restore_train_state(mngr, 1, abstract, device, iter(data.to_iter_dataset()))
    msg = str(e.value)
    mngr.close()
    assert msg.startswith(f"{ckdir / '1'}: incomplete checkpoint"), msg
    assert "opt/" in msg and "does not match" not in msg and "\n" not in msg
    assert "no earlier checkpoint" in msg and f"--init-from {ckdir / '1'}" in msg  # its weights


# --- checksums: each step's manifest (recon_checksums.json) is checked before a restore


def test_small_corruption_is_reported_at_every_offset(model_dir, tmp_path, capsys):
    # 64 zeroed bytes went unnoticed at 6 of 25 offsets of this file before the manifest: now
    # every offset where they change the file, and a single flipped bit anywhere, is named.
    path, _ = model_dir
    bad = tmp_path / "bad"
    shutil.copytree(path, bad)
    big = _biggest_data_file(bad)
    good = big.read_bytes()
    want = (
        f"{bad}: damaged checkpoint ({big.relative_to(bad)}: sha256 differs from {ckpt.MANIFEST})"
    )
    tried = 0
    for k in range(25):
        at = (len(good) - 64) * k // 24
        zeroed = good[:at] + bytes(64) + good[at + 64 :]
        flipped = _flip_bit(good, at)
        for damaged in (zeroed, flipped):
            if damaged == good:  # 64 bytes that were zeros already: nothing changed
                continue
            big.write_bytes(damaged)
            with pytest.raises(UserError) as e:  # what load_model runs first (0.1 s less)
                ckpt.check_checksums(bad)
            assert str(e.value) == want, k
            tried += 1
    assert tried >= 45
    with pytest.raises(UserError, match=re.escape(want)):
        ckpt.load_model(bad)
    # one flipped bit in the middle of any file of the step, metadata and markers included
    for f in sorted(p for p in bad.rglob("*") if p.is_file() and p.name != ckpt.MANIFEST):
        data = f.read_bytes() if f != big else good
        f.write_bytes(_flip_bit(data, len(data) // 2, 0x80))
        with pytest.raises(UserError) as e:
            (ckpt.load_model if f.parent == bad else ckpt.check_checksums)(bad)
        want_f = f"{bad}: damaged checkpoint ({f.relative_to(bad)}: sha256 differs from "
        assert str(e.value) == want_f + f"{ckpt.MANIFEST})"
        f.write_bytes(data)
    ckpt.load_model(bad)  # all restored: loads
    # `recon predict` prints it as one line, nothing else on stderr
    big.write_bytes(zeroed)
    obs, goal = _png(tmp_path / "obs.png", 0), _png(tmp_path / "goal.png", 1)
    capsys.readouterr()
    argv = ["predict", "--checkpoint", str(bad), "--obs", str(obs), "--goal", str(goal)]
    assert cli.main(argv) == 2
    assert capsys.readouterr().err.strip() == f"recon predict: error: {want}"


def test_a_file_deleted_or_added_or_the_manifest_lost_is_reported(model_dir, tmp_path):
    path, _ = model_dir
    bad = tmp_path / "bad"
    shutil.copytree(path, bad)
    big = _biggest_data_file(bad)
    rel = big.relative_to(bad)
    good = big.read_bytes()
    big.unlink()
    with pytest.raises(UserError) as e:
        ckpt.load_model(bad)
    assert str(e.value) == f"{bad}: incomplete checkpoint ({rel} missing, {ckpt.MANIFEST} lists it)"
    big.write_bytes(good)
    extra = bad / "model" / "ocdbt.process_0" / "d" / "0123abcd"
    extra.write_bytes(b"x" * 64)
    with pytest.raises(UserError) as e:
        ckpt.load_model(bad)
    rel = extra.relative_to(bad)
    want = f"{bad}: damaged checkpoint ({rel}: a file {ckpt.MANIFEST} does not list)"
    assert str(e.value) == want
    extra.unlink()
    manifest = (bad / ckpt.MANIFEST).read_bytes()
    (bad / ckpt.MANIFEST).write_bytes(manifest[: len(manifest) // 2])
    with pytest.raises(UserError) as e:
        ckpt.load_model(bad)
    assert str(e.value).startswith(f"{bad}: damaged checkpoint ({ckpt.MANIFEST}: unreadable ("), (
        e.value
    )
    _assert_clean_one_line(str(e.value))
    # deleted, the manifest does not turn the checkpoint into an unverified legacy one: its
    # orbax metadata says it was saved with one
    (bad / ckpt.MANIFEST).unlink()
    with pytest.raises(UserError) as e:
        ckpt.load_model(bad)
    assert str(e.value) == f"{bad}: incomplete checkpoint ({ckpt.MANIFEST} missing)"
    (bad / ckpt.MANIFEST).write_bytes(manifest)
    assert ckpt.check_checksums(bad) is True
    ckpt.load_model(bad)


def test_a_killed_manifest_writes_leftover_is_neither_listed_nor_flagged(model_dir, tmp_path):
    # write_manifest writes .recon_checksums.json.tmp, then renames it: killed in between, the
    # leftover must not enter the next manifest (listed, then renamed away: "missing" forever)
    # nor make a step whose manifest holds look damaged.
    path, _ = model_dir
    step = tmp_path / "step"
    shutil.copytree(path, step)
    leftover = step / f".{ckpt.MANIFEST}.tmp"
    leftover.write_text("{half a manifest")
    assert ckpt.check_checksums(step) is True
    ckpt.write_manifest(step)
    assert f".{ckpt.MANIFEST}.tmp" not in json.loads((step / ckpt.MANIFEST).read_text())["files"]
    assert ckpt.check_checksums(step) is True
    ckpt.load_model(step)


def test_resuming_from_an_unusable_step_names_the_step_before(tmp_path):
    # The resume path reads the configs first: a step whose manifest is gone says which step to
    # fall back to, as restore_train_state does.
    tcfg = TrainConfig(batch_size=2)
    state = ts.init_train_state(MODEL, tcfg)
    mngr = ckpt.manager(tmp_path)
    for step in (1, 2):
        ckpt.save(mngr, step, state, MODEL, tcfg)
    mngr.wait_until_finished()
    mngr.close()
    ckdir = ckpt.checkpoints_dir(tmp_path)
    assert ckpt.read_resume_configs(tmp_path, 2)[0] == MODEL
    (ckdir / "2" / ckpt.MANIFEST).unlink()
    with pytest.raises(UserError) as e:
        ckpt.read_resume_configs(tmp_path, 2)
    assert str(e.value) == (
        f"{ckdir / '2'}: incomplete checkpoint ({ckpt.MANIFEST} missing); the previous checkpoint"
        " is step 1: delete or move away this step directory to resume from it"
    )


def test_legacy_checkpoints_without_manifest_still_load(model_dir, tmp_path):
    # What save_model_only wrote before checksums: plain orbax, no manifest, nothing promised.
    _, model = model_dir
    _, params, batch_stats = nnx.split(model, nnx.Param, nnx.BatchStat)
    legacy = tmp_path / "legacy"
    ocp.Checkpointer(ocp.CompositeCheckpointHandler()).save(
        legacy,
        args=ocp.args.Composite(
            model=ocp.args.StandardSave({"params": params, "batch_stats": batch_stats}),
            config=ocp.args.JsonSave(ckpt.configs_dict(MODEL)),
        ),
    )
    assert not (legacy / ckpt.MANIFEST).exists()
    assert ckpt.check_checksums(legacy) is False  # unverified, no error
    loaded, cfg = ckpt.load_model(legacy)
    assert cfg == MODEL
    for a, b in zip(leaves(nnx.state(model)), leaves(nnx.state(loaded)), strict=True):
        np.testing.assert_array_equal(a, b)
    # a legacy training step restores too, data iterator included
    tcfg = TrainConfig(batch_size=2)
    state = ts.init_train_state(MODEL, tcfg)
    data = grain.MapDataset.range(100).batch(2).repeat()
    it = iter(data.to_iter_dataset())
    next(it)
    mngr = ckpt.manager(tmp_path / "wd")
    ckpt.save(mngr, 1, state, MODEL, tcfg, it)
    mngr.wait_until_finished()
    _as_legacy(ckpt.checkpoints_dir(tmp_path / "wd") / "1")
    fresh = iter(data.to_iter_dataset())
    abstract = ts.abstract_train_state(MODEL, tcfg)
    device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    restored = ckpt.restore_train_state(mngr, 1, abstract, device, fresh)
    mngr.close()
    assert int(restored.step) == int(state.step)
    np.testing.assert_array_equal(next(fresh), next(it))


def test_a_save_cut_before_its_manifest_leaves_no_step(tmp_path, monkeypatch):
    # The manifest is written before orbax's rename publishes the step: a save that dies
    # before or while writing it leaves orbax's temporary directory, which is no step, so a
    # rerun resumes from the step before (and saves this step again over the leftover).
    tcfg = TrainConfig(batch_size=2)
    state = ts.init_train_state(MODEL, tcfg)
    it = iter(grain.MapDataset.range(100).batch(2).repeat().to_iter_dataset())
    mngr = ckpt.manager(tmp_path)
    ckpt.save(mngr, 1, state, MODEL, tcfg, it)
    mngr.wait_until_finished()

    def dies(step_dir):
        (step_dir / ckpt.MANIFEST).write_text('{"format": "recon_j')  # killed while writing
        raise OSError("killed")

    monkeypatch.setattr(ckpt, "write_manifest", dies)
    logging.getLogger("absl").disabled = True  # orbax logs the background thread's traceback
    try:
        ckpt.save(mngr, 2, state, MODEL, tcfg, it, force=True)
        with pytest.raises(OSError, match="killed"):
            mngr.wait_until_finished()
    finally:
        logging.getLogger("absl").disabled = False
    monkeypatch.undo()
    ckdir = ckpt.checkpoints_dir(tmp_path)
    assert sorted(p.name for p in ckdir.iterdir()) == ["1", "2.orbax-checkpoint-tmp"]
    assert ckpt.latest_step(tmp_path) == 1
    ckpt.save(mngr, 2, state, MODEL, tcfg, it, force=True)
    mngr.close()
    assert sorted(p.name for p in ckdir.iterdir()) == ["1", "2"]
    _assert_manifest_of_final_bytes(ckdir / "2")


def test_shipped_checkpoints_carry_manifests_that_hold():
    # Stamped with write_manifest from the bytes git holds (no retraining); 15 MB to hash.
    data = Path(__file__).resolve().parents[1] / "data"
    steps = sorted(p.parent for p in data.glob("*/_CHECKPOINT_METADATA"))
    assert len(steps) >= 7
    for step_dir in steps:
        assert ckpt.check_checksums(step_dir) is True, step_dir
