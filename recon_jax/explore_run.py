"""The host driver of exploration (paper Alg. 1): start the episodes, repeat `explore.cycle`
until every world stops or the time limit, fine-tune between cycles, keep the trajectories.

explore.py holds the pure, jitted cycle; this module is the Python loop around it and the
helpers other drivers share (navigation, the baselines, the experiments): `env_jit` keeps one
compiled function per env and setting, `start_episode` resets and renders in one call.
"""

from __future__ import annotations

import dataclasses
import math
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import optax

from recon_jax import agent_model as am
from recon_jax.errors import UserError
from recon_jax.explore import (
    ExploreState,
    cache_follows_weights,
    cycle,
    init_state,
    mark_stale,
    node_cache,
    shortlisting,
)
from recon_jax.explore_config import ExploreConfig, ExploreParams


def env_jit(env, name, make):
    """The jitted function `name` of this env, built by make() on first use.

    Kept on the env object itself (so it lives and dies with the env): repeated runs on one env
    (exploration then navigation, several sweeps, benchmarks) trace and compile once. `name`
    must include every static setting the function closes over (e.g. the ExploreConfig).
    """
    cache = env.__dict__.setdefault("_recon_jit_cache", {})
    if name not in cache:
        cache[name] = make()
    return cache[name]


def donating_cycle(env, cfg: ExploreConfig):
    """jitted (agent, params, state) -> (state, outputs): one Alg. 1 cycle (explore.cycle) that
    donates `state`, whose arrays are deleted by the call; pass the returned state on."""
    return jax.jit(lambda a, p, s: cycle(env, cfg, a, p, s), donate_argnums=2)


def start_episode(env, key, start_poses, goal_poses, fields=None):
    """(env_state, obs [N, h, w, 3], goal images [N, h, w, 3]) with the robots at start_poses
    [N, 3] and the goal photos taken at goal_poses [N, 3]: one jitted call (compiled once per
    env; an eager MJX-Warp reset + render costs seconds of op-by-op dispatch).

    fields: batched WorldFields (env.world_fields of changed worlds, e.g. a non-stationary
    condition) to start the robots in; the goal photos are still taken in the env's own
    worlds, as a user's photo predates the change."""

    def make():
        def start(k, s, g, fields):
            if fields is None:
                st = photo = env.reset(k, s)
            else:  # (a trace of its own: jit keys on the pytree structure of fields)
                st, photo = env.reset(k, s, fields=fields), env.reset(k, s)
            return st, env.observe(st), env.goal_images(photo, g)

        return jax.jit(start)

    s = jnp.asarray(start_poses, jnp.float32)
    return env_jit(env, "start_episode", make)(key, s, jnp.asarray(goal_poses, jnp.float32), fields)


def record_poses(pieces, poses, moving, stopped) -> None:
    """Appends a cycle's driven poses (poses [N, H, 3] where moving [N, H]) to each world's
    trajectory pieces; a world that stopped in this cycle (stopped [N]) also gets the pose it
    came to rest at (the robot coasts for a moment after its last command, and success is
    judged where it stands)."""
    for i, pc in enumerate(pieces):
        pc.append(poses[i][moving[i]])
        if stopped[i] and not moving[i, -1]:
            last = next(p[-1] for p in reversed(pc) if len(p))
            if np.max(np.abs(poses[i, -1] - last)) > 1e-4:
                pc.append(poses[i, -1:])


def check_resolution(obs, agent: am.AgentModel) -> None:
    """The camera must render at the model's input size (no silent resizing)."""
    want = tuple(agent.acting().cfg.image_shape)
    got = tuple(obs.shape[1:])
    if got != want:
        raise UserError(
            f"camera renders {got[1]}x{got[0]} but the model expects {want[1]}x{want[0]} "
            "(build the env with the model's image size)"
        )


@dataclasses.dataclass
class ExploreRun:
    """Host-side result of `run_exploration` (numpy arrays, one entry per world)."""

    state: ExploreState
    agent: am.AgentModel
    trajectories: list  # [T_i + 1, 3] ground-truth poses from the start
    steps: np.ndarray  # [N] control steps until the agent stopped (or the time limit)
    stopped: np.ndarray  # [N] bool: the agent believed it reached the goal
    cycles: int
    finetune_losses: list  # Eq. 2 after each jitted chunk of finetune_chunk steps
    finetune_rounds: int = 0  # fine-tuning rounds (each of one or more chunks)
    interrupted: bool = False  # stopped by should_stop before the agents' stops or time limit


