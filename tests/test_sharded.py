"""`recon explore --devices D` / `--shard K/D` (recon_jax/sharded.py).

Three layers, cheapest first: the pure pieces (argv filtering, --shard parsing, merging rows, GPU
pinning); the launcher with fake children (a small script writing shard outputs, so failures,
relaying, resuming and "the parent never imports jax" are checked in ~1 s); and one real run of
3 worlds over 2 CPU children with the hand-set model of tests/test_cli_explore.py, rerun after
deleting one shard. A real child costs a jax import, a trace and a compile (~30-50 s on 2 cores;
the rerun one ~25 s with the compile cache the first round filled).
"""

import contextlib
import io
import json
import shutil
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from recon_jax import cli, sharded
from recon_jax.checkpoint import save_model_only
from recon_jax.config import ModelConfig
from recon_jax.errors import UserError
from recon_jax.models.goal_model import LatentGoalModel

# blocks=4 (2026-12-25): a third of the 13-block model's compile time, the same layer types.
# Figures this file's comments quote as measured before that date came from the 13-block
# model; its assertions were rerun with 4 blocks and pass.
MCFG = ModelConfig(image_width=64, image_height=48, width=0.25, blocks=4)
# 0.2 min = 6 cycles of 2 s; pictures for world 0 only (PNG drawing is slow on CPU).
ARGS = ["--worlds", "3", "--seed", "1", "--goal-distance", "4", "--size-m", "30", "--horizon-s",
        "2", "--max-minutes", "0.2", "--nav-max-minutes", "0.1", "--capacity", "8",
        "--no-finetune", "--frames", "2", "--max-pictures", "1"]  # fmt: skip


def _main(argv):
    """(exit code, stdout, stderr) of cli.main(argv) in this process."""
    stdout, stderr = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        try:
            rc = cli.main(argv)
        except SystemExit as e:  # argparse errors
            rc = e.code
    return rc, stdout.getvalue(), stderr.getvalue()


# --- pure pieces -------------------------------------------------------------------------------


def test_strip_flags():
    argv = ["explore", "--checkpoint", "c", "--devices", "2", "--worlds=3", "--out", "o",
            "--devices=4", "--out=p", "--dev", "3", "--ou", "q", "--shard", "0/2",
            "--seed", "1"]  # fmt: skip
    kept = ["explore", "--checkpoint", "c", "--worlds=3", "--seed", "1"]
    assert sharded.strip_flags(argv) == kept
    assert sharded.strip_flags(["--out", "o", "--seed", "2"], ("--out",)) == ["--seed", "2"]


def test_parse_shard_and_worlds():
    assert sharded.parse_shard("1/3", 7) == (1, 3)
    assert sharded.shard_worlds(1, 3, 7) == [1, 4]
    assert sharded.shard_worlds(0, 3, 7) == [0, 3, 6]
    for text, msg in (("1", "expected K/D"), ("a/b", "expected K/D"), ("2/2", "0 <= K < D"),
                      ("-1/2", "0 <= K < D"), ("0/8", "D must be <= --worlds")):  # fmt: skip
        with pytest.raises(UserError, match=msg):
            sharded.parse_shard(text, 7)


def test_merge_rows_sorts_and_refuses_duplicates_and_gaps():
    shard0 = [{"world": 0, "sct": 0.5}, {"world": 2, "sct": 0.1}]
    shard1 = [{"world": 1, "sct": 0.3}]
    assert [r["world"] for r in sharded.merge_rows([shard0, shard1], 3)] == [0, 1, 2]
    with pytest.raises(UserError, match="world 2 is in shards 0 and 1"):
        sharded.merge_rows([shard0, [*shard1, {"world": 2}]], 3)
    with pytest.raises(UserError, match=r"missing \[3\]"):
        sharded.merge_rows([shard0, shard1], 4)
    with pytest.raises(UserError, match=r"unexpected \[2\]"):
        sharded.merge_rows([shard0, shard1], 2)


