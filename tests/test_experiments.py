"""The experiment scripts (experiments/*.py) end to end on CPU: real MJX worlds, a tiny untrained
checkpoint, 2 worlds, a few seconds of simulated time; the statistics helpers by hand.

The table, non-stationary and coverage tests share one world spec (2 junkyard worlds, goal at
10 m, seed 0), so experiments/common.chunk_episodes hands them the same env and every jitted
function compiles once (explore_run.env_jit caches them on the env).
"""

import dataclasses
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "experiments"))

import association_shortlist  # noqa: E402
import common  # noqa: E402
import coverage  # noqa: E402
import episode_ends  # noqa: E402
import eval_distance  # noqa: E402
import goal_landscape  # noqa: E402
import graph_edges  # noqa: E402
import light_pairs  # noqa: E402
import look_turns  # noqa: E402
import nonstationary  # noqa: E402
import table1  # noqa: E402
import table2  # noqa: E402
import trace_summary  # noqa: E402

from recon_jax import baselines as B  # noqa: E402
from recon_jax.errors import UserError  # noqa: E402

FAST = ["--worlds", "2", "--family", "junkyard", "--horizon-s", "2", "--max-minutes", "0.1",
        "--nav-max-minutes", "0.05", "--no-finetune"]  # fmt: skip
TABLE = [*FAST, "--goal-distances", "10", "--goals", "2"]
LIMIT_EX, LIMIT_NAV = 6.0, 2.0  # 0.1 min = 3 cycles of 2 s; 0.05 min = 1 cycle


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    from flax import nnx

    from recon_jax.checkpoint import save_model_only
    from recon_jax.config import ModelConfig
    from recon_jax.models.goal_model import LatentGoalModel

    cfg = ModelConfig(image_width=64, image_height=48, width=0.25, blocks=4)
    d = tmp_path_factory.mktemp("ckpt") / "tiny"
    return str(save_model_only(LatentGoalModel(cfg, rngs=nnx.Rngs(0)), cfg, d))


def _no_env(*a, **k):
    raise AssertionError("a finished chunk was recomputed")


def test_bootstrap_ci_hand_computed():
    # [0, 0, 0, 1]: a resample's mean is k/4 with k ~ Binomial(4, 1/4): P(k = 0) = 0.316 > 2.5%,
    # so the lower bound is 0; P(k <= 2) = 0.949 < 97.5% <= P(k <= 3) = 0.996: upper = 3/4.
    assert common.bootstrap_ci([0, 0, 0, 1]) == (0.25, 0.0, 0.75)
    # [0, 1]: means 0, 1/2, 1 with probabilities 1/4, 1/2, 1/4.
    assert common.bootstrap_ci([0.0, 1.0]) == (0.5, 0.0, 1.0)
    assert common.bootstrap_ci([3.0]) == (3.0, 3.0, 3.0)
    assert all(math.isnan(v) for v in common.bootstrap_ci([]))
    # A statistic of pairs: the ratio of means is 2 in every resample.
    pairs = np.array([[2.0, 1.0], [6.0, 3.0], [4.0, 2.0]])
    r = common.bootstrap_ci(pairs, stat=lambda s: s[..., 0].mean(1) / s[..., 1].mean(1))
    assert r == pytest.approx((2.0, 2.0, 2.0))
    # Wider intervals at a higher level, the same data.
    x = np.random.default_rng(0).normal(size=50)
    _, lo90, hi90 = common.bootstrap_ci(x, level=0.9)
    m, lo99, hi99 = common.bootstrap_ci(x, level=0.99)
    assert lo99 < lo90 < m < hi90 < hi99 and m == pytest.approx(x.mean())


def test_mmss_like_the_paper():
    assert common.mmss(594) == "09:54" and common.mmss(1416) == "23:36"
    assert common.mmss(25.8, 1) == "00:25.8" and common.mmss(59.6) == "01:00"
    assert common.mmss(float("nan")) == "-"
    assert common.chunk_ranges(5, 2) == [range(0, 2), range(2, 4), range(4, 5)]


def test_table1_outputs_resume_and_settings_check(ckpt, tmp_path, monkeypatch, capsys):
    out = tmp_path / "t1"
    argv = ["--checkpoint", ckpt, "--out", str(out), *TABLE]
    assert table1.main([*argv, "--methods", "recon,vanilla_sampling"]) == 0
    log = capsys.readouterr().out
    assert "device cpu" in log and "SKIP vanilla_sampling" in log
    # Progress from the method's cycles (the first line at cycle 1, the last at the limit).
    assert "recon: explore: cycle 1/3, " in log and "recon: navigate: cycle 1/1, " in log
    res = json.loads((out / "results.json").read_text())
    assert res["methods"] == ["recon"] and "vanilla_sampling" in res["skipped"]
    rows = res["rows"]
    assert len(rows) == 2 and {r["world"] for r in rows} == {0, 1}
    scalar_keys = set(B.RESULT_KEYS) - {"trajectory", "nav_trajectory", "graph"}
    for r in rows:
        assert scalar_keys | {"goal_distance_arg"} <= set(r) and r["family"] == "junkyard"
        assert 0 <= r["exploration_time_s"] <= LIMIT_EX and 0 <= r["navigation_time_s"] <= LIMIT_NAV
        assert r["goal_distance_m"] == pytest.approx(10.0, abs=1.0) and r["t_star_s"] > 5
    s = res["summary"]["recon"]
    assert s["n"] == 2
    for k in common.METRICS:
        assert s[k]["lo"] <= s[k]["mean"] <= s[k]["hi"]
        assert s[k]["mean"] == pytest.approx(np.mean([float(r[k]) for r in rows]))
    md = (out / "table1.md").read_text()
    assert "| recon | 2 |" in md and "09:54" in md and "Skipped vanilla_sampling" in md
    assert (out / "table1_per_env.png").stat().st_size > 5000
    chunk = out / "chunks" / "recon_d10_c000.json"
    stamp = chunk.stat().st_mtime_ns

    # Rerun with one more method: the finished recon chunk is read back, only ecr runs.
    calls = []

    def fake_ecr(env, agent, cfg, key, starts, goals, maps, *, params=None, options=None):
        calls.append(options["worlds"])
        assert cfg.feasible_max_steps == math.inf  # the flag's default: the paper's test alone
        return [{**r, "method": "ecr"} for r in rows]

    monkeypatch.setitem(B.METHODS, "ecr", dataclasses.replace(B.METHODS["ecr"], run=fake_ecr))
    assert table1.main([*argv, "--methods", "recon,ecr"]) == 0
    assert calls == [[0, 1]] and chunk.stat().st_mtime_ns == stamp
    res2 = json.loads((out / "results.json").read_text())
    assert res2["methods"] == ["recon", "ecr"] and len(res2["rows"]) == 4

    # Everything finished: no env is built, outputs are rebuilt from the chunks alone.
    monkeypatch.setattr(common, "chunk_episodes", _no_env)
    capsys.readouterr()
    assert table1.main([*argv, "--methods", "recon,ecr"]) == 0
    assert "done, skipped" in capsys.readouterr().out
    assert json.loads((out / "results.json").read_text())["rows"] == res2["rows"]
    assert "Device: cpu (" in (out / "table1.md").read_text()
    # A chunk from another machine: the table names each method's devices.
    ecr_chunk = out / "chunks" / "ecr_d10_c000.json"
    saved = json.loads(ecr_chunk.read_text())
    saved["payload"]["device"] = "gpu (NVIDIA H100 80GB HBM3, 1 device(s))"
    ecr_chunk.write_text(json.dumps(saved))
    assert table1.main([*argv, "--methods", "recon,ecr"]) == 0
    res3 = json.loads((out / "results.json").read_text())
    assert res3["devices"]["ecr"] == ["gpu (NVIDIA H100 80GB HBM3, 1 device(s))"]
    assert res3["devices"]["recon"][0].startswith("cpu (")
    md = (out / "table1.md").read_text()
    assert "Devices: recon: cpu (" in md and "; ecr: gpu (NVIDIA H100 80GB HBM3" in md
    # Other flags than the chunks were run with: refused, naming the file and the flag.
    with pytest.raises(UserError, match=r"recon_d10_c000.json: ran with max_minutes=0.1"):
        table1.main([*argv, "--methods", "recon", "--max-minutes", "0.2"])
    with pytest.raises(UserError, match=r"ran with feasible_max_steps=None, now .*=12.0"):
        table1.main([*argv, "--methods", "recon", "--feasible-max-steps", "12"])
    with pytest.raises(UserError, match="--feasible-max-steps: must be > 0"):
        table1.main([*argv, "--methods", "recon", "--feasible-max-steps", "0"])
    chunk.write_text("{")
    with pytest.raises(UserError, match="unreadable chunk"):
        table1.main([*argv, "--methods", "recon"])


