"""`recon explore` / `recon navigate` end to end on the real MJX env (CPU), and their errors.

The checkpoint is a tiny 64x48 model whose decoder head is set by hand to drive forward on an
arc (v = 1 m/s, w = 0.4 rad/s) and to predict 30 steps to any goal: the agent never believes it
arrived, so it explores until the time limit, grows its graph one node per cycle, and the
navigation phase drives too. Everything else is the untrained network.
"""

import contextlib
import io
import json
import os
import shutil
import signal

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from PIL import Image

from recon_jax import cli
from recon_jax import graph as G
from recon_jax.checkpoint import save_model_only
from recon_jax.config import ModelConfig
from recon_jax.models.goal_model import LatentGoalModel

MCFG = ModelConfig(image_width=64, image_height=48, width=0.25, blocks=4)
WORLD_ARGS = ["--seed", "1", "--goal-distance", "4", "--size-m", "30", "--horizon-s", "2"]
# 0.2 min = 12 s = 6 cycles of 2 s; navigation 0.1 min = 3 cycles.
EXPLORE_ARGS = ["--worlds", "2", *WORLD_ARGS, "--max-minutes", "0.2", "--nav-max-minutes",
                "0.1", "--capacity", "8", "--no-finetune", "--frames", "4"]  # fmt: skip


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    model = LatentGoalModel(MCFG, rngs=nnx.Rngs(0))
    head = model.decoder_head
    head.kernel[...] = head.kernel[...].at[:, :3].set(0.0)
    head.bias[...] = head.bias[...].at[:3].set(jnp.array([1.0, 0.4, 3.0]))
    return save_model_only(model, MCFG, tmp_path_factory.mktemp("ckpt") / "model")


@pytest.fixture(scope="module", autouse=True)
def fast_compiles():
    """~30% less XLA:CPU compile time (measured); restored for the other test modules."""
    old = jax.config.read("jax_disable_most_optimizations")
    jax.config.update("jax_disable_most_optimizations", True)
    yield
    jax.config.update("jax_disable_most_optimizations", old)


@pytest.fixture(scope="module")
def explored(checkpoint, tmp_path_factory):
    """(output directory, what the command printed on stdout, on stderr)."""
    out = tmp_path_factory.mktemp("explore")
    stdout, stderr = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        rc = cli.main(
            ["explore", "--checkpoint", str(checkpoint), *EXPLORE_ARGS, "--out", str(out)]
        )
    assert rc == 0, stderr.getvalue()
    return out, stdout.getvalue(), stderr.getvalue()