def test_device_envs(monkeypatch):
    monkeypatch.delenv("RECON_SHARD_ENV_VAR", raising=False)
    monkeypatch.setenv("JAX_PLATFORMS", "cpu")
    assert sharded.device_envs(2) == [{}, {}]
    monkeypatch.setenv("JAX_PLATFORMS", "")
    monkeypatch.setattr(sharded.shutil, "which", lambda name: None)  # no nvidia-smi
    assert sharded.device_envs(2) == [{}, {}]
    monkeypatch.setattr(sharded.shutil, "which", lambda name: "/usr/bin/" + name)
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "4,5,6")  # already narrowed: pick from those
    assert sharded.device_envs(2) == [{"CUDA_VISIBLE_DEVICES": "4"}, {"CUDA_VISIBLE_DEVICES": "5"}]
    with pytest.raises(UserError, match="4 shards but 3 GPUs"):
        sharded.device_envs(4)
    monkeypatch.delenv("CUDA_VISIBLE_DEVICES")
    monkeypatch.setattr(sharded, "_nvidia_gpus", lambda: ["0", "1"])
    assert sharded.device_envs(2)[1] == {"CUDA_VISIBLE_DEVICES": "1"}
    monkeypatch.setenv("RECON_SHARD_ENV_VAR", "ROCR_VISIBLE_DEVICES")
    assert sharded.device_envs(3)[2] == {"ROCR_VISIBLE_DEVICES": "2"}


def test_bad_shard_and_devices_are_one_line(tmp_path):
    base = ["explore", "--checkpoint", str(tmp_path / "unused"), "--worlds", "3",
            "--out", str(tmp_path / "o")]  # fmt: skip
    for extra, msg in (
        (["--shard", "two"], "--shard: expected K/D such as 0/4, got 'two'"),
        (["--shard", "3/3"], "--shard: need 0 <= K < D, got 3/3"),
        (["--shard", "0/4"], "--shard: 4 shards for 3 worlds"),
        (["--devices", "0"], "--devices: need 1 <= D <= --worlds 3, got 0"),
        (["--devices", "4"], "--devices: need 1 <= D <= --worlds 3, got 4"),
        (["--devices", "2", "--shard", "0/2"], "--devices: starts its own --shard children"),
        (["--devices", "x"], "invalid int value: 'x'"),
    ):
        rc, _, err = _main([*base, *extra])
        assert rc == 2 and len(err.strip().splitlines()) == 1, err
        assert msg in err, err
    assert not (tmp_path / "o").exists()


# --- the launcher, with fake children ----------------------------------------------------------

FAKE_CHILD = """
import json, pathlib, sys
from recon_jax.sharded import strip_flags
argv = sys.argv[1:]
arg = lambda name: argv[argv.index(name) + 1]
out, n = pathlib.Path(arg("--out")), int(arg("--worlds"))
k, d = map(int, arg("--shard").split("/"))
print(f"exploring shard {k}", file=sys.stderr)
print("a table on stdout")
if (pathlib.Path(arg("--checkpoint")) / f"fail{k}").exists():
    print("Traceback (most recent call last):", file=sys.stderr)
    print("recon explore: error: boom", file=sys.stderr)
    sys.exit(2)
worlds = list(range(k, n, d))
for i in worlds:
    (out / f"world_{i}").mkdir()
    (out / f"world_{i}" / "episode.json").write_text(json.dumps({"world": i, "shard": k}))
rows = [{"world": i, "family": "f", "goal_distance_m": 1.0 * i, "success": True} for i in worlds]
(out / "results.json").write_text(json.dumps(rows))
cfg = {"spec": {"split": "heldout", "seed": 0}, "shard": f"{k}/{d}", "shard_worlds": worlds,
       "shard_argv": strip_flags(argv), "finetuned_checkpoint": str(out / "finetuned")}
(out / "config.json").write_text(json.dumps(cfg))
"""