def test_table1_mixed_distances_share_chunks(ckpt, tmp_path, monkeypatch):
    # --mix-distances: 2 goals x 2 distances = 4 worlds in chunks of 3, world i at distance
    # i % 2; each method sees its chunk's starts and goals (checked here, the simulation is
    # faked: the real explorer runs in the test above).
    seen = []

    def fake_recon(env, agent, cfg, key, starts, goals, maps, *, params=None, options=None):
        seen.append((options["worlds"], np.hypot(*(goals[:, :2] - starts[:, :2]).T)))
        return [{"method": "recon", "world": w, "family": f, "exploration_time_s": 60.0 * w,
                 "explore_goal_time_s": 60.0 * w if w < 3 else 1500.0,
                 "navigation_time_s": 1.0, "nav_goal_time_s": 300.0, "sct": 0.0, "success": False,
                 "explore_success": w < 3, "goal_distance_m": 0.0}
                for w, f in zip(options["worlds"], options["families"], strict=True)]  # fmt: skip

    monkeypatch.setitem(B.METHODS, "recon", dataclasses.replace(B.METHODS["recon"], run=fake_recon))
    out = tmp_path / "mix"
    argv = ["--checkpoint", ckpt, "--out", str(out), "--family", "junkyard", "--methods", "recon",
            "--goal-distances", "10,14", "--goals", "2", "--worlds", "3", "--mix-distances",
            "--max-minutes", "25"]  # fmt: skip
    assert table1.main(argv) == 0
    assert [w for w, _ in seen] == [[0, 1, 2], [3]]
    np.testing.assert_allclose(np.concatenate([d for _, d in seen]), [10, 14, 10, 14], atol=1e-3)
    assert sorted(p.name for p in (out / "chunks").iterdir()) == [
        "recon_mix_c000.json", "recon_mix_c001.json"]  # fmt: skip
    res = json.loads((out / "results.json").read_text())
    assert [r["goal_distance_arg"] for r in res["rows"]] == [10, 14, 10, 14]
    assert res["settings"]["mix_distances"] is True
    # Found at 0, 1, 2 minutes (world 3 not found): all 3 within 20 minutes.
    by = res["by_distance"]["recon"]
    assert by["10"]["explore_success"]["mean"] == 1.0 and by["14"]["explore_success"]["mean"] == 0.5
    assert res["summary"]["recon"]["found_within_20min"]["mean"] == 0.75
    # 14 m: world 1 found in 1 minute, world 3 not found: it counts the 25-minute limit
    assert "| recon | 1.00 / 1.00 / 0.00 / 01:00 | 0.50 / 0.50 / 0.00 / 13:00 |" in (
        out / "table1.md").read_text()  # fmt: skip
    seen.clear()  # a rerun reads both chunks back
    assert table1.main(argv) == 0 and seen == []


def test_table2_paper_numbers_and_vanilla_checks(ckpt, tmp_path, capsys):
    out = tmp_path / "t2"
    argv = ["--checkpoint", ckpt, "--out", str(out), *TABLE]
    with pytest.raises(UserError, match="bottleneck=False"):
        table2.main([*argv, "--vanilla-checkpoint", ckpt])
    assert table2.main([*argv, "--methods", "recon,vanilla_sampling"]) == 0
    assert "SKIP vanilla_sampling" in capsys.readouterr().out
    md = (out / "table2.md").read_text()
    assert "| recon | 2 |" in md and "09:56" in md and "00:25.8" in md
    res = json.loads((out / "results.json").read_text())
    assert res["paper"]["recon"] == [596.0, 25.8, 0.92]
    assert (out / "table2_per_env.png").exists()