def test_explore_writes_sane_results(explored):
    explored, printed_out, printed_err = explored
    rows = json.loads((explored / "results.json").read_text())
    assert [r["world"] for r in rows] == [0, 1]
    text = (explored / "config.json").read_text()
    cfg = json.loads(text)
    # strict JSON: feasible_max_steps off (inf) is null, and navigate reads it back as inf
    assert "Infinity" not in text and cfg["explore"]["feasible_max_steps"] is None
    assert cfg["explore"]["max_linear"] == 1.5 and cfg["explore"]["control_hz"] == 4.0
    assert cfg["env"]["image_width"] == 64 and cfg["env"]["image_height"] == 48
    assert cfg["explore"]["association_dtype"] == "float32"  # the default
    assert cfg["explore"]["frontier_includes_current"] is False  # the default (flag absent)
    args = cli.build_parser().parse_args(
        ["explore", "--checkpoint", "c", "--out", "o", "--frontier-includes-current"]
    )
    assert args.frontier_includes_current is True
    for r in rows:
        for k in ("world", "family", "goal_distance_m", "success", "exploration_time_s",
                  "navigation_time_s", "sct", "graph_nodes", "explore_success", "explore_sct",
                  "t_star_s", "area_covered_m2", "overflow", "closest_approach_m",
                  "first_within_radius_s", "end_distance_m"):  # fmt: skip
            assert k in r, k
        # Closest approach: the least distance from the saved route to the saved goal.
        world_dir = explored / f"world_{r['world']}"
        goal_xy = np.asarray(json.loads((world_dir / "episode.json").read_text())["goal"])[:2]
        route = np.load(world_dir / "trajectory.npy")[:, :2]
        expect = np.linalg.norm(route - goal_xy, axis=1).min()
        assert r["closest_approach_m"] == pytest.approx(expect, abs=1e-4)
        end = np.linalg.norm(route[-1] - goal_xy)
        assert r["end_distance_m"] == pytest.approx(end, abs=1e-4)
        assert r["closest_approach_m"] <= r["goal_distance_m"] + 1e-5
        assert isinstance(r["success"], bool) and isinstance(r["explore_success"], bool)
        assert r["goal_distance_m"] == pytest.approx(4.0, abs=1e-5)
        # Never believes it arrived: explores for the whole limit, one node per cycle.
        assert not r["believed_at_goal"] and r["exploration_time_s"] == 12.0
        assert 0 < r["navigation_time_s"] <= 6.0
        assert r["graph_nodes"] == 1 + 6 and not r["overflow"]
        assert 0.0 <= r["sct"] <= 1.0 and 0.0 < r["t_star_s"] < 12.0
        assert r["area_covered_m2"] > 4.0  # it drove: more than the 1 m disc around the start
        d = explored / f"world_{r['world']}"
        g = G.load_graph(d / "graph.npz")
        assert int(g.num_nodes) == r["graph_nodes"] and G.check_graph(g) == []
        tr = np.load(d / "trajectory.npy")
        assert tr.shape == (1 + 48, 3) and np.isfinite(tr).all()
        # Node poses are poses of the route (the start, then each cycle's endpoint).
        nodes = np.asarray(g.node_pose)[np.asarray(g.valid)]
        np.testing.assert_allclose(nodes, tr[::8], atol=1e-5)
        nav = np.load(d / "nav_trajectory.npy")
        assert nav.shape == (1 + round(r["navigation_time_s"] * 4), 3)
        for png, min_size in (("map.png", (600, 400)), ("camera_strip.png", (300, 100))):
            with Image.open(d / png) as im:
                assert im.size[0] >= min_size[0] and im.size[1] >= min_size[1]
                assert np.asarray(im.convert("L")).std() > 10  # not blank
    # The summary table (per world + mean) and the progress lines.
    assert "mean (2)" in printed_out and "SCT" in printed_out
    assert "explore: cycle 6/6, 0/2 worlds finished, 0.2 simulated min" in printed_err


def test_navigate_reuses_a_saved_graph(explored, checkpoint, tmp_path):
    explored = explored[0]
    graph = explored / "world_1" / "graph.npz"
    rc = cli.main(["navigate", "--checkpoint", str(checkpoint), "--graph", str(graph),
                   "--world", "1", "--nav-max-minutes", "0.1", "--frames", "2",
                   "--out", str(tmp_path)])  # fmt: skip
    assert rc == 0
    (row,) = json.loads((tmp_path / "results.json").read_text())
    first = json.loads((explored / "results.json").read_text())[1]
    assert row["world"] == 1 and row["family"] == first["family"]
    assert row["graph_nodes"] == first["graph_nodes"]
    assert row["t_star_s"] == pytest.approx(first["t_star_s"])
    assert isinstance(row["success"], bool) and 0 < row["navigation_time_s"] <= 6.0
    assert (tmp_path / "world_1" / "map.png").is_file()
    # Alg. 2 ran as in the exploration: its H (2 s, no --horizon-s here) and settings.
    ran = json.loads((tmp_path / "config.json").read_text())["explore"]
    explored_cfg = json.loads((explored / "config.json").read_text())["explore"]
    assert ran["horizon_s"] == 2.0 and ran["finetune"] is False
    for k in (
        "delta1",
        "nav_edges",
        "goal_servo",
        "final_spin",
        "stop_confirm_steps",
        "eps",
        "feasible_max_steps",
    ):
        assert ran[k] == explored_cfg[k], k
    nav = np.load(tmp_path / "world_1" / "nav_trajectory.npy")
    np.testing.assert_allclose(nav[0], np.load(explored / "world_1" / "trajectory.npy")[0])


