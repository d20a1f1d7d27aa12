"""The on-robot shim: isolation from JAX, prior maths, images, watchdog, limits, map, Alg. 1/2."""

import importlib.util
import json
import math
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import networkx as nx
import numpy as np
import pytest
from damaged_files import flip_member_byte
from flax import nnx
from PIL import Image
from scipy import stats

from recon_jax import export
from recon_jax.config import ModelConfig
from recon_jax.models.goal_model import LatentGoalModel
from recon_jax.robot import ExportedModel, Navigator, TopoMap, prepare_image, prior
from recon_jax.robot import predict as robot_predict

REPO = Path(__file__).resolve().parents[1]
CFG = ModelConfig(image_width=64, image_height=48, width=0.25, blocks=4)
BLOCKED = ("jax", "jaxlib", "flax", "mujoco", "mujoco_warp", "warp", "optax", "orbax", "h5py",
           "grain", "scipy", "safetensors", "onnx")  # fmt: skip


@pytest.fixture(scope="module")
def export_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("robot_export")
    model = LatentGoalModel(CFG, rngs=nnx.Rngs(1))
    # A fresh model predicts ~0 for everything (every goal "reached" at once); give it running
    # stats that keep activations O(1) and a distance bias of ~10 steps.
    rng = np.random.default_rng(0)
    for net in (model.encoder_net, model.decoder_net):
        for layer in net.layers:
            c = layer.bn.num_features
            layer.bn.var.set_value(jnp.asarray(rng.uniform(0.5, 2.0, c), jnp.float32))
            layer.bn.bias.set_value(jnp.asarray(rng.uniform(0.0, 0.3, c), jnp.float32))
    bias = model.decoder_head.bias
    bias.set_value(bias.get_value().at[2].set(1.0))
    export.export_model(model, CFG, out, exploration={"map_capacity": 8})
    return out


# ---- a fake model with hand-computable outputs --------------------------------------------
class FakeModel:
    """Frames are solid colours; a frame's id is its red value, its "position" on a line.

    encode(o, g): z = ((id_g - id_o) / 10, 0, 0, 0), log_std = log(1e-6) (near-deterministic).
    head(z, f): (linear, angular, distance) = (z0, -z0, 10 |z0|), distance_scale 1, so the
    predicted distance between two frames is |id_g - id_o| steps.
    """

    width, height, latent_dim, feature_dim, distance_scale = 8, 6, 4, 1, 1.0
    hparams = {"delta1": 4.0, "delta2": 15.0, "eps": 1e-2, "horizon_s": 0.25, "rate_hz": 4.0,
               "max_linear": 1.0, "max_angular": 0.5, "map_capacity": 16}  # fmt: skip
    distances = ExportedModel.distances
    distances_to = ExportedModel.distances_to

    def prepare(self, image):
        return prepare_image(image, self.width, self.height)

    @staticmethod
    def ids(frames):
        return frames[:, 0, 0, 0].astype(np.float32)

    def features(self, obs):
        return self.ids(obs)[:, None]

    def encode(self, obs, goal):
        z = np.zeros((len(obs), 4), np.float32)
        z[:, 0] = (self.ids(goal) - self.ids(obs)) / 10
        return z, np.full_like(z, math.log(1e-6))

    def head(self, z, features):
        mean = np.stack([z[:, 0], -z[:, 0], 10 * np.abs(z[:, 0])], axis=1)
        return mean, np.zeros_like(mean)


def frame(i, w=8, h=6):
    return np.full((h, w, 3), i, np.uint8)


# ---- isolation ----------------------------------------------------------------------------
def test_shim_runs_without_jax(export_dir, tmp_path):
    """Only numpy, onnxruntime and Pillow on sys.path (python -S), heavy packages blocked."""
    site = tmp_path / "site"
    site.mkdir()
    for pkg in ("numpy", "onnxruntime", "PIL"):
        root = Path(importlib.util.find_spec(pkg).origin).parent
        (site / pkg).symlink_to(root)
        libs = root.parent / f"{'pillow' if pkg == 'PIL' else pkg}.libs"
        if libs.exists():
            (site / libs.name).symlink_to(libs)
    script = textwrap.dedent(f"""
        import sys
        sys.path[:0] = [{str(site)!r}, {str(REPO)!r}]
        for name in {BLOCKED!r}:
            sys.modules[name] = None  # import raises ImportError
        import numpy as np
        from recon_jax.robot import Navigator
        from recon_jax.robot import predict
        rng = np.random.default_rng(0)
        frames = rng.integers(0, 256, (6, 90, 120, 3), dtype=np.uint8)  # camera size != export
        nav = Navigator({str(export_dir)!r}, mode="explore", seed=0)
        nav.set_goal(frames[0])
        cmds = [nav.step(f, now=0.25 * i) for i, f in enumerate(frames[1:])]
        nav.map.save({str(tmp_path / "map")!r})
        nav2 = Navigator({str(export_dir)!r}, mode="navigate",
                         topomap=type(nav.map).load({str(tmp_path / "map")!r}))
        nav2.set_goal(frames[3])
        cmds += [nav2.step(f, now=0.25 * i) for i, f in enumerate(frames[:2])]
        mods = sorted(m for m in sys.modules if sys.modules[m] is not None)
        heavy = [m for m in mods if m.split(".")[0] in {BLOCKED!r}]
        ours = [m for m in mods if m.startswith("recon_jax") and m != "recon_jax"
                and not m.startswith("recon_jax.robot")]
        print(repr((cmds, nav.map.size, heavy, ours)))
    """)
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTHON")}
    res = subprocess.run([sys.executable, "-S", "-c", script], capture_output=True, text=True,
                         env=env, timeout=120)  # fmt: skip
    assert res.returncode == 0, res.stderr[-2000:]
    cmds, size, heavy, ours = eval(res.stdout.strip().splitlines()[-1])  # our own repr output
    assert heavy == [] and ours == []
    assert len(cmds) == 7 and size >= 1
    assert all(abs(lin) <= 1.0 and abs(ang) <= 1.0 for lin, ang in cmds)