def test_nonstationary_outputs(ckpt, tmp_path, monkeypatch):
    from recon_jax import navigate

    calls = []
    run_navigation = navigate.run_navigation

    def counted(*a, **k):
        calls.append(1)
        if cut_at and len(calls) == cut_at:
            raise RuntimeError("cut")  # stands in for the GPU call's time limit
        return run_navigation(*a, **k)

    cut_at = 0
    monkeypatch.setattr(navigate, "run_navigation", counted)
    out = tmp_path / "ns"
    argv = ["--checkpoint", ckpt, "--out", str(out), *FAST, "--num-worlds", "2",
            "--goal-distance", "10", "--conditions", "sunny,new_obstacles"]  # fmt: skip
    assert nonstationary.main(argv) == 0
    assert not list((out / "chunks").glob("*.partial.json"))  # removed once the chunk finished
    assert json.loads((out / "results.json").read_text())["partial_chunks"] == []

    # Cut during the last navigation (the control row): the chunk is not finished, but the
    # conditions before it are kept and can be summarised.
    cut_at, calls[:] = len(calls), []
    cut = tmp_path / "ns_cut"
    cut_argv = [*argv[:3], str(cut), *argv[4:]]
    with pytest.raises(RuntimeError, match="cut"):
        nonstationary.main(cut_argv)
    assert not (cut / "chunks" / "c000.json").exists()
    cut_at = 0
    # The summary names the device the chunk ran on, not the one summarising it.
    kept = cut / "chunks" / "c000.partial.json"
    stored = json.loads(kept.read_text())
    stored["payload"]["device"] = "gpu (NVIDIA H100 80GB HBM3, 1 device(s))"
    kept.write_text(json.dumps(stored))
    assert nonstationary.main([*cut_argv, "--summarize-partial"]) == 0
    part = json.loads((cut / "results.json").read_text())
    assert part["device"] == stored["payload"]["device"]
    assert "Device: gpu (NVIDIA H100" in (cut / "nonstationary.md").read_text()
    assert part["partial_chunks"] == [0]
    assert [r["condition"] for r in part["rows"][::2]] == ["unchanged", "sunny", "new_obstacles"]
    assert part["summary"]["unchanged_again"]["n"] == 0 and part["summary"]["sunny"]["n"] == 2
    assert "cut mid-way" in (cut / "nonstationary.md").read_text()
    res = json.loads((out / "results.json").read_text())
    conds = ["unchanged", "unchanged_again", "sunny", "new_obstacles"]
    assert list(res["summary"]) == conds
    rows = res["rows"]
    # Rows: unchanged, each condition, then the control (a second unchanged navigation).
    order = ["unchanged", "sunny", "new_obstacles", "unchanged_again"]
    assert len(rows) == 8 and [r["condition"] for r in rows[::2]] == order
    by = {(r["world"], r["condition"]): r for r in rows}
    for w in (0, 1):
        base = by[(w, "unchanged")]
        for c in conds:
            r = by[(w, c)]
            # One exploration per world: its fields are the same under every condition.
            assert r["exploration_time_s"] == base["exploration_time_s"]
            assert r["graph_nodes"] == base["graph_nodes"] and r["family"] == "junkyard"
            assert 0 <= r["navigation_time_s"] <= LIMIT_NAV and 0 <= r["sct"] <= 1
        # Lighting leaves the map alone; new obstacles can only lengthen the shortest path.
        assert by[(w, "sunny")]["t_star_s"] == pytest.approx(base["t_star_s"])
        assert by[(w, "unchanged_again")]["t_star_s"] == pytest.approx(base["t_star_s"])
        assert by[(w, "new_obstacles")]["t_star_s"] >= base["t_star_s"] - 1e-6
    views = np.load(out / "chunks" / "views_c000.npy")
    assert views.shape == (4, 48, 64, 3) and views.dtype == np.uint8
    md = (out / "nonstationary.md").read_text()
    assert "| new_obstacles |" in md and "| unchanged_again |" in md and "2 worlds" in md
    assert (out / "nonstationary.png").stat().st_size > 5000
    with pytest.raises(UserError, match="--conditions"):
        nonstationary.main([*argv[:-1], "fog"])


def test_coverage_outputs_and_resume(ckpt, tmp_path, monkeypatch):
    out = tmp_path / "cov"
    argv = ["--checkpoint", ckpt, "--out", str(out), "--worlds", "2", "--num-worlds", "2",
            "--family", "junkyard", "--horizon-s", "2", "--minutes", "0.1"]  # fmt: skip
    assert coverage.main(argv) == 0
    res = json.loads((out / "results.json").read_text())
    rows, s = res["rows"], res["summary"]
    assert sorted((r["world"], r["mode"]) for r in rows) == [
        (w, m) for w in (0, 1) for m in ("latent", "random")
    ]
    for r in rows:
        assert len(r["trajectory"]) == 13  # 24 steps + the start, every 2nd pose
        curve = r["area_curve"]
        assert len(curve) == 10 and np.all(np.diff(curve) >= 0) and curve[-1] == r["area_m2"]
        # Never faster than the 1.5 m/s limit; cells within 1 m of the path.
        assert 0 < r["path_length_m"] <= 1.5 * 6.0 + 1e-3 and r["area_m2"] > 0
        assert r["area_m2"] <= 2 * r["path_length_m"] * 1.5 + math.pi * 1.5**2
    ratio = s["latent"]["mean"] / s["random"]["mean"]
    assert s["ratio_latent_over_random"]["mean"] == pytest.approx(ratio)
    assert "Ratio latent / random" in (out / "coverage.md").read_text()
    assert (out / "coverage.png").stat().st_size > 5000
    monkeypatch.setattr(coverage, "chunk_episodes", _no_env)
    assert coverage.main(argv) == 0
    assert json.loads((out / "results.json").read_text())["rows"] == rows


def test_goal_auc_matches_mann_whitney():
    # AUC of "small predicted distance = near pair" = U / (n_pos n_neg) for the negated scores.
    from scipy.stats import mannwhitneyu

    rng = np.random.default_rng(0)
    pos = np.round(rng.normal(3, 2, 40), 1)  # rounded: ties are counted as one half
    neg = np.round(rng.normal(6, 3, 55), 1)
    u = mannwhitneyu(-pos, -neg).statistic
    assert eval_distance.auc(pos, neg) == pytest.approx(u / (40 * 55), rel=1e-12)
    assert eval_distance.auc([1, 2], [3, 4]) == 1.0 and eval_distance.auc([3, 4], [1, 2]) == 0.0
    assert eval_distance.auc([1, 1], [1, 1]) == 0.5


def test_eval_distance_on_synthetic_data(ckpt, tmp_path):
    from recon_jax.data import synthetic

    synthetic.write_synthetic_dataset(tmp_path, sessions=3, files_per_session=1, num_steps=40)
    res = eval_distance.evaluate(ckpt, tmp_path, max_horizon=10, per_segment=16, far=12)
    assert res["near_pairs"] + res["far_pairs"] == res["pairs"] > 0
    assert res["far_pairs"] > 0
    assert sum(b["n"] for b in res["buckets"].values()) == res["near_pairs"]
    for key in ("distance_mae", "constant_mae", "kl_nats", "goal_auc_near3_vs_ge10"):
        assert math.isfinite(res[key]), key
    assert 0.0 <= res["goal_auc_near3_vs_far"] <= 1.0 and res["kl_nats"] >= 0.0
    feas = res["feasibility"]  # the tiny checkpoint is a bottleneck model
    for key in (
        "pass_rate_d_le_3",
        "pass_rate_within_horizon",
        "pass_rate_far",
        "auc_near3_vs_far",
    ):
        assert 0.0 <= feas[key] <= 1.0, key
    rates = [v["d_le_3"] for v in res["stop_test"].values()]
    assert rates == sorted(rates)  # a larger delta1 stops at least as often


