"""PPO + RND and (offline) InfoBot: on-policy RL fine-tuning on top of the pretrained model.

Both are a small jitted PPO (clipped surrogate, GAE, Adam via optax) trained ONLINE across the
batched worlds, one shared set of weights (as RECON's fine-tuning shares its model):
- Observation of the policy: the pretrained decoder's MobileNet features of o_t (frozen) and the
  encoder mean of p(z | o_t, o_g) (the goal, as the pretrained model sees it) -> [F + L].
- Extrinsic reward: the robot has no ground truth, so the goal signal is the model's predicted
  distance: progress_coef * (d_t - d_{t+1}) (steps of progress) + arrive_reward when the agent
  believes it is at the goal (the same test as RECON: feasible and d < delta1, which also ends
  its episode), - collision_penalty on a collision.
- "ppo_rnd": Gaussian MLP policy from scratch on those inputs, intrinsic reward = Random Network
  Distillation error ||f(x) - f_target(x)||^2 on the frozen features (target a fixed random MLP,
  predictor trained on the visited states), divided by its running mean (Burda et al. 2018).
- "infobot": the goal-conditioned IB policy itself, i.e. the decoder's action for z = the
  encoder mean of the goal re-encoded at EVERY step (closed loop, no memory, no subgoals), plus a
  learned residual MLP initialised at zero, with InfoBot's exploration bonus KL(p(z | o_t, o_g)
  || r(z)) (high at "decision states", Goyal et al. 2019) divided by its running mean. It differs
  from InfoBot as published: the bottleneck encoder is the pretrained RECON encoder (frozen, not
  learned jointly by RL), and RL only adapts the residual action head.
Navigation (the second traversal) reruns the learned policy deterministically (mean action) from
the start toward the goal, with the weights at the end of exploration.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from recon_jax import agent_model as am
from recon_jax import explore as E
from recon_jax import explore_run as ER
from recon_jax.baselines.common import (
    explore_limit_steps,
    nav_limit_steps,
    score_episodes,
    step_progress,
    trajectories_from,
)


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """rollout_steps: env steps per PPO iteration (shape: static). Rewards as in the docstring."""

    rollout_steps: int = 20
    hidden: int = 64
    epochs: int = 4
    minibatches: int = 4
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip: float = 0.2
    learning_rate: float = 3e-4
    ent_coef: float = 0.01
    vf_coef: float = 0.5
    bonus_coef: float = 0.5
    progress_coef: float = 0.1
    arrive_reward: float = 10.0
    collision_penalty: float = 0.5
    rnd_dim: int = 32
    init_log_std: float = -0.5
    bonus_ema: float = 0.9


def _mlp_init(key, sizes, last_scale=1.0):
    ps = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
        key, k = jax.random.split(key)
        scale = last_scale if i == len(sizes) - 2 else 1.0
        w = jax.random.normal(k, (a, b)) * scale * math.sqrt(2.0 / a)
        ps.append({"w": w, "b": jnp.zeros((b,))})
    return ps


def _mlp(ps, x):
    for i, layer in enumerate(ps):
        x = x @ layer["w"] + layer["b"]
        if i < len(ps) - 1:
            x = jnp.tanh(x)
    return x


@struct.dataclass
class PPOState:
    """params: {"pi", "v", "log_std" [2], "rnd"} (trained); target: frozen RND target MLP;
    opt: optax state; bonus_scale: [] running mean of the raw intrinsic bonus."""

    params: dict
    target: list
    opt: optax.OptState
    bonus_scale: jax.Array


def init_ppo(key, in_dim: int, feat_dim: int, pcfg: PPOConfig, residual: bool):
    k1, k2, k3, k4 = jax.random.split(key, 4)
    h = pcfg.hidden
    params = {
        # InfoBot's residual starts at zero (the pretrained IB policy); PPO+RND's head is small.
        "pi": _mlp_init(k1, [in_dim, h, h, 2], last_scale=0.0 if residual else 0.01),
        "v": _mlp_init(k2, [in_dim, h, h, 1]),
        "log_std": jnp.full((2,), pcfg.init_log_std, jnp.float32),
        "rnd": _mlp_init(k3, [feat_dim, h, pcfg.rnd_dim]),
    }
    target = _mlp_init(k4, [feat_dim, h, pcfg.rnd_dim])
    opt = optax.adam(pcfg.learning_rate).init(params)
    return PPOState(params, target, opt, jnp.ones(()))


def _perceive(m, kind, ps: PPOState, obs, goal, key, p: E.ExploreParams):
    """(x [N, F+L], feats, base action [N, 2], d [N], arrived [N], raw bonus [N])."""
    feats = jax.lax.stop_gradient(m.obs_features(obs))
    mean, log_std = m.encode(obs, goal)
    dec, _ = m.decode_features(mean, feats)
    d = dec[:, 2] * m.cfg.distance_scale
    _, _, arrived = E.goal_test(mean, log_std, d, key, p)
    x = jnp.concatenate([feats, mean], -1)
    if kind == "infobot":
        base = am.policy_action(m, mean, feats, p.max_linear, p.max_angular)
        var = jnp.exp(2 * log_std)
        bonus = 0.5 * jnp.sum(mean**2 + var - 1.0 - 2 * log_std, -1)  # KL(p || N(0, I))
    else:
        base = jnp.zeros((obs.shape[0], 2))
        bonus = jnp.sum((_mlp(ps.params["rnd"], feats) - _mlp(ps.target, feats)) ** 2, -1)
    return x, feats, base, d, arrived, bonus


def make_rollout(env, kind: str, steps: int, greedy: bool):
    """(agent, ps, p, carry) -> (carry, traj): `steps` env steps of the current policy.

    carry = (env_state, obs, goal, alive [N], steps [N], key). traj: per-step arrays [T, N, ...]
    and the bootstrap perception of the final observation.
    """

    def run(agent, ps: PPOState, p, carry):
        m = agent.acting()

        def step(c, _):
            env_state, obs, goal, alive, n_steps, key = c
            key, k_goal, k_act = jax.random.split(key, 3)
            x, feats, base, d, arrived, bonus = _perceive(m, kind, ps, obs, goal, k_goal, p)
            alive = alive & ~arrived
            mean = base + _mlp(ps.params["pi"], x)
            std = jnp.exp(ps.params["log_std"])
            a = mean if greedy else mean + std * jax.random.normal(k_act, mean.shape)
            logp = jnp.sum(-0.5 * ((a - mean) / std) ** 2 - jnp.log(std), -1)
            lim = jnp.stack(jnp.broadcast_arrays(p.max_linear, p.max_angular), -1)
            act = jnp.where(alive[:, None], jnp.clip(a, -lim, lim), 0.0)
            env_state, obs2, info = env.step(env_state, act)
            v = _mlp(ps.params["v"], x)[:, 0]
            out = {
                "x": x, "feats": feats, "base": base, "a": a, "logp": logp, "v": v, "d": d,
                "arrived": arrived, "alive": alive, "bonus": bonus,
                "collision": info["collision"].astype(bool), "pose": info["pose"],
            }  # fmt: skip
            return (env_state, obs2, goal, alive, n_steps + alive.astype(jnp.int32), key), out

        carry, traj = jax.lax.scan(step, carry, None, length=steps)
        env_state, obs, goal, alive, n_steps, key = carry
        key, k_goal = jax.random.split(key)
        x, _, _, d, arrived, bonus = _perceive(m, kind, ps, obs, goal, k_goal, p)
        last = {"v": _mlp(ps.params["v"], x)[:, 0], "d": d, "arrived": arrived, "bonus": bonus}
        return (env_state, obs, goal, alive, n_steps, key), traj, last

    return run


def make_update(pcfg: PPOConfig):
    """(ps, traj, last, key) -> (ps, metrics): GAE then PPO epochs over minibatches."""
    opt = optax.adam(pcfg.learning_rate)

    def update(ps: PPOState, traj, last, key):
        valid = traj["alive"]  # [T, N] transitions actually executed
        d_next = jnp.concatenate([traj["d"][1:], last["d"][None]])
        arr_next = jnp.concatenate([traj["arrived"][1:], last["arrived"][None]])
        bonus_next = jnp.concatenate([traj["bonus"][1:], last["bonus"][None]])
        v_next = jnp.concatenate([traj["v"][1:], last["v"][None]])
        bonus_norm = bonus_next / ps.bonus_scale
        r = (
            pcfg.progress_coef * (traj["d"] - d_next)
            + pcfg.arrive_reward * arr_next
            - pcfg.collision_penalty * traj["collision"]
            + pcfg.bonus_coef * jnp.where(arr_next, 0.0, bonus_norm)
        )
        not_done = 1.0 - arr_next.astype(jnp.float32)
        delta = r + pcfg.gamma * v_next * not_done - traj["v"]

        def gae(acc, xs):
            dl, nd, ok = xs
            acc = jnp.where(ok, dl + pcfg.gamma * pcfg.gae_lambda * nd * acc, 0.0)
            return acc, acc

        _, adv = jax.lax.scan(gae, jnp.zeros_like(delta[0]), (delta, not_done, valid), reverse=True)
        ret = adv + traj["v"]
        flat = lambda a: a.reshape((-1,) + a.shape[2:])  # noqa: E731
        data = {k: flat(traj[k]) for k in ("x", "feats", "base", "a", "logp")}
        data.update(adv=flat(adv), ret=flat(ret), w=flat(valid).astype(jnp.float32))
        wsum = jnp.maximum(data["w"].sum(), 1.0)
        mu = jnp.sum(data["adv"] * data["w"]) / wsum
        sd = jnp.sqrt(jnp.sum(((data["adv"] - mu) ** 2) * data["w"]) / wsum) + 1e-8
        data["adv"] = (data["adv"] - mu) / sd

        def loss_fn(params, b):
            mean = b["base"] + _mlp(params["pi"], b["x"])
            std = jnp.exp(params["log_std"])
            logp = jnp.sum(-0.5 * ((b["a"] - mean) / std) ** 2 - jnp.log(std), -1)
            ratio = jnp.exp(logp - b["logp"])
            clipped = jnp.clip(ratio, 1 - pcfg.clip, 1 + pcfg.clip)
            pg = -jnp.minimum(ratio * b["adv"], clipped * b["adv"])
            vf = (_mlp(params["v"], b["x"])[:, 0] - b["ret"]) ** 2
            ent = jnp.sum(params["log_std"]) + 0.5 * 2 * (1 + math.log(2 * math.pi))
            rnd = jnp.sum((_mlp(params["rnd"], b["feats"]) - _mlp(ps.target, b["feats"])) ** 2, -1)
            ws = jnp.maximum(b["w"].sum(), 1.0)
            per = pg + pcfg.vf_coef * vf + rnd
            return jnp.sum(per * b["w"]) / ws - pcfg.ent_coef * ent

        size = data["w"].shape[0]
        mb = size // pcfg.minibatches

        def epoch(carry, k):
            params, o = carry
            perm = jax.random.permutation(k, size)[: mb * pcfg.minibatches]
            batches = jax.tree.map(
                lambda a: a[perm].reshape((pcfg.minibatches, mb) + a.shape[1:]), data
            )

            def mstep(c, b):
                params, o = c
                loss, g = jax.value_and_grad(loss_fn)(params, b)
                upd, o = opt.update(g, o, params)
                return (optax.apply_updates(params, upd), o), loss

            (params, o), losses = jax.lax.scan(mstep, (params, o), batches)
            return (params, o), losses.mean()

        (params, o), losses = jax.lax.scan(
            epoch, (ps.params, ps.opt), jax.random.split(key, pcfg.epochs)
        )
        raw = jnp.sum(bonus_next * valid) / jnp.maximum(valid.sum(), 1)
        scale = jnp.where(valid.any(), pcfg.bonus_ema * ps.bonus_scale + (1 - pcfg.bonus_ema) * raw,
                          ps.bonus_scale)  # fmt: skip
        new = ps.replace(params=params, opt=o, bonus_scale=jnp.maximum(scale, 1e-6))
        return new, {"loss": losses.mean(), "reward": jnp.sum(r * valid) / wsum}

    return update


def _drive(
    env, agent, ps, p, key, starts, goals, kind, pcfg, limit_steps, train, update=None, report=None
):
    """Runs the policy (training it when `train`) until every world stops or the step limit;
    report(steps done, done [N]) after each rollout (common.step_progress)."""
    n = len(starts)
    k_reset, k_run = jax.random.split(key)
    env_state, obs, goal = ER.start_episode(env, k_reset, starts, goals)
    carry = (env_state, obs, goal, jnp.ones(n, bool), jnp.zeros(n, jnp.int32), k_run)
    roll = ER.env_jit(
        env,
        ("ppo_rollout", kind, pcfg.rollout_steps, not train),
        lambda: jax.jit(make_rollout(env, kind, pcfg.rollout_steps, greedy=not train)),
    )
    poses, moving, log = [], [], []
    for i in range(math.ceil(limit_steps / pcfg.rollout_steps)):
        carry, traj, last = roll(agent, ps, p, carry)
        if report is not None:
            report((i + 1) * pcfg.rollout_steps, ~carry[3])
        poses.append(np.moveaxis(np.asarray(traj["pose"]), 0, 1))
        moving.append(np.moveaxis(np.asarray(traj["alive"]), 0, 1))
        if train:
            k_up = jax.random.fold_in(k_run, len(log))
            ps, metrics = update(ps, traj, last, k_up)
            log.append({k: float(v) for k, v in metrics.items()})
        if not bool(jnp.any(carry[3])):
            break
    steps = np.minimum(np.asarray(carry[4]), limit_steps)
    return ps, trajectories_from(starts, poses, moving), steps, log


def run_rl(kind, env, agent, cfg, key, starts, goals, maps, *, params=None, options=None):
    options = options or {}
    pcfg = options.get("ppo", PPOConfig())
    p = cfg.params() if params is None else params
    m = agent.acting()
    k_init, k_exp, k_nav = jax.random.split(key, 3)
    h, w, _ = m.cfg.image_shape
    feat_dim = int(
        jax.eval_shape(m.obs_features, jax.ShapeDtypeStruct((1, h, w, 3), jnp.uint8)).shape[-1]
    )
    ps = init_ppo(k_init, feat_dim + m.cfg.latent_dim, feat_dim, pcfg, residual=kind == "infobot")
    update = ER.env_jit(env, ("ppo_update", pcfg), lambda: jax.jit(make_update(pcfg)))
    ps, ex_traj, ex_steps, log = _drive(
        env, agent, ps, p, k_exp, starts, goals, kind, pcfg, explore_limit_steps(cfg), True,
        update, step_progress(options, "explore", cfg),
    )  # fmt: skip
    _, nav_traj, nav_steps, _ = _drive(
        env, agent, ps, p, k_nav, starts, goals, kind, pcfg, nav_limit_steps(cfg), False,
        report=step_progress(options, "navigate", cfg),
    )  # fmt: skip
    if "log" in options:
        options["log"].extend(log)
    return score_episodes(
        cfg, kind, starts, goals, maps, ex_traj, ex_steps, nav_traj, nav_steps,
        worlds=options.get("worlds"), families=options.get("families"),
    )  # fmt: skip


def run_ppo_rnd(env, agent, cfg, key, starts, goals, maps, *, params=None, options=None):
    return run_rl("ppo_rnd", env, agent, cfg, key, starts, goals, maps, params=params,
                  options=options)  # fmt: skip


def run_infobot(env, agent, cfg, key, starts, goals, maps, *, params=None, options=None):
    return run_rl("infobot", env, agent, cfg, key, starts, goals, maps, params=params,
                  options=options)  # fmt: skip
