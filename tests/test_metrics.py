"""Metrics and the T* planner against hand-computed values."""

import math

import numpy as np
import pytest

from recon_jax import metrics, planner

RES = 0.1


def _corridor(length_cells=60, width_cells=10):
    occ = np.zeros((width_cells, length_cells), bool)  # [G_y, G_x]
    return occ


def test_straight_corridor_is_length_over_vmax():
    occ = _corridor()
    # Start and goal at cell centres 40 cells apart along +x: 4.0 m at 1 m/s = 4.0 s.
    t = planner.plan_time(
        occ, (0.0, 0.0), RES, (0.55, 0.55, 0.0), (4.55, 0.55), v_max=1.0, w_max=2.0
    )
    assert t == pytest.approx(4.0, abs=1e-9)
    # At 0.5 m/s twice as long.
    t = planner.plan_time(
        occ, (0.0, 0.0), RES, (0.55, 0.55, 0.0), (4.55, 0.55), v_max=0.5, w_max=2.0
    )
    assert t == pytest.approx(8.0, abs=1e-9)


def test_facing_away_adds_the_turn_unless_it_reverses():
    occ = _corridor()
    # Yaw pi: the robot backs up the 4 m at 1 m/s (the simulator takes v in [-v_max, v_max]);
    # forward only, a half turn at 2 rad/s (pi / 2 s) comes first.
    args = ((0.0, 0.0), RES, (0.55, 0.55, math.pi), (4.55, 0.55))
    assert planner.plan_time(occ, *args, v_max=1.0, w_max=2.0) == pytest.approx(4.0, abs=1e-9)
    # Turning only in place (the old lattice): the half turn at 2 rad/s (pi / 2 s) first, a
    # quarter turn (facing +y) pi / 4 s.
    old = dict(v_max=1.0, w_max=2.0, turn_while_driving=False)
    t_half = planner.plan_time(occ, *args, reverse=False, **old)
    assert t_half == pytest.approx(4.0 + math.pi / 2.0, abs=1e-9)
    quarter = ((0.0, 0.0), RES, (0.55, 0.55, math.pi / 2), (4.55, 0.55))
    t_quarter = planner.plan_time(occ, *quarter, **old)
    assert t_quarter == pytest.approx(4.0 + math.pi / 4.0, abs=1e-9)
    # Turning while driving, as the unicycle can: never slower than that, never faster than
    # the straight line, and the turns partly hidden in the drive.
    new = dict(v_max=1.0, w_max=2.0)
    t = planner.plan_time(occ, *args, reverse=False, **new)
    assert 4.0 + math.pi / 2.0 / 2 < t < t_half  # half the turn at least is spent standing
    t = planner.plan_time(occ, *quarter, **new)
    assert 4.0 < t < t_quarter


def test_goal_radius_shortens_by_the_radius():
    occ = _corridor()
    # Goal region: cell centres within 1.0 m of the goal; the nearest along the corridor is 1.0 m
    # short of it: 3.0 m of driving.
    t = planner.plan_time(
        occ, (0.0, 0.0), RES, (0.55, 0.55, 0.0), (4.55, 0.55), v_max=1.0, w_max=2.0, goal_radius=1.0
    )
    assert t == pytest.approx(3.0, abs=1e-9)


def _room_with_wall():
    # 5 m x 5 m room; a wall at x in [2.4, 2.6) from y = 0 up to y = 4.0, gap above it.
    occ = np.zeros((50, 50), bool)
    occ[:40, 24:26] = True
    return occ


def test_wall_makes_detour_longer_than_straight_line():
    occ = _room_with_wall()
    start, goal = (1.05, 1.05, math.pi / 2), (4.05, 1.05)
    t = planner.plan_time(occ, (0.0, 0.0), RES, start, goal, v_max=1.0, w_max=2.0)
    straight = 3.0  # metres, blocked by the wall
    # Geodesic: up to the wall's top corner region (x ~ 2.4-2.6, y = 4.0) and down again:
    # at least 2 * hypot(1.35, 2.95) (the corners of the wall are 0.1 m either side of x = 2.5).
    geodesic = 2 * math.hypot(1.35, 2.95)
    assert t > straight + 3.0
    assert t >= geodesic - 1e-9
    # Lattice detour costs at most a few percent of length plus ~2 pi of turning at 2 rad/s.
    assert t <= 1.06 * 2 * math.hypot(1.55, 3.05) + 2 * math.pi / 2.0