def test_feasibility_report_by_hand():
    # 4 near pairs (d = 0, 2, 3, 9) and 3 far ones; tail probabilities chosen by hand.
    tail = np.array([0.5, 0.2, 0.004, 0.9, 0.3, 0.001, 0.002])
    is_near = np.array([True, True, True, True, False, False, False])
    d_true = np.array([0, 2, 3, 9])
    r = eval_distance.feasibility_report(tail, is_near, d_true, 1e-2)
    assert r["pass_rate_d_le_3"] == pytest.approx(2 / 3)  # 0.5, 0.2 pass; 0.004 fails
    assert r["pass_rate_within_horizon"] == pytest.approx(3 / 4)
    assert r["pass_rate_far"] == pytest.approx(1 / 3)  # only 0.3
    # near3 {0.5, 0.2, 0.004} vs far {0.3, 0.001, 0.002}: near > far in 2+1+... pairs:
    # 0.5 beats 3, 0.2 beats 2, 0.004 beats 2 -> 7 of 9
    assert r["auc_near3_vs_far"] == pytest.approx(7 / 9)


def test_stop_test_report_by_hand():
    d_true = np.array([0, 1, 3, 5, 8, 12])
    d_pred = np.array([1.0, 4.5, 2.0, 3.0, 9.0, 3.5])
    far = np.array([30.0, 3.9, 50.0, 6.0])
    r = eval_distance.stop_test_report(d_pred, d_true, far, thresholds=(4, 7))
    # delta1 = 4: near {1, 4.5, 2}: 2 of 3 stop; 4-8 {3, 9}: 1 of 2; 9+ {3.5}: 1; far 3.9: 1 of 4
    assert r["4"] == pytest.approx({"d_le_3": 2 / 3, "d_4_8": 0.5, "d_ge_9": 1.0, "far": 0.25})
    assert r["7"] == pytest.approx({"d_le_3": 1.0, "d_4_8": 0.5, "d_ge_9": 1.0, "far": 0.5})


def test_goal_landscape_stop_test_by_hand():
    # 3 poses within the success radius, 2 beyond 3 m (1 between, counted in neither).
    true = np.array([0.0, 1.0, 1.4, 2.0, 4.0, 8.0])  # the first pose on the goal itself
    d = np.array([2.0, 3.0, 9.0, 1.0, 3.5, 20.0])  # fires near at 0 and 1, beyond 3 m at 4
    tail = np.array([0.5, 0.001, 0.5, 0.5, 0.5, 0.5])  # pose 1's latent is infeasible
    s = goal_landscape.distance_stats(d, true, 4.0, per_world=True, tail=tail, eps=1e-2)
    assert s["stop_near"] == pytest.approx(2 / 3) and s["stop_beyond_3m"] == 0.5
    assert s["feasible_near"] == pytest.approx(2 / 3) and s["feasible_beyond_3m"] == 1.0
    assert s["agent_stop_near"] == pytest.approx(1 / 3) and s["agent_stop_beyond_3m"] == 0.5
    assert s["d_near"] == pytest.approx(14 / 3) and s["d_beyond_3m"] == pytest.approx(11.75)
    # ranks of d 2 3 5 1 4 6 against 1..6: sum of squared differences 16, 1 - 6 * 16 / 210
    assert s["spearman"] == pytest.approx(19 / 35)
    # Pooled, the mean prediction per ring of true distance (empty rings left out).
    rings = goal_landscape.distance_stats(d, true, 4.0)["mean_by_ring_m"]
    assert rings == {"0-1.5": pytest.approx(14 / 3), "1.5-3": 1.0, "3-6": 3.5, "6-10": 20.0}


def test_goal_landscape_scan_by_hand():
    # 2 headings x 4 points: 2 within 1.5 m, 1 at 2 m, 1 at 4 m.
    true = np.array([0.5, 1.2, 2.0, 4.0])
    d = np.array(
        [
            [2.0, 9.0, 5.0, 3.0],  # heading 0: stop test at points 0 and 3
            [7.0, 3.0, 11.0, 30.0],
        ]
    )  # heading 1: at point 1 (its latent infeasible)
    tail = np.array([[0.5, 0.5, 0.5, 0.5], [0.5, 0.001, 0.5, 0.5]])
    s = goal_landscape.scan_stats(d, tail, true, 4.0, 1e-2, triggers=(6.0, 10.0))
    near, mid, far = s["0-1.5m"], s["1.5-3m"], s["3-6m"]
    assert near["points"] == 2 and near["scan_stops"] == 0.5 and near["heading_stops"] == 0.25
    assert near["trigger_6"] == 0.5 and near["trigger_10"] == 1.0  # 2, 3 of 2, 9, 7, 3
    assert mid == {"points": 1, "scan_stops": 0.0, "heading_stops": 0.0,
                   "trigger_6": 0.5, "trigger_10": 0.5}  # fmt: skip
    assert far["scan_stops"] == 1.0 and far["trigger_6"] == 0.5
    assert "beyond_6m" not in s


def test_goal_landscape_goal_shift_by_hand():
    goal = np.arange(2 * 1 * 4 * 3, dtype=np.float32).reshape(2, 1, 4, 3)  # columns 0..3
    right = np.asarray(goal_landscape.goal_shifted(goal, 1))
    np.testing.assert_array_equal(right[:, :, 1:], goal[:, :, :3])  # content moved right
    np.testing.assert_array_equal(right[:, :, 0], goal[:, :, 0])  # the edge column repeated
    left = np.asarray(goal_landscape.goal_shifted(goal, -2))
    np.testing.assert_array_equal(left[:, :, :2], goal[:, :, 2:])
    np.testing.assert_array_equal(left[:, :, 2], goal[:, :, 3])
    np.testing.assert_array_equal(left[:, :, 3], goal[:, :, 3])
    assert goal_landscape.goal_shifted(goal, 0) is goal
    assert np.asarray(goal_landscape.goal_shifted(goal, 9)).shape == goal.shape  # clamped


def test_episode_ends_by_hand(tmp_path):
    def row(method, found, believed, close, d=10):
        return {"method": method, "explore_success": found, "believed_at_goal": believed,
                "closest_approach_m": close, "goal_distance_arg": d}  # fmt: skip

    rows = [
        row("recon", True, True, 0.4),
        row("recon", False, True, 0.9),  # found; false stop
        row("recon", False, False, 1.2),
        row("recon", False, False, 2.0, 80),  # passed; near
        row("recon", False, False, 9.0, 80),
        row("ecr", False, True, 30.0),
    ]  # far; false
    assert [episode_ends.kind(r) for r in rows] == [
        "found", "false stop", "passed", "near", "far", "false stop"]  # fmt: skip
    rep = episode_ends.report(rows)
    assert rep["recon"]["all"] == {"n": 5, "found": 1, "false stop": 1, "passed": 1, "near": 1,
                                   "far": 1, "median_closest_m": 1.2,
                                   "false_stop_median_m": None,
                                   "false_stops_within_3m": None}  # fmt: skip
    rows[1]["end_distance_m"], rows[5]["end_distance_m"] = 2.0, 30.0
    ends = episode_ends.report(rows)
    assert ends["recon"]["all"]["false_stop_median_m"] == 2.0
    assert ends["recon"]["all"]["false_stops_within_3m"] == 1
    assert ends["ecr"]["all"]["false_stops_within_3m"] == 0
    assert rep["recon"]["by_distance"]["80"]["near"] == 1 and rep["ecr"]["all"]["n"] == 1
    path = tmp_path / "results.json"
    path.write_text(json.dumps({"rows": rows}))
    assert episode_ends.main(["--results", str(path), "--out", str(tmp_path / "ends.png")]) == 0
    assert (tmp_path / "ends.png").stat().st_size > 5000
    assert json.loads((tmp_path / "ends.json").read_text())["ecr"]["all"]["false stop"] == 1
    path.write_text(json.dumps({"rows": [{"world": 0}]}))
    with pytest.raises(UserError, match="results.json: rows lack closest_approach_m"):
        episode_ends.main(["--results", str(path)])


