"""`recon sweep` grid bookkeeping: groups (traced points batched), keys, resume file, plot."""

import json
import math

import pytest

from recon_jax.commands import sweep as S
from recon_jax.errors import UserError


def test_groups_batch_traced_points_and_split_static_ones():
    grid = {"delta1": [2.0, 4.0], "delta2": [15.0], "eps": [0.01, 0.1, 1.0],
            "feasible_max_steps": [math.inf], "stop_confirm_steps": [1.0], "beta": [1.0],
            "horizon_s": [2.0, 5.0]}  # fmt: skip
    gs = S.groups(["recon", "ecr"], grid)
    # One batched run per (method, beta, H); each holds every (delta1, delta2, eps) point.
    assert len(gs) == 2 * 1 * 2
    for _, outer, pts in gs:
        assert len(pts) == 2 * 1 * 3
        assert all(p["horizon_s"] == outer["horizon_s"] for p in pts)
    keys = {S.point_key(m, p) for m, _, pts in gs for p in pts}
    assert len(keys) == 2 * 2 * 6  # all distinct
    assert S.point_key("recon", gs[0][2][0]) == (
        "method=recon,delta1=2,delta2=15,eps=0.01,beta=1,horizon_s=2"
    )  # feasible_max_steps off (inf): the key of the sweeps from before it existed
    assert S.point_key("recon", {**gs[0][2][0], "feasible_max_steps": 15.0}) == (
        "method=recon,delta1=2,delta2=15,eps=0.01,feasible_max_steps=15,beta=1,horizon_s=2"
    )
    assert S.point_key("recon", {**gs[0][2][0], "stop_confirm_steps": 3.0}) == (
        "method=recon,delta1=2,delta2=15,eps=0.01,stop_confirm_steps=3,beta=1,horizon_s=2"
    )  # stop_confirm_steps 1 (the paper) is left out of the key like feasible_max_steps inf
    assert all(p["look_trigger_steps"] == 0.0 for p in pts)  # not in the grid: its default
    assert S.point_key("recon", {**gs[0][2][0], "look_trigger_steps": 12.0}) == (
        "method=recon,delta1=2,delta2=15,eps=0.01,look_trigger_steps=12,beta=1,horizon_s=2"
    )
    # sweep.json stores an infinite setting as null; the key is the same either way.
    assert S.point_key("recon", {**gs[0][2][0], "feasible_max_steps": None}) == S.point_key(
        "recon", gs[0][2][0]
    )


def test_resume_file_round_trip_and_bad_input(tmp_path):
    path = tmp_path / "sweep.json"
    assert S.load(path) == {"points": {}}
    data = {"points": {"k": {"method": "recon", "mean": {"success": 0.5}}}}
    S.save(path, data)
    assert S.load(path) == data and not list(tmp_path.glob(".*tmp"))
    path.write_text("[1, 2]")
    with pytest.raises(UserError, match="sweep.json"):
        S.load(path)
    with pytest.raises(UserError, match="--eps"):
        S.floats("0.1,x", "eps")
    # Non-finite values (an unreachable goal's T*) are written as null: strict JSON.
    S.save(path, {"points": {"k": {"t_star_s": math.inf}}})
    assert "Infinity" not in path.read_text() and S.load(path)["points"]["k"]["t_star_s"] is None


def test_resume_refuses_other_run_settings(tmp_path):
    # A point's key holds only the swept settings: another model or other worlds under the same
    # OUT would be skipped as done and shown as the new results. The run settings are recorded
    # and a rerun with others is refused; adding a vanilla checkpoint later is allowed.
    path = tmp_path / "sweep.json"
    run = {"worlds": 4, "seed": 0, "checkpoint": "/w/checkpoints/100"}
    data = {"points": {}}
    S.check_run(path, data, run)
    assert data["run"] == run
    S.check_run(path, data, dict(run))  # the same: passes
    S.check_run(path, data, dict(run, vanilla_checkpoint="/v/checkpoints/50"))
    assert data["run"]["vanilla_checkpoint"] == "/v/checkpoints/50"
    with pytest.raises(UserError, match=r"checkpoint '/w/checkpoints/100' -> '/w/checkpoints/200'"):
        S.check_run(path, data, dict(data["run"], checkpoint="/w/checkpoints/200"))
    with pytest.raises(UserError, match=r"sweep.json: its points were run with other settings"):
        S.check_run(path, data, dict(data["run"], worlds=8))