def test_planner_matches_dijkstra_on_its_lattice_by_networkx_and_flags_the_border():
    # A small random map: T* against networkx's Dijkstra over the same (cell, heading) lattice
    # built independently here (forward and reverse drives, turns), and the border flag
    # against the path networkx returns.
    import networkx as nx

    rng = np.random.default_rng(5)
    occ = rng.random((9, 11)) < 0.2
    occ[4, 1] = occ[4, 9] = False
    free = ~occ
    gy, gx, k_bins = 9, 11, 8
    offsets = planner._OFFSETS_8
    g = nx.DiGraph()
    for y, x in zip(*np.nonzero(free), strict=True):
        for k in range(k_bins):
            for dk in (-1, 1):
                g.add_edge((y, x, k), (y, x, (k + dk) % k_bins), weight=(2 * math.pi / 8) / 2.0)
            for kk, sign in ((k, 1), ((k + 4) % 8, -1)):  # forward along k, back along k + 4
                dx, dy = (sign * v for v in offsets[kk])
                cells = [(dx, dy), *planner._swept_cells(dx, dy)]
                if all(0 <= y + cy < gy and 0 <= x + cx < gx and free[y + cy, x + cx]
                       for cx, cy in cells):  # fmt: skip
                    drive = math.hypot(dx, dy) * RES
                    g.add_edge((y, x, kk), (y + dy, x + dx, kk), weight=drive)
                    for dk in (-1, 1):  # the step driven while turning one bin
                        g.add_edge((y, x, kk), (y + dy, x + dx, (kk + dk) % k_bins),
                                   weight=max(drive, (2 * math.pi / 8) / 2.0))  # fmt: skip
    start, goal = (0.15, 0.45, 0.0), (0.95, 0.45)
    t, border = planner.plan_time(occ, (0.0, 0.0), RES, start, goal, v_max=1.0, w_max=2.0,
                                  heading_bins=8, return_border=True)  # fmt: skip
    lengths = nx.single_source_dijkstra_path_length(g, (4, 1, 0))
    best = min(lengths.get((4, 9, k), math.inf) for k in range(k_bins))
    assert t == pytest.approx(best, abs=1e-9)
    path = min((nx.dijkstra_path(g, (4, 1, 0), (4, 9, k)) for k in range(k_bins)
                if (4, 9, k) in lengths), key=lambda p: nx.path_weight(g, p, "weight"))  # fmt: skip
    touches = any(y in (0, gy - 1) or x in (0, gx - 1) for y, x, _ in path)
    assert border == touches  # (ties between equal paths could differ; this map has none)
    # Open ground 10 x 60 cells: straight along row 5 stays off the border, along row 0 not.
    for y, touches in ((0.55, False), (0.05, True)):
        _, edge = planner.plan_time(_corridor(), (0.0, 0.0), RES, (0.55, y, 0.0), (4.55, y),
                                    v_max=1.0, w_max=2.0, return_border=True)  # fmt: skip
        assert edge == touches


def test_t_star_is_near_a_unicycle_drive_the_robot_can_make():
    # An ideal unicycle (|v| <= 1.5 m/s, |w| <= 2 rad/s, integrated at 5 ms) steering greedily
    # at the goal at full speed reaches the 1.5 m radius in C seconds: the fastest time is at
    # most C. Turning only in place, T* was 4-19% above C on these open-ground episodes (and
    # SCT read 1 for runs that were not optimal); turning while driving, it stays within 10%
    # and is never above the old lattice's.
    def drive(x, y, th, gx, gy, v=1.5, w_max=2.0, dt=0.005):
        t = 0.0
        while math.hypot(gx - x, gy - y) >= 1.5:
            err = (math.atan2(gy - y, gx - x) - th + math.pi) % (2 * math.pi) - math.pi
            th_rate = max(-w_max, min(w_max, err / dt))
            x, y, th, t = (
                x + v * dt * math.cos(th),
                y + v * dt * math.sin(th),
                th + th_rate * dt,
                t + dt,
            )
        return t

    occ, origin, res = np.zeros((120, 120), bool), (-15.0, -15.0), 0.25
    kw = dict(v_max=1.5, w_max=2.0, goal_radius=1.5, reverse=False)
    old_over, ratios = 0, []
    for yaw, (gx, gy) in [(math.pi / 2, (10.125, 0.125)), (0.2, (10.125, 2.125)),
                          (2.5, (-6.0, 9.0)), (-1.2, (8.0, 5.0))]:  # fmt: skip
        start = (0.125, 0.125, yaw)
        c = drive(*start, gx, gy)
        t = planner.plan_time(occ, origin, res, start, (gx, gy), **kw)
        t_old = planner.plan_time(occ, origin, res, start, (gx, gy), turn_while_driving=False, **kw)
        assert t <= t_old + 1e-9
        old_over += t_old > 1.04 * c
        ratios.append(t / c)
    assert max(ratios) < 1.10 and old_over >= 2, ratios