def test_graph_edge_report_by_hand():
    # Six node pairs: true 1, 2, 5, 7, 8, 12 m; the first four with matching headings.
    true = np.array([1.0, 2.0, 5.0, 7.0, 8.0, 12.0])
    turn = np.array([0.0, 0.1, 0.2, 0.5, 2.0, 3.0])
    pred = np.array([4.0, 30.0, 10.0, 12.0, 25.0, 18.0])  # steps
    r = graph_edges.summarize(pred, true, turn, edge_threshold=20.0)
    assert r["pairs"] == 6 and r["aligned_pairs"] == 4
    # Ranks of pred: 1, 6, 2, 3, 5, 4 against 1..6, sum d^2 = 22: 1 - 6 * 22 / (6 * 35).
    assert r["spearman"] == pytest.approx(1 - 132 / 210)
    # Aligned: pred ranks 1, 4, 2, 3 against 1..4: 1 - 6 * 6 / (4 * 15) = 0.4.
    assert r["spearman_aligned"] == pytest.approx(0.4)
    # Near (< 3 m): 4, 30; far (> 6 m): 12, 25, 18. Near predicted nearer in 3 of 6 pairs.
    assert r["auc_near_far"] == pytest.approx(0.5)
    assert r["far_pairs_as_edges"] == pytest.approx(2 / 3)  # 12 and 18 < 20
    assert r["near_pairs_as_edges"] == pytest.approx(0.5)
    assert r["by_true_distance"]["1.5-3 m"] == {"pairs": 1, "median_steps": 30.0}


def _replay_by_hand():
    """Four nodes on a line (x = 0, 1, 5, 2 m), hand-set distances (row o_t, column goal)."""
    d = np.full((4, 4), 30.0)
    d[1, 0] = 3.0
    d[2, 0], d[2, 1] = 1.0, 30.0
    d[3, 0], d[3, 1], d[3, 2] = 25.0, 2.0, 10.0
    d[2, 3] = 15.0  # node 2 -> node 3: an in-edge of node 3
    feats = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 0.1], [0.1, 1.0]])
    poses = np.array([[0.0, 0, 0], [1.0, 0, 0], [5.0, 0, 0], [2.0, 0, 0]])
    pixels = np.array([[1.0, 0.0], [0.0, 1.0], [0.0, 1.0], [1.0, 0.0]])  # 2 ~ 1 and 3 ~ 0
    descs = {"features": feats, "pixels": pixels}
    return association_shortlist.replay(d, descs, poses, [1], 20.0, 3.0)


def test_association_shortlist_replay_by_hand():
    out = _replay_by_hand()
    # K = 1: cycles j = 2, 3. Every-node association: node 2 -> 0 (d 1), node 3 -> 1 (d 2).
    # Edges (either direction under 20): node 2 {0}; node 3 {1, 2} (d[3, 2] = 10, d[2, 3] = 15).
    # Near (< 3 m): node 2 none (0 is 5 m away); node 3 {1} (1 m; node 2 is 3 m away).
    # recent: node 2 gets {1} (d 30: excess 29, 4 m), node 3 gets {2} (d 10: excess 8, 3 m).
    assert out["recent", 1] == [(False, 29.0, 0, 1, 0, 0, 4.0), (False, 8.0, 1, 2, 0, 1, 3.0)]
    # features: the most similar node is 0 for node 2 and 1 for node 3: the full choices.
    assert out["features", 1] == [(True, 0.0, 1, 1, 0, 0, 5.0), (True, 0.0, 1, 2, 1, 1, 1.0)]
    # pixels: node 2 is nearest node 1 (d 30, 4 m), node 3 nearest node 0 (d 25: excess 23, 2 m)
    assert out["pixels", 1] == [(False, 29.0, 0, 1, 0, 0, 4.0), (False, 23.0, 0, 2, 0, 1, 2.0)]
    assert [r[-1] for r in out["full", 1]] == [5.0, 1.0]
    assert [r[-1] for r in out["nearest", 1]] == [4.0, 1.0]
    assert out["mixed", 1] == out["pixels", 1]  # K // 2 = 0 recent, then by pixels


def test_association_shortlist_runs_on_a_saved_graph(ckpt, tmp_path):
    import jax
    import jax.numpy as jnp

    from recon_jax import graph as G

    g = G.init_graph(8, (48, 64, 3))
    far = jnp.full((8,), jnp.inf)
    images = jax.random.randint(jax.random.key(0), (5, 48, 64, 3), 0, 256).astype(jnp.uint8)
    for i in range(5):
        g, _ = G.add_node(g, images[i], jnp.array([float(i), 0.0, 0.0]), far, far, 20.0)
    G.save_graph(tmp_path / "graph.npz", g)
    out, png = tmp_path / "s.json", tmp_path / "s.png"
    association_shortlist.main(["--checkpoint", ckpt, "--graphs", str(tmp_path / "graph.npz"),
                                "--k", "1,2", "--out", str(out), "--plot", str(png)])  # fmt: skip
    rows = {(r["rule"], r["k"]): r for r in json.loads(out.read_text())["rows"]}
    assert {r for r, _ in rows} == {*association_shortlist.RULES, "full", "nearest"}
    assert rows["recent", 1]["cycles"] == 3 and rows["recent", 2]["cycles"] == 2  # j > K
    # nodes 1 m apart on a line: the nearest older node of j is j - 1, 1 m away, and the
    # recent rule with K = 1 picks exactly it
    assert rows["nearest", 1]["metres_to_choice"] == pytest.approx(1.0)
    assert rows["recent", 1]["metres_to_choice"] == pytest.approx(1.0)
    assert png.stat().st_size > 0


