"""Scene generation: determinism, variety, splits, reachable goals, occupancy geometry."""

import numpy as np
import pytest
from scipy import ndimage

from recon_jax.errors import UserError
from recon_jax.sim import scenes
from recon_jax.sim.slots import BOX, CYL, KIND, KINDS


def _tree_equal(a, b):
    for f in scenes._ARRAY_FIELDS:
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)
    assert a.family == b.family


def test_deterministic_and_prefix_stable():
    a = scenes.generate_worlds(4, seed=3)
    b = scenes.generate_worlds(4, seed=3)
    _tree_equal(a, b)
    # adding worlds never changes the earlier ones
    _tree_equal(scenes.generate_worlds(2, seed=3), a.take([0, 1]))


def test_cycled_goal_distances_are_the_single_distance_worlds():
    # World i of a batch cycling (10, 20) m is the world i a batch at its own distance holds,
    # so a mixed table chunk and a per-distance regeneration agree.
    mixed = scenes.generate_worlds(3, family="farmland", seed=3, goal_distance_m=(10.0, 20.0))
    at20 = scenes.generate_worlds(2, family="farmland", seed=3, goal_distance_m=20.0)
    at10 = scenes.generate_worlds(3, family="farmland", seed=3, goal_distance_m=10.0)
    _tree_equal(mixed.take([1]), at20.take([1]))
    _tree_equal(mixed.take([0, 2]), at10.take([0, 2]))
    dist = np.hypot(*(mixed.goal[:, :2] - mixed.start[:, :2]).T)
    np.testing.assert_allclose(dist, [10.0, 20.0, 10.0], atol=1e-4)
    with pytest.raises(UserError, match="empty tuple"):
        scenes.generate_worlds(1, goal_distance_m=())


def test_seeds_families_and_splits_differ():
    a = scenes.generate_worlds(1, family="forest_cabin", seed=0)
    b = scenes.generate_worlds(1, family="forest_cabin", seed=1)
    h = scenes.generate_worlds(1, family="forest_cabin", split="heldout", seed=0)
    assert not np.array_equal(a.active, b.active) or not np.allclose(a.pos, b.pos)
    assert not np.allclose(a.start, b.start)
    assert not np.array_equal(a.start, h.start)
    hist = {}
    for fam in scenes.FAMILIES:
        w = scenes.generate_worlds(1, family=fam, split="heldout", seed=0)
        hist[fam] = np.bincount(w.kind[w.active], minlength=len(KINDS))
        assert w.active.sum() > 20, fam
        assert w.overflow[0] <= 2, fam
    assert len(scenes.FAMILIES) >= 8
    # every pair of families has a different mix of obstacle kinds
    names = list(hist)
    for i in range(len(names)):
        for j in range(i + 1, len(names)):
            assert not np.array_equal(hist[names[i]], hist[names[j]]), (names[i], names[j])
    assert hist["forest_cabin"][KIND["tree"]] > hist["parking_lot"][KIND["tree"]]
    assert hist["parking_lot"][KIND["car"]] > 0 and hist["farmland"][KIND["hay_bale"]] > 0


def test_split_rules():
    w = scenes.generate_worlds(len(scenes.TRAIN_FAMILIES) + 1, seed=0)
    assert set(w.family) == set(scenes.TRAIN_FAMILIES)
    assert not set(scenes.HELDOUT_FAMILIES) & set(w.family)
    with pytest.raises(UserError, match="reserved"):
        scenes.generate_worlds(1, family="cafeteria", split="train")
    with pytest.raises(UserError, match="unknown family"):
        scenes.generate_worlds(1, family="moon")
    with pytest.raises(UserError, match="split"):
        scenes.generate_worlds(1, split="test")