# ---- prior --------------------------------------------------------------------------------
def test_chi2_survival_matches_scipy_and_closed_form():
    x = np.array([0.0, 0.5, 3.0, 40.0, 63.0, 64.0, 90.0, 130.0, 400.0])
    for dof in (1, 3, 17, 64, 65):
        np.testing.assert_allclose(prior.chi2_sf(x, dof), stats.chi2.sf(x, dof), rtol=1e-10)
    # Even dof closed form: P(chi2_4 >= x) = exp(-x/2) (1 + x/2).
    assert prior.chi2_sf(6.0, 4) == pytest.approx(math.exp(-3.0) * 4.0, rel=1e-12)
    assert prior.chi2_sf(0.0, 64) == 1.0


def test_feasibility_and_logpdf():
    # 64-d: the median of chi2_64 is ~63.3; P(chi2_64 >= 95) ~ 0.0072 < 1e-2 <= P(>= 90) ~ 0.0178.
    z = np.zeros((3, 64))
    z[1, 0] = math.sqrt(90.0)
    z[2, 0] = math.sqrt(95.0)
    assert prior.feasible(z, 1e-2).tolist() == [True, True, False]
    assert prior.prior_logpdf(np.zeros(64)) == pytest.approx(-32 * math.log(2 * math.pi))
    assert prior.prior_logpdf(np.ones(2)) == pytest.approx(-1.0 - math.log(2 * math.pi))


# ---- images -------------------------------------------------------------------------------
def test_prepare_image_resizes_and_rejects():
    img = np.random.default_rng(0).integers(0, 256, (120, 160, 3), dtype=np.uint8)
    out = prepare_image(img, 64, 48)
    assert out.shape == (48, 64, 3) and out.dtype == np.uint8
    np.testing.assert_array_equal(
        out, np.asarray(Image.fromarray(img).resize((64, 48), Image.BILINEAR))
    )  # as data/
    assert prepare_image(Image.fromarray(img), 160, 120).shape == (120, 160, 3)
    bad = [np.zeros((48, 64), np.uint8), np.zeros((48, 64, 4), np.uint8),
           np.zeros((48, 64, 3), np.float32), Image.new("L", (64, 48)),
           Image.new("RGBA", (64, 48))]  # fmt: skip
    for b in bad:
        with pytest.raises(ValueError) as e:
            prepare_image(b, 64, 48)
        assert "\n" not in str(e.value) and str(e.value).startswith("image:")


# ---- watchdog and limits ------------------------------------------------------------------
def test_watchdog_with_fake_clock():
    t = [0.0]
    nav = Navigator(FakeModel(), watchdog_s=1.0, clock=lambda: t[0])
    assert nav.command() == (0.0, 0.0)  # nothing yet
    nav.set_goal(frame(100))
    cmd = nav.step(frame(0))
    assert cmd != (0.0, 0.0)
    t[0] = 0.9
    assert nav.command() == cmd
    t[0] = 1.01  # frames stopped for more than watchdog_s
    assert nav.command() == (0.0, 0.0)
    assert nav.command(now=0.5) == cmd  # an explicit time overrides the clock
    t[0] = 1.2
    cmd2 = nav.step(frame(1))
    assert nav.command(now=2.19) == cmd2 and nav.command(now=2.21) == (0.0, 0.0)


def test_speed_limits(export_dir):
    nav = Navigator(FakeModel(), seed=0)
    nav.set_goal(frame(70))
    nav.step(frame(40))  # goal feasible: z0 = 3 -> (linear, angular) = (3, -3), clipped
    assert nav.subgoal_kind == "goal" and nav.command(now=nav._last_step) == (1.0, -0.5)
    real = Navigator(export_dir, max_linear=1e-3, max_angular=2e-3, seed=1)
    rng = np.random.default_rng(0)
    for i in range(3):
        lin, ang = real.step(rng.integers(0, 256, (30, 40, 3), dtype=np.uint8), now=i)
        assert abs(lin) <= 1e-3 and abs(ang) <= 2e-3


# ---- map ----------------------------------------------------------------------------------
def test_topomap_save_load_round_trip_and_overflow(tmp_path):
    m = TopoMap(3, (6, 8, 3))
    for i in range(3):
        assert m.add_node(frame(10 * i), count=i + 1) == i
    m.set_edges(0, np.array([1, 2]), np.array([3.5, -1.0]))  # negative predictions clip to 0
    assert m.add_node(frame(99)) == -1 and m.overflow and m.size == 3
    m.save(tmp_path / "map")
    with np.load(tmp_path / "map" / "topomap.npz", allow_pickle=False) as data:
        assert sorted(data.files) == ["counts", "dist", "images", "info", "mask"]
        assert json.loads(str(data["info"])) == json.loads(
            (tmp_path / "map" / "topomap.json").read_text()
        )
    assert sorted(p.name for p in (tmp_path / "map").iterdir()) == ["topomap.json", "topomap.npz"]
    back = TopoMap.load(tmp_path / "map")
    for k in ("images", "counts", "mask", "dist"):
        np.testing.assert_array_equal(getattr(back, k), getattr(m, k))
    assert back.overflow and back.dist[0, 2] == 0.0 and back.dist[0, 1] == 3.5
    with pytest.raises(FileNotFoundError, match="topomap"):
        TopoMap.load(tmp_path / "nowhere")
    # A map saved before the header moved into the archive reads its topomap.json, checked.
    npz = tmp_path / "map" / "topomap.npz"
    with np.load(npz, allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files if k != "info"}
    np.savez(npz, **arrays)
    info = json.loads((tmp_path / "map" / "topomap.json").read_text())
    assert TopoMap.load(tmp_path / "map").size == 3
    for change, msg in [
        ({"capacity": 4}, "npz: array 'images' is uint8 [3, 6, 8, 3], expected uint8 [4, 6, 8, 3]"),
        ({"capacity": "3"}, "json: header field(s) capacity missing or invalid"),
        ({"image_shape": 6}, "json: header field(s) image_shape missing or invalid"),
        (
            {"overflow": None, "size": 2.0},
            "json: header field(s) size, overflow missing or invalid",
        ),
    ]:
        (tmp_path / "map" / "topomap.json").write_text(json.dumps({**info, **change}))
        with pytest.raises(ValueError, match=re.escape(f"topomap.{msg}")):
            TopoMap.load(tmp_path / "map")
    (tmp_path / "map" / "topomap.json").write_text("[1, 2]")
    with pytest.raises(ValueError, match="topomap.json: a JSON list, not a topological map header"):
        TopoMap.load(tmp_path / "map")