def test_trace_summary_by_hand():
    from jax.profiler import ProfileData

    # Two steps. Stream 1: a 2 us cuDNN conv at t=0 and a 1 us fusion at t=5 us; stream 2: a
    # 1.5 us GEMM at t=1 us (inside the conv's interval from 1 to 2 us). The "XLA Ops" line
    # repeats kernels by HLO op and must not be counted. Kernel time 4.5 us / 2 steps; busy =
    # [0, 2.5) + [5, 6) = 3.5 us / 2 steps; wall 10 us / 2 steps.
    space = """
    planes { name: "/device:GPU:0"
      lines { id: 1 name: "Stream #13(Compute)" timestamp_ns: 0
        events { metadata_id: 1 offset_ps: 0 duration_ps: 2000000 }
        events { metadata_id: 2 offset_ps: 5000000 duration_ps: 1000000 } }
      lines { id: 2 name: "Stream #14(Compute)" timestamp_ns: 0
        events { metadata_id: 3 offset_ps: 1000000 duration_ps: 1500000 } }
      lines { id: 3 name: "XLA Ops" timestamp_ns: 0
        events { metadata_id: 4 offset_ps: 0 duration_ps: 9000000 } }
      event_metadata { key: 1 value { id: 1 name: "sm90_xmma_fprop_implicit_gemm_conv" } }
      event_metadata { key: 2 value { id: 2 name: "loop_add_fusion" } }
      event_metadata { key: 3 value { id: 3 name: "sm90_xmma_gemm_bf16bf16" } }
      event_metadata { key: 4 value { id: 4 name: "custom-call.3" } }
    }
    planes { name: "/host:CPU" }
    """
    s = trace_summary.summarize(ProfileData.from_text_proto(space), steps=2, wall_s=10e-6)
    assert s["device_planes"] == 1
    assert s["kernels_per_step"] == 1.5
    assert s["kernel_ms_per_step"] == pytest.approx(0.00225)
    assert s["busy_ms_per_step"] == pytest.approx(0.00175)
    assert s["wall_ms_per_step"] == pytest.approx(0.005)
    assert s["busy_fraction"] == pytest.approx(0.35)
    assert s["by_class_ms_per_step"] == pytest.approx(
        {"convolution": 0.001, "fusion": 0.0005, "gemm": 0.00075}
    )
    top = s["top_kernels"]
    assert [k["name"] for k in top] == [
        "sm90_xmma_fprop_implicit_gemm_conv", "sm90_xmma_gemm_bf16bf16", "loop_add_fusion"
    ]  # fmt: skip
    assert [k["share"] for k in top] == pytest.approx([2 / 4.5, 1.5 / 4.5, 1 / 4.5])
    assert trace_summary.kernel_class("memcpy32_post") == "copy"
    # XLA's fusions by their own names, whatever op names they hold; Pallas kernels apart.
    assert trace_summary.kernel_class("loop_convert_pad_fusion_7") == "fusion"
    assert trace_summary.kernel_class("input_reduce_select_fusion_3") == "reduction"
    assert trace_summary.kernel_class("_grad_kernel__2") == "pallas"
    assert trace_summary.kernel_class("_depthwise_forward_kernel__6") == "pallas"
    assert trace_summary.kernel_class("conv2d_c1_k1_nhwc_specialized") == "convolution"
    assert "35%" in trace_summary.format_summary(s)


def test_bench_explore_cycle_writes_the_new_state_over_the_old(tmp_path, monkeypatch):
    """The exploration benchmark times the cycle run_exploration uses, which donates its
    state: XLA's buffer assignment aliases every byte of the state to the outputs (the new
    state is not a second copy), and the chained timing of a donating cycle runs."""
    import bench_explore

    out = tmp_path / "explore.json"
    argv = ["bench_explore.py", "--worlds", "2", "--image-size", "64x48", "--width", "0.25",
            "--capacity", "8", "--buffer-segments", "2", "--horizon-s", "1", "--repeats", "1",
            "--cycle-only", "--out", str(out)]  # fmt: skip
    monkeypatch.setattr(sys, "argv", argv)
    assert bench_explore.main() == 0
    (row,) = json.loads(out.read_text())["rows"]
    assert row["worlds"] == 2 and row["horizon"] == 4 and row["capacity"] == 8
    assert row["cycle_alias_bytes"] == row["state_bytes"] > 0
    # Beyond the aliased state the outputs are the cycle's small per-step records.
    assert 0 < row["cycle_output_bytes"] - row["cycle_alias_bytes"] < 0.01 * row["state_bytes"]
    # Times are the benchmark's to report (docs/BENCHMARKS.md), not the test's to judge.
    assert all(np.isfinite(row[k]) for k in ("cycle", "cycle_half", "steps_per_s"))


def test_bench_association_applies_the_explorers_pixel_cap(tmp_path, monkeypatch):
    """The association benchmark encodes in the chunks explore.cycle would use: with a cap of
    3 slots' pixels for o_t -> nodes (2 worlds x 32x32), 3 slots per call one way, 1 both ways
    (before, it ignored the cap and ran out of GPU memory at 1,024 worlds of 160x120)."""
    import bench_association

    out = tmp_path / "assoc.json"
    cap = 3 * 2 * 32 * 32
    argv = ["bench_association.py", "--worlds", "2", "--image-size", "32x32", "--width", "0.25",
            "--capacity", "8", "--repeats", "1", "--association-max-pixels", str(cap),
            "--out", str(out)]  # fmt: skip
    monkeypatch.setattr(sys, "argv", argv)
    assert bench_association.main() == 0
    (row,) = json.loads(out.read_text())["rows"]
    assert (row["chunk_to"], row["chunk_to_from"], row["max_pixels"]) == (3, 1, cap)
    assert all(np.isfinite(row[k]) for k in ("early", "late", "late_cached", "late_refill"))