# The parent in its own process, children swapped for FAKE_CHILD; it must not import jax.
PARENT = (
    "import sys; from recon_jax import cli, sharded; sharded.CHILD[:] = [sys.executable, {fake!r}];"
    " rc = cli.main(sys.argv[1:]); assert 'jax' not in sys.modules, 'the parent imported jax';"
    " sys.exit(rc)"
)


def test_launcher_relays_fails_resumes_and_merges(tmp_path):
    fake = tmp_path / "fake_child.py"
    fake.write_text(FAKE_CHILD)
    ck, out = tmp_path / "ck", tmp_path / "out"
    ck.mkdir()
    argv = ["explore", "--checkpoint", str(ck), "--worlds", "5", "--devices", "3",
            "--out", str(out)]  # fmt: skip

    def parent(*extra):
        code = PARENT.format(fake=str(fake))
        cmd = [sys.executable, "-c", code, *argv, *extra]
        return subprocess.run(cmd, capture_output=True, text=True, timeout=120)

    (ck / "fail1").touch()
    res = parent()
    assert res.returncode == 2, res.stderr
    lines = res.stderr.splitlines()
    assert "Traceback" not in res.stderr.replace("[shard 1] Traceback", "")
    assert all(ln.startswith("[shard ") for ln in lines[:-1]), lines
    assert {f"[shard {k}] exploring shard {k}" for k in range(3)} <= set(lines)
    log1 = out / "shards" / "1" / "log.txt"
    assert lines[-1] == (
        f"recon explore: error: shard 1/3 failed (exit 2): boom; log {log1}; "
        "finished shards are kept, rerun to resume"
    )
    assert "a table on stdout" in log1.read_text() and "error: boom" in log1.read_text()
    assert (out / "shards" / "0" / "results.json").is_file() and not (out / "results.json").exists()

    (ck / "fail1").unlink()
    res = parent()
    assert res.returncode == 0, res.stderr
    assert "[shard 0] skipped" in res.stderr and "[shard 2] skipped" in res.stderr
    assert "[shard 1] exploring shard 1" in res.stderr and "exploring shard 0" not in res.stderr
    rows = json.loads((out / "results.json").read_text())
    assert [r["world"] for r in rows] == [0, 1, 2, 3, 4]
    for i in range(5):
        assert json.loads((out / f"world_{i}" / "episode.json").read_text())["shard"] == i % 3
        assert not (out / "shards" / str(i % 3) / f"world_{i}").exists()  # moved up
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["shards"] == 3 and "shard" not in cfg and "shard_worlds" not in cfg
    assert cfg["shard_configs"] == [f"shards/{k}/config.json" for k in range(3)]
    # each world's fine-tuned weights are its own shard's (shard 0's were shown for all)
    assert "finetuned_checkpoint" not in cfg
    assert cfg["finetuned_checkpoint_of_world"] == {
        str(i): str(out / "shards" / str(i % 3) / "finetuned") for i in range(5)}  # fmt: skip
    assert "mean (5)" in res.stdout

    res = parent()  # everything finished: merges again, same file
    assert res.returncode == 0 and res.stderr.count("skipped") == 3, res.stderr
    assert json.loads((out / "results.json").read_text()) == rows

    for extra in (["--seed", "2"], ["--devices", "2"]):  # other flags, other D: refuse to mix
        res = parent(*extra)
        assert res.returncode == 2 and len(res.stderr.splitlines()) == 1, res.stderr
        assert "made with other flags" in res.stderr


# --- real children on CPU ----------------------------------------------------------------------


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """The hand-set model of tests/test_cli_explore.py: drives forward, never believes it
    arrived."""
    # One jitted init (as in tests/test_cli_errors.py): eager init costs ~10 s on 2 cores.
    graphdef, _ = nnx.split(nnx.eval_shape(lambda: LatentGoalModel(MCFG, rngs=nnx.Rngs(0))))
    state = jax.jit(lambda: nnx.split(LatentGoalModel(MCFG, rngs=nnx.Rngs(0)))[1])()
    model = nnx.merge(graphdef, state)
    head = model.decoder_head
    head.kernel[...] = head.kernel[...].at[:, :3].set(0.0)
    head.bias[...] = head.bias[...].at[:3].set(jnp.array([1.0, 0.4, 3.0]))
    return save_model_only(model, MCFG, tmp_path_factory.mktemp("ckpt") / "model")


