"""RECON, its ablations and the paper's baselines, selectable by name (`METHODS`).

All run through the same batched harness and scoring (baselines/common.py): same env, same
control rate and time limits (ExploreConfig), same success / SCT / coverage metrics. Paper
numbers (Table 1, Table 2) are kept beside each method as (exploration s, navigation s, SCT).
"""

from __future__ import annotations

from recon_jax.baselines.ans import run_ans
from recon_jax.baselines.common import RESULT_KEYS, Method, score_episodes, summary_row
from recon_jax.baselines.graph_methods import (
    calibration_images,
    fit_joint_prior,
    run_ecr,
    run_reactive,
    run_recon,
    run_vanilla,
    run_ving,
)
from recon_jax.baselines.ppo import run_infobot, run_ppo_rnd
from recon_jax.errors import UserError

METHODS: dict[str, Method] = {
    m.name: m
    for m in (
        Method("recon", run_recon, "RECON: Alg. 1 + Alg. 2", paper=(594, 26, 0.92)),
        Method("ecr", run_ecr, "random action sequences at the frontier (Ours + ECR / Random "
               "Actions)", paper=(894, 31, 0.73)),
        Method("ving", run_ving, "random action sequences, graph without visit counts (random "
               "neighbour as frontier)", paper=(1188, 34, 0.60)),
        Method("reactive", run_reactive, "no graph: goal latent when feasible else prior sample; "
               "navigation = the same reactive loop", paper=(714, 37.4, 0.63)),
        Method("vanilla_sampling", run_vanilla, "no bottleneck; Gaussian fitted to the encoder "
               "outputs as the joint prior", bottleneck=False, paper=(846, 28.7, 0.83)),
        Method("infobot", run_infobot, "IB goal policy re-encoded every step + PPO residual with a "
               "KL decision-state bonus, no memory", paper=(1416, 48, 0.21)),
        Method("ppo_rnd", run_ppo_rnd, "PPO with an RND bonus on frozen encoder features, reward "
               "from predicted distance", paper=(1278, 47, 0.22)),
        Method("ans", run_ans, "metric map from depth + known pose, nearest-frontier exploration, "
               "RECON distance to detect the goal", paper=(1260, 45, 0.33)),
    )
}  # fmt: skip


def get_method(name: str) -> Method:
    if name not in METHODS:
        raise UserError(f"--methods: unknown method {name!r} (choose from {', '.join(METHODS)})")
    return METHODS[name]


def parse_methods(text: str) -> list[Method]:
    return [get_method(t.strip()) for t in text.split(",") if t.strip()]


__all__ = [
    "METHODS",
    "RESULT_KEYS",
    "Method",
    "calibration_images",
    "fit_joint_prior",
    "get_method",
    "parse_methods",
    "score_episodes",
    "summary_row",
]