def test_light_pairs_scores_each_condition_against_the_sunny_goal(ckpt, tmp_path, monkeypatch):
    # The simulator's part (same walks under each light) is tested in test_sim_collect; here
    # the "twilight" collection is the sunny one written again, so every cross-light pair is
    # the same-light pair and its row must equal the sunny row exactly. A collection of other
    # walks is refused by name.
    from recon_jax.data import synthetic

    def fake_collect(out, conditions, **kw):
        for c in conditions:
            synthetic.write_synthetic_dataset(out / f"data_{c}", sessions=2, files_per_session=1,
                                              num_steps=30, seed=0)  # fmt: skip

    monkeypatch.setattr(light_pairs, "collect_conditions", fake_collect)
    out = tmp_path / "lp"
    argv = ["--checkpoints", ckpt, "--names", "tiny", "--out", str(out),
            "--conditions", "sunny,twilight"]  # fmt: skip
    assert light_pairs.main(argv) == 0
    rows = json.loads((out / "light_pairs.json").read_text())["rows"]
    assert [r["condition"] for r in rows] == ["sunny", "twilight"]
    sunny, dusk = ({k: r[k] for k in light_pairs.KEYS} for r in rows)
    assert sunny == dusk and 0.0 <= sunny["goal_auc"] <= 1.0
    assert (out / "light_pairs.png").stat().st_size > 10_000
    assert "| tiny | twilight |" in (out / "light_pairs.md").read_text()
    other = tmp_path / "other"
    synthetic.write_synthetic_dataset(other, sessions=2, files_per_session=1, num_steps=30, seed=1)
    with pytest.raises(SystemExit, match="not the same trajectory"):
        eval_distance.evaluate(ckpt, out / "data_twilight", goal_data=other)
    # The goal frames are read from --goal-data: the same walks with inverted pictures.
    import h5py

    from recon_jax.data import recon_h5

    sunny_dir, dark = out / "data_sunny", tmp_path / "dark"
    paths = recon_h5.list_files(sunny_dir)
    indices = [recon_h5.index_file(p) for p in paths]
    for path in paths:
        target = dark / Path(path).relative_to(sunny_dir)
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_bytes(Path(path).read_bytes())
        with h5py.File(target, "r+") as f:
            frames = recon_h5.read_frames(f, range(30), None)
            del f[recon_h5.IMAGE_KEY]
            f[recon_h5.IMAGE_KEY] = synthetic.jpeg_dataset_array(
                [synthetic.encode_jpeg(255 - fr) for fr in frames]
            )
    hw = (48, 64)  # the checkpoint's image size
    got = eval_distance.matched_frames(indices, {}, dark, hw)
    for i, path in enumerate(paths):
        with h5py.File(path, "r") as f:
            own = recon_h5.read_frames(f, range(30), hw).astype(np.float32)
        assert np.abs(got[i].astype(np.float32) - (255 - own)).mean() < 8  # JPEG's loss only
    inverted = eval_distance.evaluate(ckpt, sunny_dir, goal_data=dark)
    plain = eval_distance.evaluate(ckpt, sunny_dir)
    assert inverted["pairs"] == plain["pairs"]  # the same pairs, other goal pictures
    assert inverted["distance_mae"] != plain["distance_mae"]
    with h5py.File(recon_h5.list_files(dark)[0], "r+") as f:  # a shorter file is named
        del f[recon_h5.IMAGE_KEY]
        f[recon_h5.IMAGE_KEY] = synthetic.jpeg_dataset_array(
            [synthetic.encode_jpeg(np.zeros((48, 64, 3), np.uint8))] * 5
        )
    with pytest.raises(SystemExit, match="5 frames, .* has 30"):
        eval_distance.matched_frames(indices, {}, dark, hw)
    with pytest.raises(UserError, match="--names"):
        light_pairs.main(["--checkpoints", ckpt, "--names", "a,b", "--out", str(out)])


def test_bench_bn_passes_its_arrays_as_arguments_and_its_modes_agree(monkeypatch):
    # Run 12's batch-512 BN bench failed because its cotangents were closed over: baked into the
    # executable as constants, whose size grows with the batch. Now the program text must not
    # grow with the batch, and the three BN gradients must agree.
    import bench_bn
    import jax

    monkeypatch.setenv("RECON_BATCHNORM", "flax")  # make_step sets it; restored after the test
    shapes = bench_bn.layer_shapes(24, 32)[:4]
    sizes = [len(bench_bn.make_step("flax", b, shapes)[0].lower(
        *bench_bn.make_step("flax", b, shapes)[1]).as_text()) for b in (2, 64)]  # fmt: skip
    assert sizes[1] < 1.05 * sizes[0], sizes
    grads = {}
    for mode in ("flax", "fused", "fuseddot", "pallas"):
        step, args = bench_bn.make_step(mode, 4, shapes)
        grads[mode] = jax.tree.leaves(step(*args))  # the outputs and their gradients
        # the forward's ReLU6 survives compilation (with gradients alone XLA dropped it from
        # the hand-written forms, whose backward does not need the output)
        assert "clamp" in step.lower(*args).compile().as_text(), mode
    for mode in ("fused", "fuseddot", "pallas"):
        for a, b in zip(grads["flax"], grads[mode], strict=True):
            a, b = np.asarray(a, np.float32), np.asarray(b, np.float32)
            assert np.abs(a - b).max() <= 0.05 * np.abs(a).max() + 1e-3, mode


def test_bench_depthwise_shapes_by_hand_and_its_forms_agree(tmp_path, monkeypatch):
    import bench_depthwise

    monkeypatch.setenv("RECON_DEPTHWISE", "mixed")  # main sets it; restored after the test
    # 64x48 at width 0.25: the stem halves to 32x24 with 8 channels; block 2 (stride 2) halves.
    shapes = bench_depthwise.depthwise_shapes(48, 64, 0.25)
    assert len(shapes) == 13
    assert shapes[:3] == [(24, 32, 8, 1), (24, 32, 16, 2), (12, 16, 32, 1)]
    assert shapes[-1] == (2, 2, 256, 1)
    out = tmp_path / "dw.json"
    rows = bench_depthwise.main(
        ["--batch-sizes", "1", "--image-size", "64x48", "--width", "0.25", "--steps", "1",
         "--full-modes", "mixed,mixedtaps,pallas", "--tiles", "64,32,4;16,8,2",
         "--layers", "0,1,11", "--out", str(out)]
    )  # fmt: skip
    assert [(r["part"], r["mode"]) for r in rows] == [
        ("wgrad", "conv32"), ("wgrad", "taps"),
        ("wgrad", "pallas@64,32,4"), ("wgrad", "pallas@16,8,2"),
        ("forward", "cudnn"), ("forward", "pallas@64,32,4"), ("forward", "pallas@16,8,2"),
        ("full", "mixed"), ("full", "mixedtaps"), ("full", "pallas"),
    ]  # fmt: skip
    assert all(r["max_rel_diff_vs_first"] < 1e-5 for r in rows if r["part"] == "wgrad")
    # bf16 outputs: one rounding step apart at most (the sums agree closer)
    assert all(r["max_rel_diff_vs_first"] < 2**-7 for r in rows if r["part"] == "forward")
    assert json.loads(out.read_text()) == rows
    assert {r["device"] for r in rows} == {"cpu"}


