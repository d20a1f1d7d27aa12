"""Non-stationary conditions and the top-down map (no simulator needed)."""

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from recon_jax.errors import UserError  # noqa: E402
from recon_jax.sim import conditions, scenes  # noqa: E402
from recon_jax.sim.render_tools import frame_grid, plot_world_map  # noqa: E402
from recon_jax.sim.slots import CYL, KIND  # noqa: E402


@pytest.fixture(scope="module")
def worlds():
    return scenes.generate_worlds(3, split="heldout", seed=2, goal_distance_m=20.0)


def test_new_obstacles_near_line_and_reachable(worlds):
    new = conditions.apply_condition(worlds, "new_obstacles", seed=1)
    added = new.active & ~worlds.active
    reserved = list(worlds.pool.slots(CYL, reserved=True))
    assert not worlds.active[:, reserved].any()  # layouts never use the reserved slots
    assert (added.sum(1) >= 4).all()
    for i in range(3):
        s, g = worlds.start[i, :2], worlds.goal[i, :2]
        u = (g - s) / np.linalg.norm(g - s)
        for slot in np.nonzero(added[i])[0]:
            p = new.pos[i, slot, :2] - s
            along, across = p @ u, abs(p @ np.array([-u[1], u[0]]))
            assert -0.1 <= along <= 20.1 and across < 7.0
            # 2.5 m from the obstacle's surface (its farthest point: a car's half-diagonal)
            name = {v: k for k, v in KIND.items()}[int(new.kind[i, slot])]
            for end in (s, g):
                assert np.linalg.norm(new.pos[i, slot, :2] - end) >= 2.5 + conditions.REACH[name]
        assert conditions._connected(new, i)
    kinds = set(new.kind[added].tolist())
    assert {KIND["cone"], KIND["bin"]} <= kinds
    again = conditions.apply_condition(worlds, "new_obstacles", seed=1)
    np.testing.assert_array_equal(again.pos, new.pos)


def test_lighting_and_recolor(worlds):
    tw = conditions.apply_condition(worlds, "twilight")
    ov = conditions.apply_condition(worlds, "overcast")
    assert tw.light_diffuse.sum() < worlds.light_diffuse.sum()
    assert tw.sky_rgba[:, :3].mean() < worlds.sky_rgba[:, :3].mean()
    assert ov.light_ambient.mean() > worlds.light_ambient.mean()
    np.testing.assert_allclose(np.linalg.norm(tw.light_dir, axis=1), 1.0, rtol=1e-5)
    np.testing.assert_array_equal(tw.pos, worlds.pos)  # geometry untouched
    rc = conditions.apply_condition(worlds, "recolor", seed=0)
    assert np.abs(rc.rgba - worlds.rgba)[worlds.active].mean() > 0.05
    np.testing.assert_array_equal(rc.active, worlds.active)
    with pytest.raises(UserError, match="condition"):
        conditions.apply_condition(worlds, "snow")


def test_plot_world_map_and_grid(worlds, tmp_path):
    fig, ax = plt.subplots()
    plot_world_map(ax, worlds, 1, trajectory=np.array([[0, 0], [5, 5.0]]))
    n_obst = int(worlds.active[1].sum())
    assert len(ax.patches) == n_obst
    labels = {t.get_text() for t in ax.get_legend().get_texts()}
    assert {"start", "goal", "trajectory"} <= labels
    fig.savefig(tmp_path / "m.png")
    plt.close(fig)
    frames = np.random.default_rng(0).integers(0, 255, (5, 8, 10, 3), dtype=np.uint8)
    g = frame_grid(frames, cols=2, pad=1)
    assert g.shape == (3 * 9 + 1, 2 * 11 + 1, 3)
    np.testing.assert_array_equal(g[1 + 9 : 1 + 9 + 8, 1 + 11 : 1 + 11 + 10], frames[3])


def test_varied_lighting_mixes_the_presets(worlds):
    presets = [
        worlds,
        conditions.apply_condition(worlds, "overcast"),
        conditions.apply_condition(worlds, "twilight"),
    ]
    many = scenes.generate_worlds(24, split="train", seed=5)
    mixed = conditions.varied_lighting(many, seed=4)
    np.testing.assert_array_equal(mixed.pos, many.pos)  # geometry untouched
    np.testing.assert_allclose(np.linalg.norm(mixed.light_dir, axis=1), 1.0, rtol=1e-5)
    # A convex mix of the presets: every channel between the presets' extremes.
    many_presets = [many] + [conditions.apply_condition(many, c) for c in ("overcast", "twilight")]
    for field in ("light_diffuse", "light_ambient", "sky_rgba"):
        stack = np.stack([getattr(p, field) for p in many_presets])
        v = getattr(mixed, field)
        assert (v >= stack.min(0) - 1e-6).all() and (v <= stack.max(0) + 1e-6).all(), field
    # Worlds differ from one another, and the draw is fixed by the seed.
    assert np.std(mixed.light_ambient[:, 0]) > 0.02
    again = conditions.varied_lighting(many, seed=4)
    np.testing.assert_array_equal(again.light_diffuse, mixed.light_diffuse)
    other = conditions.varied_lighting(many, seed=5)
    assert not np.allclose(other.light_diffuse, mixed.light_diffuse)
    # By name: sunny is the worlds as generated, a condition is apply_condition's.
    assert conditions.collection_lighting(worlds, "sunny") is worlds
    tw = conditions.collection_lighting(worlds, "twilight")
    np.testing.assert_array_equal(tw.light_diffuse, presets[2].light_diffuse)
    with pytest.raises(UserError, match="--lighting 'snow'"):
        conditions.collection_lighting(worlds, "snow")