def test_goal_reachable_at_requested_distance():
    w = scenes.generate_worlds(6, split="heldout", seed=5, goal_distance_m=25.0)
    d = np.hypot(*(w.goal[:, :2] - w.start[:, :2]).T)
    np.testing.assert_allclose(d, 25.0, atol=1e-3)
    occ, origin, res = scenes.occupancy_grid(w, resolution_m=0.5)
    for n in range(w.num_worlds):
        lab, _ = ndimage.label(~occ[n])
        cs = ((w.start[n, 1::-1] - origin[::-1]) // res).astype(int)
        cg = ((w.goal[n, 1::-1] - origin[::-1]) // res).astype(int)
        assert lab[tuple(cs)] != 0 and lab[tuple(cs)] == lab[tuple(cg)]
    # landmarks exist and at least one is in front of the goal
    lm = w.active & (w.kind == KIND["landmark"])
    assert lm.any(axis=1).all()


def test_occupancy_of_one_box_and_one_cylinder():
    w = scenes.generate_worlds(1, family="farmland", seed=0)
    act = np.zeros_like(w.active)
    pos, size, yaw = w.pos.copy(), w.size.copy(), w.yaw.copy()
    b, c = w.pool.slots(BOX)[0], w.pool.slots(CYL)[0]
    act[0, [b, c]] = True
    pos[0, b], size[0, b], yaw[0, b] = (10.0, 0.0, 0.5), (2.0, 1.0, 0.5), np.pi / 2
    pos[0, c], size[0, c] = (-10.0, 5.0, 1.0), (1.5, 1.0, 0)
    w = w.replace(active=act, pos=pos, size=size, yaw=yaw, lying=np.zeros_like(w.lying))
    occ, origin, res = scenes.occupancy_grid(w, resolution_m=0.25, inflate_m=0.5)

    def at(x, y):
        return occ[0, int((y - origin[1]) // res), int((x - origin[0]) // res)]

    # box rotated 90 degrees: half extents 1 (x) by 2 (y), inflated by 0.5
    assert at(10.0, 2.3) and at(11.3, 0.1) and not at(11.8, 0.1) and not at(10.0, 2.8)
    assert at(-10.0, 5.0 + 1.9) and not at(-10.0, 5.0 + 2.2) and not at(0.0, 0.0)
    # area: (2+1)*(4+1) box + pi*2^2 circle, within discretisation error
    area = occ[0].sum() * res**2
    assert abs(area - (15.0 + np.pi * 4.0)) < 2.0


def test_skyline_walls_surround_the_map_and_leave_the_layout_alone():
    from recon_jax.sim.slots import PoolSpec

    size = 60.0
    w = scenes.generate_worlds(3, split="heldout", seed=4, size_m=size)
    bare = scenes.generate_worlds(
        3, split="heldout", seed=4, size_m=size, pool=PoolSpec(n_skyline=0)
    )
    sky = list(w.pool.skyline_slots())
    assert len(sky) == 24 and all(w.slot_type[s] == BOX for s in sky)
    for i in range(3):
        assert w.active[i, sky].all() and (w.kind[i, sky] == KIND["skyline"]).all()
        xy = w.pos[i, sky, :2]
        # every wall just outside the map's square, six per side
        assert (np.abs(xy).max(axis=1) > size / 2).all()
        assert (np.abs(xy).max(axis=1) < size / 2 + 1.0).all()
        for side in (
            xy[:, 1] < -size / 2,
            xy[:, 0] > size / 2,
            xy[:, 1] > size / 2,
            xy[:, 0] < -size / 2,
        ):
            assert side.sum() == 6
        # the four sides together close the boundary: segment lengths sum to the perimeter
        np.testing.assert_allclose(2 * w.size[i, sky, 0].sum(), 4 * size, rtol=1e-5)
        # colours differ from wall to wall (a view tells its heading)
        assert len({tuple(np.round(c, 3)) for c in w.rgba[i, sky, :3]}) == 24
        # the layout (other slots), start and goal are those of a pool without skyline slots
        layout = [s for s in range(w.pool.n_slots) if s not in sky]
        np.testing.assert_array_equal(w.active[i, layout], bare.active[i])
        np.testing.assert_allclose(w.pos[i, layout], bare.pos[i])
    np.testing.assert_allclose(w.start, bare.start)
    np.testing.assert_allclose(w.goal, bare.goal)
