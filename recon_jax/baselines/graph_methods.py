"""RECON and the methods that reuse Alg. 1 / Alg. 2 with one component swapped (explore.py hooks).

- "recon": Alg. 1 + Alg. 2 as in explore.py / navigate.py.
- "ecr" (Table 1 "Ours + ECR", Table 2 "Random Actions"): at the frontier, a random action
  sequence (the data-collection random walk, H steps) replaces the rollout to a latent sampled
  from the prior; everything else (graph, counts, fine-tuning, Alg. 2) is RECON's.
- "ving": random action sequences as ECR, and a graph WITHOUT visitation counts: the frontier
  node is a uniformly random neighbour within delta2 (ExploreConfig.frontier =
  "random_neighbor") instead of the least visited one. Navigation is Alg. 2 on its graph.
- "reactive" (Table 2): RECON without the graph. Each cycle rolls out to the goal latent when the
  goal is feasible, else to a prior sample from where the robot is (no frontier to return to);
  no nodes are stored. Navigation has no memory either: the same reactive loop runs again from
  the start with the fine-tuned model (no further fine-tuning), under the navigation time limit.
- "vanilla_sampling" (Table 2): RECON with a model trained WITHOUT the bottleneck
  (ModelConfig(bottleneck=False): z is deterministic, no KL). Its z has no N(0, I) prior, so the
  "joint prior" is a diagonal Gaussian fitted to the encoder's outputs on calibration image
  pairs (`fit_joint_prior`); prior samples and the feasibility test use it
  (ExploreParams.prior_mean / prior_std). Calibration images come from TRAINING worlds
  rendered through the same env (`calibration_images`), i.e. the offline data's distribution,
  never from the test world.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from recon_jax import explore_run as ER
from recon_jax import navigate as N
from recon_jax.baselines.common import score_episodes


def _phase_log(options, phase):
    """options["progress"](phase, cycle, state, outputs) (episodes.progress_log), bound to a
    phase."""
    log = options.get("progress")
    return None if log is None else (lambda *a: log(phase, *a))


def _episode(name, env, agent, cfg, key, starts, goals, maps, params, options):
    options = options or {}
    k_exp, k_nav = jax.random.split(key)
    ex = ER.run_exploration(
        env, agent, cfg, k_exp, starts, goals, params=params, log=_phase_log(options, "explore")
    )
    nav = N.run_navigation(
        env, ex.agent, ex.state.graph, cfg, k_nav, starts, goals, params=params,
        log=_phase_log(options, "navigate"),
    )  # fmt: skip
    return score_episodes(
        cfg, name, starts, goals, maps, ex.trajectories, ex.steps, nav.trajectories, nav.steps,
        graphs=ex.state.graph, believed=ex.stopped, worlds=options.get("worlds"),
        families=options.get("families"),
    )  # fmt: skip


def run_recon(env, agent, cfg, key, starts, goals, maps, *, params=None, options=None):
    return _episode("recon", env, agent, cfg, key, starts, goals, maps, params, options)


def run_ecr(env, agent, cfg, key, starts, goals, maps, *, params=None, options=None):
    cfg = dataclasses.replace(cfg, subgoal_strategy="random_actions")
    return _episode("ecr", env, agent, cfg, key, starts, goals, maps, params, options)


def run_ving(env, agent, cfg, key, starts, goals, maps, *, params=None, options=None):
    cfg = dataclasses.replace(cfg, subgoal_strategy="random_actions", frontier="random_neighbor")
    return _episode("ving", env, agent, cfg, key, starts, goals, maps, params, options)


def run_reactive(env, agent, cfg, key, starts, goals, maps, *, params=None, options=None):
    options = options or {}
    # capacity 1: the start node only (never read; keeps the per-cycle encoder batch small).
    cfg = dataclasses.replace(cfg, use_graph=False, capacity=1)
    k_exp, k_nav = jax.random.split(key)
    ex = ER.run_exploration(
        env, agent, cfg, k_exp, starts, goals, params=params, log=_phase_log(options, "explore")
    )
    nav_cfg = dataclasses.replace(cfg, time_limit_s=cfg.nav_time_limit_s, finetune=False)
    nav = ER.run_exploration(
        env, ex.agent, nav_cfg, k_nav, starts, goals, params=params,
        log=_phase_log(options, "navigate"),
    )  # fmt: skip
    return score_episodes(
        cfg, "reactive", starts, goals, maps, ex.trajectories, ex.steps, nav.trajectories,
        nav.steps, believed=ex.stopped, worlds=options.get("worlds"),
        families=options.get("families"),
    )  # fmt: skip


def calibration_images(env, key, num_pairs: int = 256, near_m: float = 5.0, seed: int = 1):
    """(obs, goal) uint8 [P, H, W, 3] pairs for fitting the joint prior.

    With a sim BatchedEnv: TRAINING-split worlds (same pool and map size, swapped in as new
    WorldFields: no recompile), poses drawn in free space, each goal within near_m of its
    observation (the offline data pairs frames at most max_horizon steps apart). Any other env
    (the test stand-in): random poses of env.reset.
    """
    n = env.cfg.num_worlds if hasattr(env, "cfg") else env.n
    rounds = max(1, -(-num_pairs // n))
    rng = np.random.default_rng(seed)
    if hasattr(env, "world_fields"):
        from recon_jax.sim import scenes

        w = scenes.generate_worlds(
            n, split="train", seed=10_000 + seed, size_m=env.worlds.size_m, pool=env.worlds.pool
        )
        occ, origin, res = scenes.occupancy_grid(w, resolution_m=0.5)
        state = env.reset(key, w.start, fields=env.world_fields(w))

        def draw(i):
            free = np.argwhere(~occ[i])
            r, c = free[rng.integers(len(free))]
            return np.array([origin[0] + (c + 0.5) * res, origin[1] + (r + 0.5) * res])
    else:
        state = env.reset(key)
        half = getattr(env, "half", 5.0) * 0.8
        draw = lambda i: rng.uniform(-half, half, 2)  # noqa: E731
    render = ER.env_jit(env, "calibration_render", lambda: jax.jit(env.goal_images))
    obs, goal = [], []
    for _ in range(rounds):
        a = np.array([[*draw(i), rng.uniform(-np.pi, np.pi)] for i in range(n)], np.float32)
        b = a.copy()
        b[:, :2] += rng.uniform(-near_m, near_m, (n, 2)) / np.sqrt(2)
        b[:, 2] += rng.uniform(-0.5, 0.5, n)
        obs.append(np.asarray(render(state, jnp.asarray(a))))
        goal.append(np.asarray(render(state, jnp.asarray(b))))
    return np.concatenate(obs)[:num_pairs], np.concatenate(goal)[:num_pairs]


def fit_joint_prior(agent, obs, goal, batch: int = 64, min_std: float = 1e-3):
    """Diagonal Gaussian fitted to the encoder means on pairs: (mean [L], std [L]) float32."""
    enc = jax.jit(lambda a, o, g: a.acting().encode(o, g)[0])
    zs = [np.asarray(enc(agent, obs[i : i + batch], goal[i : i + batch])) for i in
          range(0, len(obs), batch)]  # fmt: skip
    z = np.concatenate(zs).astype(np.float64)
    return jnp.asarray(z.mean(0), jnp.float32), jnp.asarray(
        np.maximum(z.std(0), min_std), jnp.float32
    )


def run_vanilla(env, agent, cfg, key, starts, goals, maps, *, params=None, options=None):
    """RECON with the no-bottleneck model and the fitted joint prior (module docstring).

    options["prior"]: a precomputed (mean, std); else options["calibration"] (obs, goal) pairs;
    else `calibration_images(env, ...)`.
    """
    options = options or {}
    if agent.acting().cfg.bottleneck:
        from recon_jax.errors import UserError

        raise UserError("vanilla_sampling needs a model trained with bottleneck=False")
    k_cal, key = jax.random.split(key)
    prior = options.get("prior")
    if prior is None:
        pairs = options.get("calibration") or calibration_images(env, k_cal)
        prior = fit_joint_prior(agent, *pairs)
    p = cfg.params() if params is None else params
    p = p.replace(prior_mean=prior[0], prior_std=prior[1])
    return _episode("vanilla_sampling", env, agent, cfg, key, starts, goals, maps, p, options)
