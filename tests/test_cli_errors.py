"""Every `recon` verb answers bad input with one line on stderr, a non-zero exit and no traceback.

Each case runs the real entry point as a subprocess (`python -m recon_jax.cli ...`, or
`python -m recon_jax.robot.predict` for the on-robot shim), so nothing of the test process (log
handlers, jax config) hides a traceback or an extra stderr line. The fixtures (a 64x48 model-only
checkpoint, a training workdir holding it as step 1, an ONNX export of it, a synthetic dataset,
garbage files) are made once for the module. No stderr line is ignored: every case must print
exactly the error line.
"""

import os
import shutil
import subprocess
import sys

import jax
import numpy as np
import pytest
from damaged_files import flip_member_byte
from flax import nnx
from PIL import Image

from recon_jax import checkpoint as ckpt
from recon_jax import graph as G
from recon_jax.config import ModelConfig
from recon_jax.data import synthetic
from recon_jax.export import export_model
from recon_jax.models.goal_model import LatentGoalModel

MODEL = ModelConfig(image_width=64, image_height=48, width=0.25, blocks=4)
ROBOT = "recon_jax.robot.predict"  # the JAX-free shim has its own entry point


def train(*extra, data="{data}", workdir="{tmp}/w"):
    return ["train", "--data", data, "--workdir", workdir, "--no-progress", *extra]


SMALL = [
    "--image-size",
    "64x48",
    "--width",
    "0.25",
    "--blocks",
    "4",
    "--batch-size",
    "4",
    "--steps",
    "1",
]
IMGS = ["--obs", "{img}", "--goal", "{img}"]