def test_navigate_takes_the_explorations_settings(explored, checkpoint, tmp_path):
    # An exploration made with other Alg. 2 settings (its config.json edited): navigate uses
    # them, and --horizon-s still overrides H.
    src = explored[0]
    copy = tmp_path / "explored"
    shutil.copytree(src / "world_1", copy / "world_1")
    saved = json.loads((src / "config.json").read_text())
    saved["explore"].update(nav_edges="driven", delta1=3.0, final_spin=True, capacity=999)
    (copy / "config.json").write_text(json.dumps(saved))
    out = tmp_path / "nav"
    rc = cli.main(["navigate", "--checkpoint", str(checkpoint), "--graph",
                   str(copy / "world_1" / "graph.npz"), "--world", "1", "--horizon-s", "1",
                   "--nav-max-minutes", "0.05", "--frames", "2", "--out", str(out)])  # fmt: skip
    assert rc == 0
    ran = json.loads((out / "config.json").read_text())["explore"]
    assert ran["nav_edges"] == "driven" and ran["delta1"] == 3.0 and ran["final_spin"] is True
    assert ran["horizon_s"] == 1.0 and ran["capacity"] == 8  # the flag; the graph's slots
    from recon_jax.commands.navigate import saved_exploration

    assert saved_exploration(copy / "world_1" / "graph.npz")["feasible_max_steps"] == float("inf")


def _error(argv, capsys):
    try:
        rc = cli.main(argv)
    except SystemExit as e:  # argparse errors
        rc = e.code
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1, err
    return err


def test_bad_input_is_one_line_exit_2(explored, checkpoint, tmp_path, capsys):
    explored = explored[0]
    ck = ["--checkpoint", str(checkpoint)]
    out = ["--out", str(tmp_path / "o")]
    assert "checkpoint directory not found" in _error(
        ["explore", "--checkpoint", str(tmp_path / "nope"), "--worlds", "1", *out], capsys
    )
    assert "--worlds" in _error(["explore", *ck, "--worlds", "0", *out], capsys)
    assert "--goal-distance" in _error(["explore", *ck, "--goal-distance", "-3", *out], capsys)
    assert "--max-minutes" in _error(["explore", *ck, "--max-minutes", "-1", *out], capsys)
    assert "--capacity" in _error(["explore", *ck, "--capacity", "1", *out], capsys)
    assert "--family" in _error(["explore", *ck, "--family", "moon", *out], capsys)
    assert "invalid int" in _error(["explore", *ck, "--worlds", "two", *out], capsys)
    assert "--association-dtype" in _error(
        ["explore", *ck, "--association-dtype", "float16", *out], capsys
    )
    # An --out where nothing can be written is refused before any work (not at the run's end).
    a_file = tmp_path / "a_file"
    a_file.write_text("")
    assert "not a directory" in _error(
        ["explore", *ck, "--worlds", "1", "--out", str(a_file)], capsys
    )
    graph = ["--graph", str(explored / "world_0" / "graph.npz")]
    navigate_to_file = ["navigate", *ck, "--world", "0", *graph, "--out", str(a_file)]
    assert "not a directory" in _error(navigate_to_file, capsys)
    if os.geteuid() != 0:  # root writes through a read-only mode
        locked = tmp_path / "locked"
        locked.mkdir(mode=0o500)
        assert "cannot write there" in _error(
            ["explore", *ck, "--worlds", "1", "--out", str(locked / "o")], capsys
        )
    # A graph whose node images are 32x32 does not fit a 64x48 model.
    small = tmp_path / "small.npz"
    g, _ = G.add_node(G.init_graph(4, (32, 32, 3)), jnp.zeros((32, 32, 3), jnp.uint8),
                      jnp.zeros(3), jnp.zeros(4), jnp.zeros(4), 20.0)  # fmt: skip
    G.save_graph(small, g)
    nav = ["navigate", *ck, "--world", "0", *out]
    assert "32x32" in _error([*nav, "--graph", str(small)], capsys)
    assert "graph file not found" in _error([*nav, "--graph", str(tmp_path / "x.npz")], capsys)
    # The graph of world 1 is refused for world 0.
    assert "world 1" in _error([*nav, "--graph", str(explored / "world_1" / "graph.npz")], capsys)