def run_exploration(
    env,
    agent: am.AgentModel,
    cfg: ExploreConfig,
    key,
    start_poses,
    goal_poses,
    params: ExploreParams | None = None,
    log=None,
    should_stop=None,
) -> ExploreRun:
    """Alg. 1 in all worlds until every agent believes it is at its goal or the time limit.

    env: BatchedEnv-like (reset, step, observe, goal_images); agent: am.split_model(model);
    start_poses, goal_poses: [N, 3]. Fine-tuning (if cfg.finetune) updates one shared model.
    should_stop: called after each cycle; True ends the run there (ExploreRun.interrupted),
    with every world's graph and route so far (a user's Ctrl-C, commands/explore.py).
    """
    p = cfg.params() if params is None else params
    k_reset, k_run, k_ft = jax.random.split(key, 3)
    start_poses = jnp.asarray(start_poses, jnp.float32)
    env_state, obs, goal = start_episode(env, k_reset, start_poses, goal_poses)
    check_resolution(obs, agent)
    s = init_state(cfg, env_state, obs, goal, start_poses, k_run)
    # The node cache (late-fusion node features; the shortlist's descriptors): computed alone,
    # not as a jitted state -> state, which would copy the whole graph and buffer at each call;
    # recomputed after a fine-tuning round only where it depends on the weights.
    cache_fn = env_jit(env, ("node_cache", cfg), lambda: jax.jit(partial(node_cache, cfg)))

    def refresh(a, s):
        nf, nu = cache_fn(a, s.graph.node_obs, s.graph.valid)
        return s.replace(node_feats=nf, node_unit=nu)

    if am.is_late_fusion(agent.acting()) or shortlisting(cfg):
        s = refresh(agent, s)
    refresh_after_finetune = cache_follows_weights(cfg, agent)
    # The cycle donates its state: XLA writes the new graph, buffer and sim state over the
    # old instead of holding both (13.6 MB a world at 160x120, BENCHMARKS.md run 9). A copy
    # first, so no array the caller holds (start_poses, the env's fields) is donated with it.
    s = jax.tree.map(jnp.copy, s)
    step_fn = env_jit(env, ("cycle", cfg), lambda: donating_cycle(env, cfg))
    if cfg.finetune:
        optimizer = optax.adam(cfg.learning_rate)
        opt_state = optimizer.init(agent.params)
        ft = am.make_finetune(
            optimizer,
            batch_size=cfg.finetune_batch,
            chunk=cfg.finetune_chunk,
            negative_fraction=cfg.finetune_negative_fraction,
            negative_distance=cfg.finetune_negative_distance,
            negative_min_gap=cfg.finetune_negative_min_gap,
        )
    pieces = [[np.asarray(start_poses[i])[None]] for i in range(obs.shape[0])]
    losses, c, finetuned, interrupted = [], 0, 0, False
    was_done = np.zeros(len(pieces), bool)
    for c in range(1, cfg.max_cycles + 1):
        s, out = step_fn(agent, p, s)
        poses, moving = np.asarray(out["poses"]), np.asarray(out["moving"])
        done = np.asarray(s.done)
        record_poses(pieces, poses, moving, done & ~was_done)
        was_done = done
        if log is not None:
            log(c, s, out)
        if bool(jnp.all(s.done)):
            break
        if should_stop is not None and should_stop():
            interrupted = True
            break
        if cfg.finetune and c % cfg.finetune_every == 0:
            n_samples = int(jnp.sum(s.buffer.length))
            # gamma epochs over the stored samples in whole chunks (the unit the step is
            # compiled for): rounded up, within the cap's whole chunks, at least one.
            needed = math.ceil(cfg.finetune_epochs * n_samples / cfg.finetune_batch)
            cap = cfg.finetune_max_steps // cfg.finetune_chunk  # whole chunks (ExploreConfig)
            rounds = min(math.ceil(needed / cfg.finetune_chunk), cap)
            finetuned += bool(n_samples)
            for _ in range(max(1, rounds) if n_samples else 0):
                k_ft, k = jax.random.split(k_ft)
                agent, opt_state, loss = ft(agent, opt_state, s.buffer, k, jnp.float32(cfg.beta))
                losses.append(float(loss))
            # The nodes' features, and o_t's carried distances, under the fine-tuned weights.
            s = mark_stale(refresh(agent, s) if refresh_after_finetune else s)
    return ExploreRun(
        state=s,
        agent=agent,
        trajectories=[np.concatenate(pc) for pc in pieces],
        steps=np.asarray(s.steps),
        stopped=np.asarray(s.done),
        cycles=c,
        finetune_losses=losses,
        finetune_rounds=finetuned,
        interrupted=interrupted,
    )