# (id, argv with {placeholders}, text the error line must contain). argv[0] == ROBOT runs the shim.
CASES = [
    # data: fails before jax is imported (cheap)
    ("data-stats-missing-dir", ["data", "stats", "{tmp}/nope"], "{tmp}/nope"),
    ("data-stats-val-fraction", ["data", "stats", "{data}", "--val-fraction", "1.5"],
     "--val-fraction"),
    ("data-cache-malformed-size", ["data", "cache", "{data}", "--image-size", "64"],
     "--image-size '64'"),
    ("data-rosbag-garbage", ["data", "import-rosbag", "{text}", "--image-topic", "/a",
                             "--cmd-topic", "/b", "--odom-topic", "/c", "--out", "{tmp}/o"],
     "{text}: not a readable rosbag"),
    ("data-synth-zero-steps", ["data", "synth", "{tmp}/s", "--steps", "0"], "--steps 0"),
    ("data-synth-negative-sessions", ["data", "synth", "{tmp}/s", "--sessions", "-1"],
     "--sessions -1"),
    ("data-synth-out-is-a-file", ["data", "synth", "{text}"], "{text}"),
    # train
    ("train-missing-data", train(data="{tmp}/nope"), "--data {tmp}/nope"),
    ("train-garbage-data", train(*SMALL, data="{garbage}"),
     "{garbage}/x.hdf5: unreadable"),
    ("train-malformed-size", train("--image-size", "64by48"), "--image-size '64by48'"),
    ("train-zero-width", train("--width", "0"), "--width 0"),
    ("train-zero-blocks", train("--blocks", "0"), "model.blocks must be an integer from 1 to 13"),
    ("train-twin", train(*SMALL, "--twin-share", "-1"), "--twin-share -1.0"),
    ("train-zero-steps", train(*SMALL[:-1], "0"), "--steps 0"),
    ("train-zero-action-weight", train(*SMALL, "--action-weight", "0"), "--action-weight 0.0"),
    ("train-photometric", train(*SMALL, "--photometric-share", "1.5"), "--photometric-share 1.5"),
    ("train-config-garbage", train("--config", "{text}"), "{text}: not a readable JSON"),
    ("train-config-zero-checkpoint-every", train(*SMALL, "--config", "{ckpt_every0}"),
     "{ckpt_every0}: train.checkpoint_every 0: must be >= 1"),
    ("train-config-val-fraction-one", train(*SMALL, "--config", "{val_all}"),
     "{val_all}: train.val_fraction 1.0: must be in [0, 1)"),
    ("train-config-negatives-inside-horizon", train(*SMALL, "--config", "{neg_near}"),
     "{neg_near}: train.negative_distance 40.0 must exceed train.max_horizon 60"),
    ("train-config-string-steps", train(*SMALL, "--config", "{steps_str}"),
     "{steps_str}: TrainConfig.steps must be int, got '100'"),
    ("train-workdir-is-a-file", train(*SMALL, workdir="{text}"), "{text}"),
    ("train-resume-other-width", train("--width", "0.5", workdir="{wd}"),
     "--width 0.5 conflicts with the checkpoint"),
    ("train-resume-other-size", train("--image-size", "96x64", workdir="{wd}"),
     "--image-size 96x64 conflicts with the checkpoint"),
    # predict
    ("predict-missing-checkpoint", ["predict", "--checkpoint", "{tmp}/nope"] + IMGS,
     "{tmp}/nope: checkpoint directory not found"),
    ("predict-damaged-checkpoint", ["predict", "--checkpoint", "{damaged}"] + IMGS,
     "{damaged}: damaged checkpoint ("),
    ("predict-export-is-no-checkpoint", ["predict", "--checkpoint", "{export}"] + IMGS,
     "{export}: no checkpoint found"),
    ("predict-obs-not-an-image",
     ["predict", "--checkpoint", "{ckpt}", "--obs", "{notimg}", "--goal", "{img}"],
     "{notimg}: not a readable image"),
    # collect / render (world generation imports mujoco, not jax)
    ("collect-zero-worlds", ["collect", "--out", "{tmp}/c", "--steps", "8", "--worlds", "0"],
     "--worlds"),
    ("collect-unknown-split", ["collect", "--out", "{tmp}/c", "--steps", "8", "--split", "test"],
     "--split: unknown split 'test'"),
    ("collect-unreadable-manifest", ["collect", "--out", "{collected}", "--steps", "8",
                                     "--worlds", "1", "--image-size", "32x24", "--no-progress"],
     "{collected}/collection.json: unreadable"),
    ("render-unknown-family", ["render", "--family", "moon", "--out", "{tmp}/r"],
     "--family: unknown family 'moon'"),
    # export and the on-robot shim
    ("export-unreadable-config", ["export", "--checkpoint", "{badconfig}", "--out", "{tmp}/e"],
     "{badconfig}"),
    ("export-frames-other-size",
     ["export", "--checkpoint", "{ckpt}", "--out", "{tmp}/e", "--frames", "{frames32}"],
     "parity frames: expected uint8 [N >= 1, (48, 64, 3)]"),
    ("export-frames-empty",
     ["export", "--checkpoint", "{ckpt}", "--out", "{tmp}/e", "--frames", "{empty_npy}"],
     "{empty_npy}: not a readable .npy array (EOFError"),
    ("export-frames-npz",
     ["export", "--checkpoint", "{ckpt}", "--out", "{tmp}/e", "--frames", "{frames_npz}"],
     "{frames_npz}: an .npz archive; expected one .npy array"),
    ("robot-incomplete-export", [ROBOT, "--export", "{noenc}"] + IMGS,
     "{noenc}/encoder.onnx: missing"),
    ("robot-obs-not-an-image", [ROBOT, "--export", "{export}", "--obs", "{notimg}",
                                "--goal", "{img}"], "{notimg}: not a readable image"),
    # explore / navigate / sweep
    ("explore-zero-worlds", ["explore", "--checkpoint", "{ckpt}", "--out", "{tmp}/x",
                             "--worlds", "0"], "--worlds"),
    ("explore-unknown-family", ["explore", "--checkpoint", "{ckpt}", "--out", "{tmp}/x",
                                "--family", "moon"], "--family: unknown family 'moon'"),
    ("explore-negative-delta1", ["explore", "--checkpoint", "{ckpt}", "--out", "{tmp}/x",
                                 "--delta1", "-1"], "--delta1: must be a finite number > 0"),
    ("explore-nan-edge-threshold", ["explore", "--checkpoint", "{ckpt}", "--out", "{tmp}/x",
                                    "--edge-threshold", "nan"], "--edge-threshold: must be"),
    ("explore-recent-over-shortlist", ["explore", "--checkpoint", "{ckpt}", "--out", "{tmp}/x",
                                       "--association-shortlist", "4", "--association-recent", "6"],
     "--association-recent: must be in 0..--association-shortlist (4), got 6"),
    ("explore-negative-look-trigger", ["explore", "--checkpoint", "{ckpt}", "--out", "{tmp}/x",
                                       "--look-trigger-steps", "-2"],
     "--look-trigger-steps: must be a finite number >= 0 steps, got -2.0"),
    ("explore-finetune-negatives-over-1", ["explore", "--checkpoint", "{ckpt}", "--out",
                                           "{tmp}/x", "--finetune-negatives", "1.5"],
     "--finetune-negatives: a share in [0, 1], got 1.5"),
    ("explore-negative-finetune-beta", ["explore", "--checkpoint", "{ckpt}", "--out", "{tmp}/x",
                                        "--finetune-beta", "-1"],
     "--finetune-beta: must be a finite number >= 0"),
    ("navigate-npy-is-no-graph", ["navigate", "--checkpoint", "{ckpt}", "--graph", "{frames32}",
                                  "--world", "0", "--out", "{tmp}/n"],
     "{frames32}: not a recon_jax graph"),
    ("navigate-truncated-graph", ["navigate", "--checkpoint", "{ckpt}", "--graph",
                                  "{graph_trunc}", "--world", "0", "--out", "{tmp}/n"],
     "{graph_trunc}: not a readable recon_jax graph .npz (BadZipFile: File is not a zip file)"),
    ("navigate-corrupt-graph", ["navigate", "--checkpoint", "{ckpt}", "--graph", "{graph_flip}",
                                "--world", "0", "--out", "{tmp}/n"],
     "{graph_flip}: not a readable recon_jax graph .npz (BadZipFile: Bad CRC-32 for file"),
    ("navigate-graph-other-size", ["navigate", "--checkpoint", "{ckpt}", "--graph", "{graph32}",
                                   "--world", "0", "--out", "{tmp}/n"],
     "graph images are 32x32 but the checkpoint's model expects 64x48"),
    ("sweep-unknown-method", ["sweep", "--checkpoint", "{ckpt}", "--out", "{tmp}/sw",
                              "--methods", "recon,nope"], "--methods: unknown method 'nope'"),
    # demo (runs explore, export and the shim on a shipped checkpoint)
    ("demo-missing-checkpoint", ["demo", "--checkpoint", "{tmp}/nope", "--out", "{tmp}/d"],
     "{tmp}/nope: shipped checkpoint not found"),
    ("demo-zero-worlds", ["demo", "--checkpoint", "{ckpt}", "--out", "{tmp}/d", "--worlds", "0"],
     "--worlds"),
]  # fmt: skip


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """Paths of the shared fixtures, by placeholder name."""
    root = tmp_path_factory.mktemp("cli_errors")
    # One jitted init: eager init of the two MobileNets costs ~10x more on a loaded CPU.
    graphdef, _ = nnx.split(nnx.eval_shape(lambda: LatentGoalModel(MODEL, rngs=nnx.Rngs(0))))
    state = jax.jit(lambda: nnx.split(LatentGoalModel(MODEL, rngs=nnx.Rngs(0)))[1])()
    model = nnx.merge(graphdef, state)
    f = {"ckpt": ckpt.save_model_only(model, MODEL, root / "ckpt")}
    export_model(model, MODEL, root / "export")
    f["export"] = root / "export"
    f["noenc"] = root / "export_noenc"
    shutil.copytree(f["export"], f["noenc"])
    (f["noenc"] / "encoder.onnx").unlink()
    # A training workdir whose only checkpoint (step 1) is the 64x48, width 0.25 model.
    f["wd"] = root / "wd"
    shutil.copytree(f["ckpt"], ckpt.checkpoints_dir(f["wd"]) / "1")
    assert ckpt.latest_step(f["wd"]) == 1
    # Damaged weights (every tensorstore chunk truncated) and an unparsable config.
    f["damaged"] = root / "damaged"
    shutil.copytree(f["ckpt"], f["damaged"])
    chunks = [
        p for p in (f["damaged"] / "model").rglob("*") if p.is_file() and p.parent.name == "d"
    ]
    assert chunks
    for p in chunks:
        p.write_bytes(p.read_bytes()[:7])
    f["badconfig"] = root / "badconfig"
    shutil.copytree(f["ckpt"], f["badconfig"])
    (f["badconfig"] / "config" / "metadata").write_text('{"model": ')
    f["data"] = root / "data"
    synthetic.write_synthetic_dataset(f["data"], sessions=2, files_per_session=1, num_steps=12)
    f["text"] = root / "notes.hdf5"
    f["text"].write_text("not an HDF5 file\n")
    f["ckpt_every0"] = root / "ckpt_every0.json"
    f["ckpt_every0"].write_text('{"train": {"checkpoint_every": 0}}')
    f["val_all"] = root / "val_all.json"
    f["val_all"].write_text('{"train": {"val_fraction": 1.0}}')
    f["neg_near"] = root / "neg_near.json"
    f["neg_near"].write_text('{"train": {"max_horizon": 60, "negative_fraction": 0.25}}')
    f["steps_str"] = root / "steps_str.json"
    f["steps_str"].write_text('{"train": {"steps": "100"}}')
    f["garbage"] = root / "garbage"
    f["garbage"].mkdir()
    (f["garbage"] / "x.hdf5").write_text("not an HDF5 file either\n")
    f["img"] = root / "img.png"
    Image.fromarray(np.full((48, 64, 3), 128, np.uint8)).save(f["img"])
    f["notimg"] = root / "notimg.png"
    f["notimg"].write_text("a text file with an image name\n")
    f["frames32"] = root / "frames32.npy"
    np.save(f["frames32"], np.zeros((2, 32, 32, 3), np.uint8))
    f["graph32"] = root / "graph32.npz"
    G.save_graph(f["graph32"], G.init_graph(4, (32, 32, 3)))  # a graph of 32x32 images
    f["empty_npy"] = root / "empty.npy"
    f["empty_npy"].write_bytes(b"")
    f["frames_npz"] = root / "frames.npz"
    np.savez(f["frames_npz"], frames=np.zeros((2, 48, 64, 3), np.uint8))
    good = f["graph32"].read_bytes()
    f["graph_trunc"] = root / "graph_trunc.npz"
    f["graph_trunc"].write_bytes(good[: len(good) // 2])
    f["graph_flip"] = root / "graph_flip.npz"
    f["graph_flip"].write_bytes(good)
    flip_member_byte(f["graph_flip"], "node_obs.npy")
    # A collection folder with a data file and a manifest cut short (a full disk, a bad copy).
    f["collected"] = root / "collected"
    f["collected"].mkdir()
    (f["collected"] / "jackal_2030-01-01-00-00-00_0_r00.hdf5").write_bytes(b"data")
    (f["collected"] / "collection.json").write_text('{"seed": 0, "split": "tra')
    return {k: str(v) for k, v in f.items()}


def _run(argv: list[str]) -> subprocess.CompletedProcess:
    module = argv[0] if argv[0] == ROBOT else "recon_jax.cli"
    args = argv[1:] if argv[0] == ROBOT else argv
    env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS="")
    return subprocess.run(
        [sys.executable, "-m", module, *args],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )


@pytest.mark.parametrize("argv, expected", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_input_is_one_line(argv, expected, files, tmp_path):
    values = {**files, "tmp": str(tmp_path)}
    res = _run([a.format(**values) for a in argv])
    everything = res.stdout + res.stderr
    assert res.returncode != 0, everything[-2000:]
    assert "Traceback" not in everything, everything[-3000:]
    lines = res.stderr.splitlines()
    assert len(lines) == 1 and lines[0].strip(), res.stderr[-2000:]
    verb = "recon_jax.robot.predict" if argv[0] == ROBOT else f"recon {argv[0]}"
    assert lines[0].startswith(f"{verb}: error: "), lines[0]
    assert expected.format(**values) in lines[0], lines[0]


def test_collect_refuses_an_unreadable_manifest_and_touches_nothing(tmp_path):
    """Data files and an unreadable collection.json: no check of the settings is possible, so
    collect stops before writing anything (it appended chunks of another image size and
    rewrote the manifest)."""
    from recon_jax.errors import UserError
    from recon_jax.sim.collect import collect
    from recon_jax.sim.scenes import generate_worlds

    worlds = generate_worlds(1, split="train", seed=0)
    data = tmp_path / "jackal_2030-01-01-00-00-00_0_r00.hdf5"
    data.write_bytes(b"frames")
    manifest = tmp_path / "collection.json"
    for text in (b'{"seed": 0, "image_size": [16', b"\xff\xfe\x00garbage", b"[1, 2]"):
        manifest.write_bytes(text)
        before = sorted((p.name, p.read_bytes()) for p in tmp_path.iterdir())
        with pytest.raises(UserError, match=r"collection\.json: unreadable .*new --out"):
            collect(tmp_path, worlds, steps=8, image_size=(32, 24), progress=False)
        assert sorted((p.name, p.read_bytes()) for p in tmp_path.iterdir()) == before