@pytest.fixture(scope="module")
def child_env(tmp_path_factory):
    """Children on CPU with a plain XLA (conftest's 4 virtual devices are for this process),
    fewer optimisations, and a compile cache so a rerun shard skips most of its compile."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("JAX_PLATFORMS", "cpu")
        mp.setenv("XLA_FLAGS", "")
        mp.setenv("JAX_DISABLE_MOST_OPTIMIZATIONS", "true")
        mp.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path_factory.mktemp("jax_cache")))
        yield


@pytest.fixture(scope="module")
def sharded_run(checkpoint, child_env, tmp_path_factory):
    out = tmp_path_factory.mktemp("sharded")
    argv = ["explore", "--checkpoint", str(checkpoint), *ARGS, "--devices", "2", "--out", str(out)]
    rc, stdout, stderr = _main(argv)
    assert rc == 0, stderr
    return argv, out, stdout, stderr


@pytest.mark.slow
def test_sharded_run_merges_the_shards(sharded_run):
    _, out, stdout, stderr = sharded_run
    rows = json.loads((out / "results.json").read_text())
    assert [r["world"] for r in rows] == [0, 1, 2]
    shard_rows = [json.loads((out / f"shards/{k}/results.json").read_text()) for k in (0, 1)]
    assert [[r["world"] for r in s] for s in shard_rows] == [[0, 2], [1]]
    for r in rows:
        assert r == next(s for s in shard_rows[r["world"] % 2] if s["world"] == r["world"])
        assert r["exploration_time_s"] == 12.0 and r["graph_nodes"] == 7
    # Worlds, starts and goals are those of the full batch.
    from recon_jax.episodes import EpisodeSpec, build_episodes

    spec = EpisodeSpec(num_worlds=3, seed=1, goal_distance_m=4.0, size_m=30.0)
    full = build_episodes(spec, (MCFG.image_width, MCFG.image_height))
    for i in range(3):
        ep = json.loads((out / f"world_{i}" / "episode.json").read_text())
        assert ep["world"] == i and ep["family"] == full.worlds.family[i]
        np.testing.assert_allclose(ep["start"], full.starts[i], atol=1e-6)
        np.testing.assert_allclose(ep["goal"], full.goals[i], atol=1e-6)
        assert (out / f"world_{i}" / "graph.npz").is_file()
        assert (out / f"world_{i}" / "map.png").is_file() == (i == 0)  # --max-pictures 1
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["shards"] == 2 and cfg["spec"]["num_worlds"] == 3
    shard1 = json.loads((out / "shards" / "1" / "config.json").read_text())
    assert shard1["shard"] == "1/2" and shard1["shard_worlds"] == [1]
    assert "[shard 0] explore: cycle 6/6" in stderr and "[shard 1] explore: cycle 6/6" in stderr
    assert "mean (3)" in stdout and "2 shards" in stdout


@pytest.mark.slow
def test_rerun_runs_only_the_missing_shard(sharded_run):
    argv, out, _, _ = sharded_run
    before = (out / "results.json").read_text()
    log0 = (out / "shards" / "0" / "log.txt").read_text()
    (out / "shards" / "1" / "results.json").unlink()
    shutil.rmtree(out / "world_1")
    rc, stdout, stderr = _main(argv)
    assert rc == 0, stderr
    assert "[shard 0] skipped" in stderr and "[shard 0] explore" not in stderr
    assert "[shard 1] explore: cycle 6/6" in stderr
    assert (out / "shards" / "0" / "log.txt").read_text() == log0
    assert (out / "results.json").read_text() == before
    assert (out / "world_1" / "graph.npz").is_file() and "mean (3)" in stdout