def test_unreachable_goal_is_inf_and_scores_zero():
    occ = np.zeros((20, 40), bool)
    occ[:, 20] = True  # full wall
    t = planner.plan_time(occ, (0.0, 0.0), RES, (0.5, 0.5, 0.0), (3.5, 0.5), v_max=1.0, w_max=1.0)
    assert math.isinf(t)
    assert metrics.sct(True, 10.0, t) == 0.0


def test_robot_radius_inflation_closes_narrow_gap():
    occ = np.zeros((30, 30), bool)
    occ[:, 15] = True
    occ[14:16, 15] = False  # 0.2 m gap
    args = ((0.0, 0.0), RES, (0.55, 1.45, 0.0), (2.55, 1.45))
    assert math.isfinite(planner.plan_time(occ, *args, v_max=1.0, w_max=1.0))
    assert math.isinf(planner.plan_time(occ, *args, v_max=1.0, w_max=1.0, robot_radius=0.2))


def test_sct_bounds_and_cases():
    assert metrics.sct(True, 10.0, 5.0) == pytest.approx(0.5)
    assert metrics.sct(True, 4.0, 5.0) == 1.0  # faster than the planner still caps at 1
    assert metrics.sct(False, 5.0, 5.0) == 0.0
    assert metrics.sct(True, 3.0, 0.0) == 1.0
    rng = np.random.default_rng(0)
    for c, t in rng.uniform(0.1, 100, (50, 2)):
        assert 0.0 <= metrics.sct(True, c, t) <= 1.0


def test_episode_metrics_success_and_failure():
    pos = np.array([[0.0, 0.0], [3.0, 0.0], [4.0, 0.0]])
    ok = metrics.episode_metrics(
        positions=pos, goal_xy=(5.0, 0.0), steps=20, dt=0.25, time_limit_steps=100, t_star_s=4.0
    )
    assert ok == {"success": True, "time_s": 5.0, "goal_time_s": 5.0, "sct": pytest.approx(0.8)}
    fail = metrics.episode_metrics(
        positions=pos, goal_xy=(9.0, 0.0), steps=500, dt=0.25, time_limit_steps=100, t_star_s=4.0
    )
    assert fail == {"success": False, "time_s": 25.0, "goal_time_s": 25.0, "sct": 0.0}
    # A false stop after 5 s: it took 5 s, and did not reach the goal within the limit's 25 s.
    false_stop = metrics.episode_metrics(
        positions=pos, goal_xy=(9.0, 0.0), steps=20, dt=0.25, time_limit_steps=100, t_star_s=4.0
    )
    assert false_stop == {"success": False, "time_s": 5.0, "goal_time_s": 25.0, "sct": 0.0}
    # Inside the radius when the time limit ends the run: a failure (it never stopped).
    late = dict(positions=pos, goal_xy=(4.5, 0.0), dt=0.25, time_limit_steps=100, t_star_s=4.0)
    assert not metrics.episode_metrics(steps=100, **late)["success"]
    assert metrics.episode_metrics(steps=99, **late)["success"]  # stopped before the limit
    assert not metrics.episode_metrics(steps=99, stopped=False, **late)["success"]
    assert metrics.first_reach_step(pos, (3.5, 0.0), radius=0.6) == 1
    assert metrics.first_reach_step(pos, (9.0, 0.0)) == -1


def test_closest_approach_by_hand():
    # Passes (3, 1) at 1 m from the goal (3, 0) at t = 0.5 s, then drives away.
    pos = np.array([[0.0, 1.0], [1.5, 1.0], [3.0, 1.0], [6.0, 1.0]])
    c = metrics.closest_approach(pos, (3.0, 0.0), dt=0.25)
    assert c == {"closest_approach_m": pytest.approx(1.0), "first_within_radius_s": 0.5,
                 "end_distance_m": pytest.approx(np.hypot(3.0, 1.0))}  # fmt: skip
    far = metrics.closest_approach(pos, (3.0, 4.0), dt=0.25, radius=1.5)
    assert far == {"closest_approach_m": pytest.approx(3.0), "first_within_radius_s": None,
                   "end_distance_m": pytest.approx(np.hypot(3.0, 3.0))}  # fmt: skip