def test_topomap_truncated_or_corrupt_archive_is_a_value_error(tmp_path):
    m = TopoMap(3, (6, 8, 3))
    m.add_node(frame(10))
    m.save(tmp_path / "map")
    npz = tmp_path / "map" / "topomap.npz"
    good = npz.read_bytes()
    npz.write_bytes(good[: len(good) // 2])
    with pytest.raises(ValueError, match=r"topomap\.npz: unreadable topological map \(BadZipFile"):
        TopoMap.load(tmp_path / "map")
    npz.write_bytes(good)
    flip_member_byte(npz, "images.npy")
    with pytest.raises(ValueError, match=r"topomap\.npz: .*\(BadZipFile: Bad CRC-32 for file"):
        TopoMap.load(tmp_path / "map")


def test_least_explored_neighbor_matches_the_simulated_agents():
    # The robot's numpy map and the sim's graph pick the same frontier node (the rule, ties,
    # the no-neighbour case; with and without v itself) on random maps with many tied counts.
    from recon_jax import graph as G

    rng = np.random.default_rng(11)
    for trial in range(40):
        cap, n = 7, int(rng.integers(1, 8))
        m = TopoMap(cap, (2, 2, 3))
        for _ in range(n):
            m.add_node(np.zeros((2, 2, 3), np.uint8), count=int(rng.integers(1, 4)))
        m.dist[:n, :n] = rng.choice([0.5, 2.0, 9.0, 30.0], size=(n, n)).astype(np.float32)
        np.fill_diagonal(m.dist, 0.0)
        g = G.init_graph(cap, (2, 2, 3)).replace(
            valid=jnp.asarray(m.mask), counts=jnp.asarray(m.counts),
            dist=jnp.asarray(np.where(m.mask[:, None] & m.mask[None, :], m.dist, np.inf)),
        )  # fmt: skip
        for v in range(n):
            for with_v in (False, True):
                expected = int(G.least_explored_neighbor(g, v, 15.0, include_self=with_v))
                got = m.least_explored_neighbor(v, 15.0, include_self=with_v)
                assert got == expected, (trial, v, with_v)


def test_shortest_path_matches_networkx():
    rng = np.random.default_rng(3)
    for trial in range(20):
        n = 12
        m = TopoMap(16, (6, 8, 3))
        for i in range(n):
            m.add_node(frame(i))
        d = rng.uniform(1, 25, (n, n)) * (rng.uniform(size=(n, n)) < 0.4)
        g = nx.DiGraph()
        g.add_nodes_from(range(n))
        for i in range(n):
            js = np.flatnonzero(d[i])
            m.set_edges(i, js, d[i, js])
            g.add_weighted_edges_from((i, int(j), float(np.float32(d[i, j])))
                                      for j in js if np.float32(d[i, j]) < 15)  # fmt: skip
        src, dst = int(rng.integers(n)), int(rng.integers(n))
        path = m.shortest_path(src, dst, max_edge=15)
        if nx.has_path(g, src, dst):
            want = nx.shortest_path_length(g, src, dst, weight="weight")
            assert path[0] == src and path[-1] == dst, trial
            assert m.path_length(path) == pytest.approx(want, rel=1e-6)
        else:
            assert path is None


# ---- Alg. 2 and Alg. 1 with the fake model -------------------------------------------------
def hand_map():
    """Nodes at ids 0, 10, ..., 60; edges chosen so the shortest path 0 -> 6 is not the chain."""
    m = TopoMap(8, (6, 8, 3))
    for i in range(7):
        m.add_node(frame(10 * i))
    edges = {(0, 1): 10, (1, 2): 10, (2, 3): 10, (3, 6): 14, (0, 4): 14, (4, 5): 3, (5, 6): 2,
             (2, 6): 30, (1, 5): 12, (5, 3): 1}  # fmt: skip
    for (a, b), w in edges.items():
        m.set_edges(a, np.array([b]), np.array([w]))
        m.set_edges(b, np.array([a]), np.array([w]))
    g = nx.Graph()
    g.add_weighted_edges_from((a, b, w) for (a, b), w in edges.items() if w < 15)
    return m, g


def test_navigate_follows_shortest_path_and_replans():
    m, g = hand_map()
    nav = Navigator(FakeModel(), mode="navigate", topomap=m)
    nav.set_goal(frame(60))
    assert nav.goal_node == 6
    nav.step(frame(1))  # associates to node 0
    want = nx.shortest_path(g, 0, 6, weight="weight")
    assert nav.path == want == [0, 4, 5, 6] and nav.subgoal_node == 4 and nav.replans == 1
    nav.step(frame(41))  # node 4: on the path, no replan
    assert nav.path == [4, 5, 6] and nav.subgoal_node == 5 and nav.replans == 1
    nav.step(frame(19))  # node 2: off the path -> replan from 2 (2-3-5-6: 10 + 1 + 2)
    assert nav.replans == 2 and nav.path == nx.shortest_path(g, 2, 6, weight="weight")
    assert nav.path == [2, 3, 5, 6] and nav.subgoal_node == 3
    nav.step(frame(52))  # node 5 is on the new path: no replan, next subgoal is the goal node
    assert nav.replans == 2 and nav.path == [5, 6] and nav.subgoal_node == 6
    nav.step(frame(61))  # the goal node itself... but d(o_t, o_g) = 1 < delta1: reached first
    assert nav.status == "reached"
    nav.status, nav._steps_left = "running", 0
    nav.goal = frame(66)  # o_g a little past node 6: at node 6 the subgoal is o_g itself
    nav.step(frame(59))
    assert nav.path == [6] and nav.subgoal_kind == "goal"
    assert nav.step(frame(64)) == (0.0, 0.0) and nav.status == "reached"  # d(o_t, o_g) = 2 < 4


def test_navigation_plans_over_the_edges_the_simulated_agent_keeps():
    # Nodes 0, 17, 34 in a line, 17 steps apart: under edge_threshold (20), over delta2 (15).
    # The simulated agent's Dijkstra (graph.shortest_path over every edge its graph keeps)
    # plans 0-1-2; the shim planned over edges < delta2, found no path and drove straight at
    # the goal image. An export made before edge_threshold was recorded keeps that rule.
    from recon_jax import graph as G

    m = TopoMap(4, (6, 8, 3))
    for i in range(3):
        m.add_node(frame(17 * i))
    for a, b in ((0, 1), (1, 2)):
        m.set_edges(a, np.array([b]), np.array([17.0]))
        m.set_edges(b, np.array([a]), np.array([17.0]))
    g = G.init_graph(4, (6, 8, 3)).replace(
        valid=jnp.asarray(m.mask), dist=jnp.asarray(np.where(m.mask[:, None] & m.mask[None, :],
                                                             m.dist, np.inf)),
    )  # fmt: skip
    path, n, ok = G.shortest_path(g, 0, 2, 8)
    assert bool(ok) and np.asarray(path)[: int(n)].tolist() == [0, 1, 2]
    new, old = FakeModel(), FakeModel()
    new.hparams = {**old.hparams, "edge_threshold": 20.0}
    nav = Navigator(new, mode="navigate", topomap=m)
    nav.set_goal(frame(34))
    nav.step(frame(1))
    assert nav.path == [0, 1, 2] and nav.subgoal_kind == "node" and nav.subgoal_node == 1
    legacy = Navigator(old, mode="navigate", topomap=m)
    legacy.set_goal(frame(34))
    legacy.step(frame(1))
    assert legacy.path is None and legacy.subgoal_kind == "direct"
    # the export's default is the simulated agent's
    from recon_jax.explore_config import ExploreConfig
    from recon_jax.export import DEFAULT_EXPLORATION

    assert DEFAULT_EXPLORATION["edge_threshold"] == ExploreConfig().edge_threshold


def test_final_spin_turns_once_at_the_goals_node():
    m, _ = hand_map()
    nav = Navigator(FakeModel(), mode="navigate", topomap=m, final_spin=True)
    assert nav.spin_steps == 51  # 2 pi at 0.5 rad/s = 12.6 s at 4 Hz
    nav.set_goal(frame(70))  # 10 steps past node 6: the stop test does not fire near node 6
    nav.step(frame(1))  # node 0: a 4-node plan, no turn
    assert nav.path == [0, 4, 5, 6] and nav._spin_left == 0
    nav._steps_left = 0
    first = nav.step(frame(61))  # node 6 = the goal's node: the plan is used up
    assert nav.subgoal_kind == "goal" and first == (0.0, 0.5) and nav._spin_left == 50
    cmds = [nav.step(frame(61)) for _ in range(50)]
    assert cmds == [(0.0, 0.5)] * 50 and nav._spin_left == 0 and nav._steps_left == 0
    # After the turn: the goal's latent afresh, driving (FakeModel: linear = (70 - 61) / 10).
    lin, ang = nav.step(frame(61))
    assert lin == pytest.approx(0.9) and ang == -0.5 and nav._spin_left == 0
    nav._steps_left = 0
    nav.step(frame(61))  # decided again at the goal's node: no second turn
    assert nav._spin_left == 0
    # The stop test still runs while turning.
    nav2 = Navigator(FakeModel(), mode="navigate", topomap=m, final_spin=True)
    nav2.set_goal(frame(66))
    nav2.step(frame(59))  # node 6, d(o_t, o_g) = 7: the turn starts
    assert nav2._spin_left == 50
    assert nav2.step(frame(64)) == (0.0, 0.0) and nav2.status == "reached"
    # Off by default (the export's hyperparameters have no final_spin).
    assert not Navigator(FakeModel(), mode="navigate", topomap=m).final_spin


class ForwardModel(FakeModel):
    """As FakeModel, but driving backwards (to a lower id) costs 3x: d(a -> b) != d(b -> a)."""

    def head(self, z, features):
        mean, log_std = super().head(z, features)
        mean[:, 2] *= np.where(z[:, 0] < 0, 3.0, 1.0)
        return mean, log_std


def test_goal_node_is_the_one_the_goal_is_nearest_from():
    """The goal is a destination: its node minimises d(node -> o_g), not d(o_g -> node)."""
    m = TopoMap(8, (6, 8, 3))
    for i in (0, 20, 33, 45):
        m.add_node(frame(i))
    nav = Navigator(ForwardModel(), mode="navigate", topomap=m)
    nav.set_goal(frame(40))  # node->goal: 40, 20, 7, 15; goal->node: 120, 60, 21, 5
    assert nav.goal_node == 2


def test_explore_branches_and_graph_growth():
    nav = Navigator(FakeModel(), mode="explore", seed=0)
    nav.set_goal(frame(100))  # far: ||z_g||^2 = 100 -> infeasible until close
    nav.step(frame(0))  # empty map: o_t becomes node 0, its own frontier -> explore
    assert nav.map.size == 1 and nav.subgoal_kind == "explore"
    nav.step(frame(2))  # within delta1 of node 0: count 2, still the only node -> explore
    assert nav.map.size == 1 and nav.map.counts[0] == 2 and nav.subgoal_kind == "explore"
    nav.step(frame(8))  # 8 steps from node 0 >= delta1: new node 1, edges both ways
    assert nav.map.size == 2 and nav.map.dist[1, 0] == 8 and nav.map.dist[0, 1] == 8
    assert nav.subgoal_kind == "explore" and nav.subgoal_node == 1
    nav.step(frame(3))  # node 0 (count 3); least-explored neighbour is node 1, 5 steps away
    assert nav.map.counts[0] == 3 and nav.subgoal_node == 1 and nav.subgoal_kind == "frontier"
    np.testing.assert_allclose(nav._z[0], 0.5, atol=1e-4)  # towards node 1: (8 - 3) / 10
    nav.step(frame(70))  # z_g = 3: P(chi2_4 >= 9) = 0.061 > eps -> go to the goal
    assert nav.subgoal_kind == "goal" and nav.map.size == 3
    assert nav.step(frame(98)) == (0.0, 0.0) and nav.status == "reached"
    # Without the associated node among the candidates (the simulated agent's default), the
    # fresh node 1 sends the robot back to node 0 (count 2, 8 steps away): a frontier.
    nav = Navigator(FakeModel(), mode="explore", seed=0, frontier_includes_current=False)
    nav.set_goal(frame(100))
    for i in (0, 2, 8):
        nav.step(frame(i))
    assert nav.current_node == 1 and nav.subgoal_node == 0 and nav.subgoal_kind == "frontier"


def test_explore_keeps_the_direction_of_every_distance():
    # With FakeModel every distance is symmetric, so a swap of directions (in association or in
    # ExpandGraph's edges) passed every test above. ForwardModel makes driving back cost 3x.
    nav = Navigator(ForwardModel(), mode="explore", seed=0)
    nav.set_goal(frame(100))
    nav.step(frame(0))
    nav.step(frame(8))  # a new node 1: the edge 1 -> 0 drives back (3 x 8), 0 -> 1 forward
    assert nav.map.size == 2 and nav.map.dist[1, 0] == 24 and nav.map.dist[0, 1] == 8
    # Association by d(o_t -> node), as the simulated agent's d_to_nodes: from frame 6, node 1
    # is 2 steps ahead and node 0 is 18 back, so o_t is at node 1 (swapped: 6 and 6, a new node)
    nav.step(frame(6))
    assert nav.map.size == 2 and nav.current_node == 1 and nav.map.counts[1] == 2


# ---- the stop test's and look-around's options (ExploreConfig) ------------------------------
def with_hparams(**changes):
    """A FakeModel whose export records these exploration hyperparameters as well."""
    m = FakeModel()
    m.hparams = {**FakeModel.hparams, **changes}
    return m


def test_navigator_keywords_out_of_range_are_refused():
    # The keywords meet the export's rules too (a NaN or 0 confirmation count would stop the
    # robot never or at once; an infinite cool-down has no frame count).
    for key, value in (("stop_confirm_steps", 0), ("stop_confirm_steps", math.nan),
                       ("feasible_max_steps", -1.0), ("look_cooldown_s", math.inf),
                       ("look_trigger_steps", math.nan)):  # fmt: skip
        with pytest.raises(ValueError, match=f"Navigator: {key} must be"):
            Navigator(FakeModel(), **{key: value})
    assert Navigator(FakeModel(), feasible_max_steps=math.inf).feasible_max_steps == math.inf


def test_stop_confirm_steps_arrives_on_the_third_pass_in_a_row():
    # Goal id 100; a frame's distance to it is 100 - id, the stop test passes below delta1 = 4
    # (z_g = 0.3 or less: feasible). 97, 98 pass, 90 fails (the run starts over), then 98, 97,
    # 99 pass: exploration stops at 99, the third pass in a row, and drives on until then.
    nav = Navigator(with_hparams(stop_confirm_steps=3.0), mode="explore", seed=0)
    assert nav.stop_confirm_steps == 3.0
    nav.set_goal(frame(100))
    seen = []
    for i in (97, 98, 90, 98, 97, 99):
        cmd = nav.step(frame(i))
        seen.append((nav.status, nav.streak, cmd != (0.0, 0.0)))
    assert seen == [("running", 1, True), ("running", 2, True), ("running", 0, True),
                    ("running", 1, True), ("running", 2, True), ("reached", 3, False)]  # fmt: skip
    # An export without the field: the paper's rule, the first pass stops (as before).
    old = Navigator(FakeModel(), mode="explore", seed=0)
    assert old.stop_confirm_steps == 1.0
    old.set_goal(frame(100))
    assert old.step(frame(97)) == (0.0, 0.0) and old.status == "reached"
    # The keyword overrides the export; a new goal starts the count again.
    nav = Navigator(with_hparams(stop_confirm_steps=3.0), stop_confirm_steps=2.0)
    nav.set_goal(frame(100))
    nav.step(frame(97))
    nav.set_goal(frame(100))
    assert nav.streak == 0 and nav.step(frame(98)) != (0.0, 0.0) and nav.streak == 1
    assert nav.step(frame(99)) == (0.0, 0.0) and nav.status == "reached"
    # Navigation stops at the first pass, as the simulated agent's (navigate.nav_cycle tests
    # explore.goal_test's verdict with no confirmation).
    m, _ = hand_map()
    nav = Navigator(with_hparams(stop_confirm_steps=3.0), mode="navigate", topomap=m)
    nav.set_goal(frame(60))
    assert nav.step(frame(58)) == (0.0, 0.0) and nav.status == "reached"


def test_feasible_max_steps_rejects_a_far_goal_the_paper_test_accepts():
    # From frame 70 the goal (id 100) is 30 steps away and z_g = (3, 0, 0, 0) passes the
    # paper's test (P(chi2_4 >= 9) = 0.061 > eps): the robot drives at the goal latent. With
    # feasible_max_steps 20 the goal is infeasible there, so it explores (the map's only node,
    # its own frontier: a prior sample); 20 steps is not < 20 either; at 19 it is feasible.
    paper = Navigator(FakeModel(), seed=0)
    assert paper.feasible_max_steps == math.inf
    paper.set_goal(frame(100))
    paper.step(frame(70))
    assert paper.subgoal_kind == "goal"
    for hp_value, kwarg in ((20.0, None), (None, 20.0)):  # the export's value, or the keyword's
        nav = Navigator(with_hparams(feasible_max_steps=hp_value), feasible_max_steps=kwarg)
        assert nav.feasible_max_steps == 20.0
        nav.set_goal(frame(100))
        nav.step(frame(70))
        assert nav.subgoal_kind == "explore" and nav._z[0] != pytest.approx(3.0, abs=0.1)
        nav._steps_left = 0
        nav.step(frame(80))
        assert nav.subgoal_kind != "goal"
        nav._steps_left = 0
        nav.step(frame(81))
        assert nav.subgoal_kind == "goal"
        np.testing.assert_allclose(nav._z[0], 1.9, atol=1e-4)  # z_g, the stop test's own draw
    # null in the export: off (JSON has no infinity)
    assert Navigator(with_hparams(feasible_max_steps=None)).feasible_max_steps == math.inf
    # It is part of the stop test too (explore.goal_test): under delta1 it tightens arrival.
    nav = Navigator(FakeModel(), feasible_max_steps=3.0)
    nav.set_goal(frame(100))
    assert nav.step(frame(97)) != (0.0, 0.0) and nav.status == "running"  # d = 3: not < 3
    assert nav.step(frame(98)) == (0.0, 0.0) and nav.status == "reached"


def test_look_around_below_the_trigger_with_its_cool_down():
    # max_angular 2 rad/s at 4 Hz: a full turn is ceil(2 pi / 0.5) = 13 frames; look_cooldown_s
    # 1 s = 4 frames. Goal id 100: at frame 70 (30 steps) above the 20-step trigger, at 85 (15)
    # below it, where the stop test (< 4) does not pass. The robot turns 13 frames, drives 4
    # (the policy: z_g = 1.5 -> (1, -1.5)), then turns again.
    look = with_hparams(look_trigger_steps=20.0, look_cooldown_s=1.0)
    nav = Navigator(look, max_angular=2.0, seed=0)
    assert nav.spin_steps == 13 and nav.look_cooldown == 4
    nav.set_goal(frame(100))
    assert nav.step(frame(70)) == (1.0, -2.0) and nav.look == 0  # z_g = 3, clipped
    cmds = [nav.step(frame(85)) for _ in range(19)]
    turn, drive = (0.0, 2.0), (1.0, pytest.approx(-1.5))
    assert cmds == [turn] * 13 + [drive] * 4 + [turn] * 2 and nav.look == 11
    # The stop test runs at every frame of the turn.
    assert nav.step(frame(98)) == (0.0, 0.0) and nav.status == "reached"
    # Off in an export without the field; 0 is off even where the distance is below 0 (a
    # linear head can predict that), and the trigger is "nearer than", not "as near as".
    assert Navigator(FakeModel()).look_trigger_steps == 0.0
    below = BelowZeroModel()
    below.hparams = {**below.hparams, "delta1": -1e3}  # the stop test never passes
    for trigger, turns in ((0.0, False), (1.0, True), (-50.0, False)):
        nav = Navigator(below, max_angular=2.0, look_trigger_steps=trigger)
        nav.set_goal(frame(100))
        assert (nav.step(frame(85)) == turn) == turns, trigger  # d = 15 - 100 = -85
    nav = Navigator(look, max_angular=2.0)
    nav.set_goal(frame(100))
    assert nav.step(frame(80)) != turn and nav.step(frame(81)) == turn  # d = 20, then 19


class BelowZeroModel(FakeModel):
    """FakeModel with every predicted distance 100 steps lower: below 0 everywhere."""

    def head(self, z, features):
        mean, log_std = super().head(z, features)
        mean[:, 2] -= 100.0
        return mean, log_std


class JaxFakeModel:
    """FakeModel for the simulated agent (agent_model's interface, jnp): same latents, actions
    and distances."""

    cfg = type("Cfg", (), {"distance_scale": 1.0})

    @staticmethod
    def _ids(frames):
        return frames[:, 0, 0, 0].astype(jnp.float32)

    def obs_features(self, obs):
        return self._ids(obs)[:, None]

    def encode(self, obs, goal):
        z = jnp.zeros((obs.shape[0], 4)).at[:, 0].set((self._ids(goal) - self._ids(obs)) / 10)
        return z, jnp.full_like(z, math.log(1e-6))

    def decode_features(self, z, features):
        mean = jnp.stack([z[:, 0], -z[:, 0], 10 * jnp.abs(z[:, 0])], axis=1)
        return mean, jnp.zeros_like(mean)


class ScriptedEnv:
    """One world whose camera shows frames[t] at step t whatever the robot does."""

    def __init__(self, frames):
        self.frames = jnp.asarray(frames)

    def step(self, t, action):
        t = t + 1
        info = {"collision": jnp.zeros(1, bool), "pose": jnp.zeros((1, 3))}
        return t, self.frames[t], info


def test_stop_and_look_around_match_the_simulated_agent():
    # The same frames through explore.subgoal_navigate (stop test at every step, confirmation,
    # look-around) and through the shim: the same steps turn in place and the same step stops.
    # Goal id 100, feasible_max_steps 3 (so d = 3 fails), delta1 4, 3 passes in a row, trigger
    # 20 steps: a turn from step 2 (13 frames, with two passes and a fail inside it), 4 frames
    # of cool-down, a second turn from step 19 during which the third pass in a row stops it.
    from recon_jax import explore as E

    ids = [70, 75, 85, 85, 85, 85, 85, 98, 99, 97, 85, 85, 85, 85, 85,
           85, 85, 85, 85, 85, 98, 99, 98, 99, 99, 99]  # fmt: skip
    opts = {"stop_confirm_steps": 3.0, "feasible_max_steps": 3.0, "look_trigger_steps": 20.0}
    cfg = E.ExploreConfig(control_hz=4.0, horizon_s=(len(ids) - 1) / 4, backup=False,
                          look_cooldown_s=1.0, max_angular=2.0, **opts)  # fmt: skip
    frames = np.stack([frame(i) for i in ids])
    out = E.subgoal_navigate(
        ScriptedEnv(frames), JaxFakeModel(), cfg, cfg.params(), jnp.zeros(1, jnp.int32),
        jnp.asarray(frames[:1]), jnp.asarray(frame(100)[None]), jnp.full((1, 4), 0.5),
        jnp.ones(1, bool), jax.random.key(0),
    )  # fmt: skip
    actions, moving = np.asarray(out[5][0]), np.asarray(out[7][0])
    jax_turns = (moving & (actions[:, 0] == 0) & (actions[:, 1] == 2.0)).tolist()
    nav = Navigator(with_hparams(look_cooldown_s=1.0, **opts), max_angular=2.0, seed=0)
    nav.set_goal(frame(100))
    cmds = [nav.step(frame(i)) for i in ids[:-1]]
    shim_moving = [c != (0.0, 0.0) for c in cmds]
    assert moving.tolist() == shim_moving == [True] * 22 + [False] * 3
    assert [c == (0.0, 2.0) for c in cmds] == jax_turns
    assert jax_turns == [False] * 2 + [True] * 13 + [False] * 4 + [True] * 3 + [False] * 3
    # The goal test itself (Alg. 1's feasibility verdict and the stop test) on a grid of
    # latents around the prior's eps tail (chi2_64: ||z||^2 = 90 passes 1e-2, 95 fails) and
    # distances around delta1 and feasible_max_steps, with it off (inf) and at 8 steps.
    sq = np.array([40.0, 63.0, 85.0, 90.0, 95.0, 120.0])
    d = np.array([-1.0, 2.0, 3.9, 4.1, 7.9, 8.1, 30.0])
    mean = np.repeat(np.sqrt(sq / 64)[:, None] * np.ones(64), len(d), axis=0).astype(np.float32)
    d_all = np.tile(d, len(sq)).astype(np.float32)
    log_std = np.full_like(mean, -30.0)
    for fmax in (math.inf, 8.0):
        p = E.ExploreConfig(feasible_max_steps=fmax).params()
        _, feasible, passed = E.goal_test(jnp.asarray(mean), jnp.asarray(log_std),
                                          jnp.asarray(d_all), jax.random.key(1), p)  # fmt: skip
        nav = Navigator(FakeModel(), feasible_max_steps=fmax)
        shim = [nav._goal_test(mean[i : i + 1], log_std[i : i + 1], float(d_all[i]))[1:]
                for i in range(len(d_all))]  # fmt: skip
        want = zip(np.asarray(feasible).tolist(), np.asarray(passed).tolist(), strict=True)
        assert shim == list(want)
        # both verdicts vary over the grid (a test that always says yes would not pass)
        assert 0 < sum(f for f, _ in shim) < len(shim) and 0 < sum(a for _, a in shim) < len(shim)


def test_an_export_without_the_options_runs_with_their_defaults(export_dir, tmp_path):
    # Exports written before stop_confirm_steps, feasible_max_steps, look_trigger_steps and
    # look_cooldown_s were recorded load and run as the paper (and as they ran then).
    names = ("stop_confirm_steps", "feasible_max_steps", "look_trigger_steps", "look_cooldown_s")
    fresh = json.loads((export_dir / "metadata.json").read_text())["exploration"]
    want = {"stop_confirm_steps": 1.0, "feasible_max_steps": None, "look_trigger_steps": 0.0,
            "look_cooldown_s": 10.0}  # fmt: skip
    assert {k: fresh[k] for k in names} == want
    drop = lambda m: {**m, "exploration": {k: v for k, v in m["exploration"].items()
                                           if k not in names}}  # fmt: skip
    old = _damaged_copy(export_dir, tmp_path, "old", _edit_metadata(drop))
    assert not set(names) & set(json.loads((old / "metadata.json").read_text())["exploration"])
    nav = Navigator(old, seed=0)
    got = (nav.stop_confirm_steps, nav.feasible_max_steps, nav.look_trigger_steps,
           nav.look_cooldown_s, nav.look_cooldown)  # fmt: skip
    assert got == (1.0, math.inf, 0.0, 10.0, 40)
    rng = np.random.default_rng(3)
    nav.set_goal(rng.integers(0, 256, (48, 64, 3), dtype=np.uint8))
    for i in range(3):
        lin, ang = nav.step(rng.integers(0, 256, (48, 64, 3), dtype=np.uint8), now=i)
        assert abs(lin) <= 1.0 and abs(ang) <= 1.0
    # The defaults are the simulated agent's and the export's.
    from recon_jax.explore_config import ExploreConfig
    from recon_jax.robot.runtime import OPTIONAL_EXPLORATION_FIELDS

    sim = ExploreConfig()
    for k in names:
        default = OPTIONAL_EXPLORATION_FIELDS[k][0]
        assert export.DEFAULT_EXPLORATION[k] == default
        assert (math.inf if default is None else default) == getattr(sim, k)


def test_predict_cli(export_dir, tmp_path, capsys):
    rng = np.random.default_rng(2)
    obs, goal = (rng.integers(0, 256, (50, 70, 3), dtype=np.uint8) for _ in range(2))
    Image.fromarray(obs).save(tmp_path / "obs.png")
    Image.fromarray(goal).convert("RGBA").save(tmp_path / "goal.png")  # alpha is dropped
    rc = robot_predict.main(["--export", str(export_dir), "--obs", str(tmp_path / "obs.png"),
                             "--goal", str(tmp_path / "goal.png"), "--json"])  # fmt: skip
    out = json.loads(capsys.readouterr().out)
    assert rc == 0 and sorted(out) == ["angular", "distance", "linear", "prior_logpdf"]
    model = ExportedModel(export_dir)
    o, g = model.prepare(obs)[None], model.prepare(goal)[None]
    z, _ = model.encode(o, g)
    dec, _ = model.decode(z, o)
    assert out["distance"] == pytest.approx(dec[0, 2] * model.distance_scale, rel=1e-5)
    assert out["prior_logpdf"] == pytest.approx(-0.5 * (z @ z.T)[0, 0] - 32 * math.log(2 * math.pi))
    rc = robot_predict.main(["--export", str(tmp_path), "--obs", "x.png", "--goal", "y.png"])
    err = capsys.readouterr().err
    assert rc == 2 and "metadata.json" in err and len(err.splitlines()) == 1


def test_predict_decodes_files_as_training_does(tmp_path):
    # A JPEG larger than the model is decoded at the DCT scale training uses (decode_frame), not
    # at full size and resized: the pixels are the training pipeline's, bit for bit.
    from recon_jax.commands.predict import load_image as cli_load_image
    from recon_jax.data import recon_h5
    from recon_jax.errors import UserError

    rng = np.random.default_rng(4)
    x, y = np.meshgrid(np.linspace(0, 9, 320), np.linspace(0, 7, 240))
    base = np.stack([np.sin(x + y), np.cos(2 * x * y / 9), np.sin(3 * y)], -1) * 90 + 128
    img = (base + rng.normal(0, 15, base.shape)).clip(0, 255).astype(np.uint8)
    Image.fromarray(img).save(tmp_path / "frame.jpg", quality=90)
    raw = np.frombuffer((tmp_path / "frame.jpg").read_bytes(), np.uint8)
    for hw in ((60, 80), (48, 64)):  # a DCT scale (1/4) exactly, and one resized after it
        want = recon_h5.decode_frame(raw, hw)
        got = robot_predict.load_image(str(tmp_path / "frame.jpg"), (hw[1], hw[0]))
        np.testing.assert_array_equal(got, want)
        full = prepare_image(robot_predict.load_image(str(tmp_path / "frame.jpg")), hw[1], hw[0])
        assert np.abs(full.astype(int) - want).max() > 0  # the full decode differs
        # The camera's JPEG bytes (a CompressedImage) and `recon predict` decode the same way.
        np.testing.assert_array_equal(prepare_image(raw.tobytes(), hw[1], hw[0]), want)
        np.testing.assert_array_equal(cli_load_image(tmp_path / "frame.jpg", hw[1], hw[0]), want)
    with pytest.raises(ValueError, match="bytes are not a readable image"):
        prepare_image(b"not a jpeg", 64, 48)
    with pytest.raises(UserError, match="nothing.png: image file not found"):
        cli_load_image(tmp_path / "nothing.png", 64, 48)


@pytest.mark.slow
def test_closed_loop_through_simulator(tmp_path):
    """The worlds of `recon explore` -> MJX frames -> shim -> commands -> MJX, Alg. 1 then
    Alg. 2, scored from ground truth: 2 worlds, 3 s + 1.5 s at H = 0.5 s (~30 s: the compile)."""
    sys.path.insert(0, str(REPO / "experiments"))
    import shim_closed_loop

    from recon_jax.episodes import EpisodeSpec

    export_dir = shim_closed_loop.random_export(tmp_path / "e", (64, 48), {"horizon_s": 5.0})
    spec = EpisodeSpec(num_worlds=2, goal_distance_m=12.0)
    res = shim_closed_loop.run(
        export_dir, spec, horizon_s=0.5, max_minutes=0.05, nav_max_minutes=0.025,
        t_stars=False, maps_dir=tmp_path / "maps", log=lambda s: None,
    )  # fmt: skip
    c, rows = res["config"], res["rows"]
    assert c["horizon_steps"] == 2 and c["time_limit_s"] == 3.0 and c["nav_time_limit_s"] == 1.5
    assert [r["world"] for r in rows] == [0, 1]
    for r in rows:
        assert r["goal_distance_m"] == pytest.approx(12.0, abs=1e-3)
        for k in ("explore_success", "success", "believed_at_goal_explore", "navigated"):
            assert type(r[k]) is bool, k
        # The random model never finds a 12 m goal in 3 s: a ground-truth failure, whatever
        # the shim believed.
        assert not r["explore_success"] and not r["success"] and r["navigated"]
        assert 0.0 <= r["exploration_time_s"] <= 3.0 and 0.0 <= r["navigation_time_s"] <= 1.5
        assert 1 <= r["graph_nodes"] <= 7  # one decision per H-step cycle, the first included
        assert (tmp_path / "maps" / f"world_{r['world']}" / "topomap.npz").exists()
    # the export's defaults unless options set them (recon explore's flags of the same names)
    assert c["exploration_options"] == {
        "stop_confirm_steps": 1.0, "feasible_max_steps": math.inf,
        "look_trigger_steps": 0.0, "look_cooldown_s": 10.0,
    }  # fmt: skip
    set_options = {"stop_confirm_steps": 3, "feasible_max_steps": 15, "look_trigger_steps": 8}
    res = shim_closed_loop.run(
        export_dir, EpisodeSpec(num_worlds=1, goal_distance_m=12.0), horizon_s=0.5,
        max_minutes=0.02, nav_max_minutes=0.01, t_stars=False, options=set_options,
        log=lambda s: None,
    )  # fmt: skip
    assert res["config"]["exploration_options"] == {**set_options, "look_cooldown_s": 10.0}
    with pytest.raises(ValueError, match="unknown"):
        shim_closed_loop.run(export_dir, spec, options={"delta9": 1.0}, log=lambda s: None)
    # the command line refuses what the Navigator would (one line naming the flag)
    with pytest.raises(SystemExit, match="--stop-confirm-steps: must be a finite number >= 1"):
        shim_closed_loop.main(["--stop-confirm-steps", "0"])


def _damaged_copy(export_dir, tmp_path, name, change):
    import shutil

    out = tmp_path / name
    shutil.copytree(export_dir, out)
    change(out)
    return out


def _edit_metadata(edit):
    def change(out):
        meta = json.loads((out / "metadata.json").read_text())
        (out / "metadata.json").write_text(json.dumps(edit(meta)))

    return change


def _garbage_graph_with_its_sha(out):
    import hashlib

    (out / "encoder.onnx").write_bytes(b"not a protobuf")
    meta = json.loads((out / "metadata.json").read_text())
    meta["files"]["encoder"]["sha256"] = hashlib.sha256(b"not a protobuf").hexdigest()
    (out / "metadata.json").write_text(json.dumps(meta))


def _drop(key):
    return lambda m: {k: v for k, v in m.items() if k != key}


@pytest.mark.parametrize(
    "change, message",
    [
        # a graph changed after the export (+5 on a bias predicted 28.6 steps for -6.4, rc 0)
        (lambda out: (out / "decoder_head.onnx").write_bytes(
            (b := (out / "decoder_head.onnx").read_bytes())[:-1] + bytes([b[-1] ^ 0xFF])),
         "decoder_head.onnx: sha256 differs from metadata.json's"),
        (_garbage_graph_with_its_sha, "encoder.onnx: not a loadable ONNX graph"),
        (_edit_metadata(lambda m: [1, 2]), "metadata.json: a JSON list, not an export's metadata"),
        (_edit_metadata(_drop("latent_dim")),
         "metadata.json: 'latent_dim' missing or not an integer"),
        (_edit_metadata(_drop("exploration")), "'exploration' missing or not an object"),
        (_edit_metadata(lambda m: {**m, "exploration": _drop("delta1")(m["exploration"])}),
         "metadata.json: exploration.delta1 missing or not a number"),
        # an optional field may be missing (its default), not of another type
        (_edit_metadata(lambda m: {**m, "exploration": {**m["exploration"],
                                                        "stop_confirm_steps": "3"}}),
         "metadata.json: exploration.stop_confirm_steps is not a number"),
        (_edit_metadata(lambda m: {**m, "exploration": {**m["exploration"],
                                                        "feasible_max_steps": "off"}}),
         "metadata.json: exploration.feasible_max_steps is not a number or null"),
        (_edit_metadata(lambda m: {**m, "exploration": {**m["exploration"],
                                                        "look_trigger_steps": None}}),
         "metadata.json: exploration.look_trigger_steps is not a number"),
        # numbers out of range: 0 confirmations would stop the robot on the first frame
        (_edit_metadata(lambda m: {**m, "exploration": {**m["exploration"],
                                                        "stop_confirm_steps": 0}}),
         "metadata.json: exploration.stop_confirm_steps must be a finite number >= 1, got 0"),
        (_edit_metadata(lambda m: {**m, "exploration": {**m["exploration"],
                                                        "look_cooldown_s": -1}}),
         "metadata.json: exploration.look_cooldown_s must be a finite number >= 0, got -1"),
    ],
    ids=["changed_graph", "garbage_graph", "list", "no_latent_dim", "no_exploration", "no_delta1",
         "confirm_str", "fmax_str", "look_null", "confirm_0", "cooldown_neg"],
)  # fmt: skip
def test_a_damaged_export_is_one_line_in_predict(export_dir, tmp_path, capsys, change, message):
    bad = _damaged_copy(export_dir, tmp_path, "bad", change)
    with pytest.raises(ValueError, match=message.replace("(", r"\(")):
        ExportedModel(bad)
    img = tmp_path / "a.png"
    Image.fromarray(np.zeros((48, 64, 3), np.uint8)).save(img)
    rc = robot_predict.main(["--export", str(bad), "--obs", str(img), "--goal", str(img)])
    err = capsys.readouterr().err
    assert rc == 2 and message in err and len(err.splitlines()) == 1