def test_mean_and_plot(tmp_path):
    # the second run stopped after 30 s of a 60 s limit, not at the goal
    rows = [{"success": True, "sct": 0.5, "exploration_time_s": 10.0, "navigation_time_s": 2.0,
             "explore_goal_time_s": 10.0, "explore_success": True},
            {"success": False, "sct": 0.0, "exploration_time_s": 30.0, "navigation_time_s": 4.0,
             "explore_goal_time_s": 60.0, "explore_success": False}]  # fmt: skip
    m = S.mean_row(rows)
    assert m == {"success": 0.5, "sct": 0.25, "exploration_time_s": 20.0,
                 "navigation_time_s": 3.0, "explore_goal_time_s": 35.0,
                 "explore_success": 0.5}  # fmt: skip
    # Two swept settings, one of them with an infinite value (stored as null); the points have
    # no stop_confirm_steps (written before it existed): its default, 1, is assumed.
    grid = {"delta1": [2.0, 4.0], "delta2": [15.0], "eps": [0.01],
            "feasible_max_steps": [10.0, math.inf], "beta": [1.0], "horizon_s": [5.0]}  # fmt: skip
    pts = {}
    for d1 in (2.0, 4.0):
        for fmax in (10.0, None):
            p = {"method": "recon", "delta1": d1, "delta2": 15.0, "eps": 0.01,
                 "feasible_max_steps": fmax, "beta": 1.0, "horizon_s": 5.0, "mean": m}  # fmt: skip
            pts[S.point_key("recon", p)] = p
    assert len(pts) == 4
    S.plot({"points": pts}, grid, tmp_path / "sweep.png")
    assert (tmp_path / "sweep.png").stat().st_size > 1000
    json.dumps(pts)  # JSON-ready


def test_table_counts_episode_ends_and_plot_draws_intervals(tmp_path):
    def row(found, believed, close, success):
        return {"explore_success": found, "believed_at_goal": believed or found,
                "closest_approach_m": close, "success": success, "sct": 0.5 * success,
                "exploration_time_s": 60.0, "navigation_time_s": 10.0,
                "explore_goal_time_s": 30.0 if found else 60.0}  # fmt: skip

    # delta2 = 5: found, false stop, passed (0.8 m, drove on), near (2 m), far (9 m)
    a = [row(True, False, 0.2, True), row(False, True, 7.0, False), row(False, False, 0.8, False),
         row(False, False, 2.0, True), row(False, False, 9.0, False)]  # fmt: skip
    b = [row(False, False, 9.0, False)] * 5  # delta2 = 30: all far
    grid = {"delta1": [4.0], "delta2": [5.0, 30.0], "eps": [0.001, 0.1], "beta": [1.0],
            "horizon_s": [5.0]}  # fmt: skip
    pts = {}
    for d2, rows in ((5.0, a), (30.0, b)):
        for eps in (0.001, 0.1):
            p = {"method": "recon", "delta1": 4.0, "delta2": d2, "eps": eps, "beta": 1.0,
                 "horizon_s": 5.0, "results": rows, "mean": S.mean_row(rows)}  # fmt: skip
            pts[S.point_key("recon", p)] = p
    # A point of another sweep into the same OUT (delta2 = 15) is not this grid's.
    pts["other"] = {**p, "delta2": 15.0}
    md = S.table({"points": pts}, grid).splitlines()
    assert md[0] == ("| method | delta2 | eps | n | found | false stop | passed | near | far | "
                     "nav. success | SCT | expl. time (s) |")  # fmt: skip
    assert len(md) == 2 + 4
    # expl. time: found in 30 s once, the others at the 60 s limit: (30 + 4 * 60) / 5
    assert md[2] == "| recon | 5 | 0.001 | 5 | 1 | 1 | 1 | 1 | 1 | 2/5 | 0.200 | 54.0 |"
    assert md[5] == "| recon | 30 | 0.1 | 5 | 0 | 0 | 0 | 0 | 5 | 0/5 | 0.000 | 60.0 |"
    lo, hi = S._ci95([0.0, 1.0] * 50)
    assert lo < 0.5 < hi and hi - lo < 0.3
    assert S._ci95([3.0] * 4) == (3.0, 3.0)
    S.plot({"points": pts}, grid, tmp_path / "sweep.png")
    assert (tmp_path / "sweep.png").stat().st_size > 1000


@pytest.mark.parametrize(
    "flags, flag",
    [
        (["--worlds", "0"], "--worlds"),
        (["--horizon-s", "0"], "--horizon-s"),
        (["--time-limit-s", "-10"], "--time-limit-s"),
        (["--nav-time-limit-s", "2", "--horizon-s", "5"], "--nav-time-limit-s"),
        (["--delta1", "4,-3"], "--delta1"),
        (["--delta2", "nan"], "--delta2"),
        (["--eps", "1.5"], "--eps"),
        (["--beta", "-1"], "--beta"),
        (["--size-m", "10"], "--size-m"),
    ],
)
def test_settings_no_exploration_can_run_are_refused_before_loading(flags, flag, tmp_path):
    # checked before the checkpoint is read: a missing one would be the error otherwise
    from recon_jax import cli

    argv = ["sweep", "--checkpoint", str(tmp_path / "none"), "--out", str(tmp_path / "o"), *flags]
    with pytest.raises(UserError, match=f"^{flag}: "):
        S.run(cli.build_parser().parse_args(argv))
    assert not (tmp_path / "o").exists()  # nothing made for a run that cannot start