def test_area_covered_disc_and_stripe():
    shape, origin = (100, 100), (0.0, 0.0)
    # One point at a cell centre, radius 5 cells: lattice points with i^2 + j^2 <= 25 -> 81 cells.
    a = metrics.area_covered([[5.05, 5.05]], shape, origin, RES, 0.5)
    assert a == pytest.approx(81 * RES * RES)
    # A 6 m segment along row 50, columns 20..80 (61 cells): 11 rows each (|dy| <= 5) = 671;
    # each end cap adds, for dx = 1..5, 2 * floor(sqrt(25 - dx^2)) + 1 = 9, 9, 9, 7, 1 -> 35.
    # 671 + 70 = 741 cells (continuous estimate 2 r L + pi r^2 = 6.79 m^2, same ballpark).
    a = metrics.area_covered([[2.05, 5.05], [8.05, 5.05]], shape, origin, RES, 0.5)
    assert a == pytest.approx(741 * RES * RES)
    # Beyond the map's grid the same lattice continues: a disc off the map counts the same 81
    # cells, and a stripe leaving the map counts both parts.
    assert metrics.area_covered([[-4.95, -4.95]], shape, origin, RES, 0.5) == pytest.approx(
        81 * RES * RES
    )
    a = metrics.area_covered([[-3.95, 5.05], [2.05, 5.05]], shape, origin, RES, 0.5)
    assert a == pytest.approx(741 * RES * RES)


def test_jsonsafe_writes_strict_json():
    import json

    from recon_jax import jsonsafe

    data = {"t": math.inf, "n": float("nan"), "k": np.int64(3), "b": np.bool_(True),
            "a": np.array([1.5, np.inf]), "nested": [{"x": np.float32(0.5)}]}  # fmt: skip
    text = jsonsafe.dumps(data, sort_keys=True)
    assert "Infinity" not in text and "NaN" not in text
    assert json.loads(text) == {"t": None, "n": None, "k": 3, "b": True, "a": [1.5, None],
                                "nested": [{"x": 0.5}]}  # fmt: skip
    with pytest.raises(TypeError):  # anything else still not JSON is refused, not written
        jsonsafe.dumps({"obj": object()})


def test_area_covered_is_exact_off_the_lattice():
    # Points off cell centres: the cells counted are exactly those whose centre is within the
    # radius of the polyline (a brute-force loop over the lattice here). Rounding the points to
    # their cells, as before, gave 49 instead of 52 cells for the corner point and overstated
    # random walks by 5-15%.
    def brute(p, res, r):
        p = np.asarray(p, float)
        segs = list(zip(p[:-1], p[1:], strict=True)) or [(p[0], p[0])]
        lo = np.floor((p.min(0) - r) / res).astype(int) - 1
        hi = np.ceil((p.max(0) + r) / res).astype(int) + 1
        n = 0
        for i in range(lo[0], hi[0]):
            for j in range(lo[1], hi[1]):
                c = (np.array([i, j]) + 0.5) * res
                dists = []
                for a, b in segs:
                    t = np.clip((c - a) @ (b - a) / max((b - a) @ (b - a), 1e-300), 0, 1)
                    dists.append(np.hypot(*(c - a - t * (b - a))))
                n += min(dists) <= r
        return n * res * res

    assert metrics.area_covered([[0.0, 0.0]], (10, 10), (0.0, 0.0), 0.25, 1.0) == pytest.approx(
        52 * 0.25 * 0.25
    )
    rng = np.random.default_rng(3)
    walk = np.cumsum(rng.normal(0, 0.4, (12, 2)), 0)
    for r in (0.5, 1.0):
        got = metrics.area_covered(walk, (10, 10), (0.0, 0.0), 0.25, r)
        assert got == pytest.approx(brute(walk, 0.25, r))
    # a slanted 5 m segment on fine cells: the continuous area 2 r L + pi r^2, to 1%
    seg = [[0.013, 0.071], [4.013 + 0.0, 3.071]]
    assert metrics.area_covered(seg, (10, 10), (0.0, 0.0), 0.02, 0.5) == pytest.approx(
        2 * 0.5 * 5.0 + np.pi * 0.25, rel=0.01
    )