def test_pixel_pairs_is_blind_to_exposure_and_sees_inversion(tmp_path):
    import h5py
    import pixel_pairs

    from recon_jax.data import recon_h5, synthetic

    frames = np.random.default_rng(0).integers(0, 256, (5, 6, 8, 3)).astype(np.uint8)
    f = pixel_pairs.standardised(frames, "rgb")
    np.testing.assert_allclose(f.mean(1), 0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(f, axis=1), 1, atol=1e-12)
    brighter = (frames.astype(np.float64) * 0.5 + 20).astype(np.float64)  # a * x + b, unrounded
    np.testing.assert_allclose(pixel_pairs.standardised(brighter, "rgb"), f, atol=1e-12)
    assert pixel_pairs.standardised(frames, "gray/4").shape == (5, 2)  # 6x8 -> 1x2 blocks

    # Folders in light_pairs.py's layout: the same walks, sunny, darker (x0.5) and inverted.
    def relit(name, fn):
        for path in recon_h5.list_files(tmp_path / "data_sunny"):
            target = tmp_path / name / path.relative_to(tmp_path / "data_sunny")
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_bytes(path.read_bytes())
            with h5py.File(target, "r+") as h:
                fr = recon_h5.read_frames(h, range(h[recon_h5.IMAGE_KEY].shape[0]), None)
                del h[recon_h5.IMAGE_KEY]
                h[recon_h5.IMAGE_KEY] = synthetic.jpeg_dataset_array(
                    [synthetic.encode_jpeg(fn(x)) for x in fr]
                )

    synthetic.write_synthetic_dataset(tmp_path / "data_sunny", sessions=3, files_per_session=1,
                                      num_steps=60, seed=0)  # fmt: skip
    relit("data_dark", lambda x: (x // 2).astype(np.uint8))
    relit("data_inverted", lambda x: 255 - x)
    out = tmp_path / "pix.md"
    argv = ["--data", str(tmp_path), "--conditions", "sunny,dark,inverted", "--out", str(out)]
    assert pixel_pairs.main(argv) == 0
    rows = {
        (r["condition"], r["feature"]): r for r in json.loads(out.with_suffix(".json").read_text())
    }
    sunny, dark, inv = (rows[(c, "rgb")] for c in ("sunny", "dark", "inverted"))
    assert sunny["pairs"] == dark["pairs"] == inv["pairs"] > 100
    assert sunny["goal_auc"] > 0.6  # the synthetic walks' near frames look alike
    assert abs(dark["goal_auc"] - sunny["goal_auc"]) < 0.03  # exposure: only JPEG and rounding
    assert inv["goal_auc"] < 1 - sunny["goal_auc"] + 0.05  # inversion flips the correlation
    assert "| dark | gray/4 |" in out.read_text()


def test_plot_train_trace_reads_bench_train_rows_and_finds_the_first_nan(tmp_path, capsys):
    import plot_train_trace

    loss = [28.0, 10.0, 4.0, 2.0, float("nan"), 1.0]
    run = {"device_kind": "cpu", "train_step": [
        {"batch_size": 4, "dtype": "bf16", "depthwise": "mixed", "samples_per_s": 10.0,
         "trace": {"loss": loss, "grad_norm": [1.0, 2, 3, 4, 5, 6]}},
        {"batch_size": 4, "dtype": "f32", "depthwise": "conv", "samples_per_s": 5.0,
         "trace": {}},  # no trace (timing only): skipped
    ]}  # fmt: skip
    path = tmp_path / "run.json"
    path.write_text(json.dumps(run))
    rows = plot_train_trace.load_traces([path])
    assert [r["label"] for r in rows] == ["bf16 batch 4 depthwise mixed"]
    s = plot_train_trace.summarize(rows[0]["series"]["loss"])
    assert (s["first"], s["middle"], s["first_nonfinite"]) == (28.0, 2.0, 4)
    assert s["last_tenth_mean"] == 1.0  # the last tenth of 6 steps: the last step
    plot_train_trace.main([str(path), "--out", str(tmp_path / "t.png")])
    assert (tmp_path / "t.png").stat().st_size > 1000
    assert "first non-finite: 4" in capsys.readouterr().out
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(SystemExit, match="bad.json: not a bench_train JSON"):
        plot_train_trace.load_traces([tmp_path / "bad.json"])


def test_look_turns_by_hand(tmp_path):
    # World 0: drives 10 steps east at 0.4 m a step, turns in place a full turn over 12 steps
    # (0.55 rad a step) 1 m from the goal, drives on; then a driving turn (moves 0.4 m a step
    # while turning as fast), which is no turn in place. World 1: straight, never within the
    # radius. Worked out: world 0 has one turn in place, inside the radius; it passed (closest
    # 0.5 m, not found) with a turn inside.
    drive = [(0.4 * t, 0.0, 0.0) for t in range(10)]
    x0 = drive[-1][0]
    spin = [(x0, 0.0, 0.55 * k) for k in range(1, 13)]
    yaw0 = spin[-1][2]
    arc = [(x0 + 0.4 * k, 0.0, yaw0 + 0.55 * k) for k in range(1, 20)]
    runs = tmp_path / "run"
    worlds = {
        0: (drive + spin + arc, [x0 + 1.0, 0.0, 0.0], 0.5),
        1: (drive * 3, [50.0, 0, 0], 40.0),
    }
    rows = []
    for w, (traj, goal, closest) in worlds.items():
        d = runs / f"world_{w}"
        d.mkdir(parents=True)
        np.save(d / "trajectory.npy", np.array(traj, np.float32))
        (d / "episode.json").write_text(json.dumps({"goal": goal}))
        rows.append({"world": w, "closest_approach_m": closest, "explore_success": False})
    (runs / "results.json").write_text(json.dumps(rows))
    assert look_turns.turns_in_place(np.array(spin * 1, np.float32)) == []  # shorter than a window
    s = look_turns.summarize(runs)
    assert s == {
        "runs": 2, "turns": 1, "turns_per_run": 0.5, "turns_within_3m": 1,
        "turns_within_radius": 1, "passed_runs": 1, "passed_runs_with_a_turn_inside": 1,
    }  # fmt: skip


def test_bench_train_times_each_form_in_process_and_isolated(tmp_path, monkeypatch):
    import bench_train

    from recon_jax.models.mobilenet import multiply_adds

    # bench_step sets the RECON_* choices for each configuration: restored after this test.
    for name in ("DEPTHWISE", "POINTWISE", "BATCHNORM", "STEM", "DEPTHWISE_DGRAD"):
        monkeypatch.setenv(f"RECON_{name}", "auto")
    small = ["--image-size", "64x48", "--width", "0.25", "--blocks", "1", "--batch-sizes", "4",
             "--dtypes", "f32", "--steps", "1", "--warmup", "1"]  # fmt: skip
    out = tmp_path / "in_process.json"
    bench_train.main([*small, "--stem", "conv,patches", "--out", str(out)])
    run = json.loads(out.read_text())
    assert run["blocks"] == 1
    flops = 6 * sum(multiply_adds(c, 48, 64, 0.25, 1) for c in (6, 3))
    assert run["train_gflop_per_sample"] == pytest.approx(flops / 1e9)
    rows = run["train_step"]
    assert [(r["stem"], r["stem_resolved"], r["depthwise_resolved"]) for r in rows] == [
        ("conv", "conv", "shift"),
        ("patches", "patches", "shift"),
    ]
    assert all(r["samples_per_s"] > 0 and r["first_nonfinite_step"] is None for r in rows)
    # Two forms of one function from one init and batch: the same loss after two steps.
    assert rows[1]["loss"] == pytest.approx(rows[0]["loss"], rel=1e-4)
    # --isolate: the same configuration timed in a process of its own gives the same row.
    out = tmp_path / "isolated.json"
    bench_train.main([*small, "--stem", "patches", "--isolate", "--out", str(out)])
    (row,) = json.loads(out.read_text())["train_step"]
    assert row["stem"] == "patches" and row["loss"] == pytest.approx(rows[1]["loss"], rel=1e-5)
    with pytest.raises(SystemExit, match="--torch times the paper's 13-block model"):
        bench_train.main([*small, "--torch"])