def test_association_dtype_reaches_the_explore_config(checkpoint, tmp_path, monkeypatch):
    """--association-dtype bfloat16 and --look-trigger-steps are in the ExploreConfig the
    exploration runs with (the run itself is stopped there: the numerics are tests/
    test_explore.py's tolerance test, the look-around its heading-aware oracle test)."""
    from recon_jax import episodes

    seen = []

    class Stop(Exception):
        pass

    def stop(ep, agent, cfg, key, log=None, should_stop=None):
        seen.append(cfg)
        raise Stop

    monkeypatch.setattr(episodes, "run_recon", stop)
    argv = ["explore", "--checkpoint", str(checkpoint), *EXPLORE_ARGS,
            "--association-dtype", "bfloat16", "--look-trigger-steps", "16",
            "--out", str(tmp_path)]  # fmt: skip
    with pytest.raises(Stop):
        cli.main(argv)
    assert seen[0].association_dtype == "bfloat16"
    assert seen[0].look_trigger_steps == 16.0
    assert float(seen[0].params().look_trigger_steps) == 16.0


def test_ctrl_c_stops_after_the_cycle_and_keeps_what_was_explored(
    checkpoint, tmp_path, monkeypatch
):
    from recon_jax.commands import explore as explore_cmd

    # The handler itself: the first SIGINT asks for a stop, the second aborts.
    said = []
    # as in a terminal (a pytest-xdist worker starts with SIGINT ignored)
    outer = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with explore_cmd.stop_on_interrupt(said.append) as should_stop:
            assert not should_stop()
            os.kill(os.getpid(), signal.SIGINT)
            assert should_stop() and len(said) == 1
            with pytest.raises(KeyboardInterrupt):
                os.kill(os.getpid(), signal.SIGINT)
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # restored
        # a run started with SIGINT ignored (a script's background job) keeps it ignored
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        with explore_cmd.stop_on_interrupt(said.append) as should_stop:
            os.kill(os.getpid(), signal.SIGINT)
            assert not should_stop() and len(said) == 1
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, outer)

    # An exploration whose user pressed Ctrl-C during its first cycle: it stops after that
    # cycle, writes every world's graph and route, runs no navigation and exits 130.
    @contextlib.contextmanager
    def pressed_at_once(say):
        yield lambda: True

    monkeypatch.setattr(explore_cmd, "stop_on_interrupt", pressed_at_once)
    out = tmp_path / "o"
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        rc = cli.main(
            ["explore", "--checkpoint", str(checkpoint), *EXPLORE_ARGS, "--out", str(out)]
        )
    assert rc == 130
    config = json.loads((out / "config.json").read_text())
    assert config["interrupted"] is True and config["cycles"] == 1
    rows = json.loads((out / "results.json").read_text())
    assert len(rows) == 2
    for row in rows:
        assert row["interrupted"] is True and row["success"] is None and row["sct"] is None
        assert row["exploration_time_s"] <= 2.0 + 1e-6  # one 2 s cycle at most
        graph = G.load_graph(out / f"world_{row['world']}" / "graph.npz")
        assert int(graph.num_nodes) == row["graph_nodes"] >= 1
