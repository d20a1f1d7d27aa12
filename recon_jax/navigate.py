"""RECON goal navigation with the explored graph (paper Alg. 2), and per-world results.

A jitted `nav_cycle` advances all N worlds by one horizon H:
- The goal's vertex v_g is associated once, by d bar FROM each node TO the goal image (init_nav).
- AssociateToVertex(o_t); if the vertex lies on the rest of the current path, skip ahead to it,
  otherwise replan: ShortestPath(v_t, v_g) over predicted-distance edges (graph.shortest_path).
- Then up to H control steps. The subgoal is the next node on the path (the goal image itself
  once the path is used up, or when the goal vertex is unreachable). Its latent is the encoder
  MEAN for p(z | o_t, v.o) (the paper samples; the mean is the less noisy controller), taken at
  each cycle's first step (Alg. 2 draws a latent per cycle), when a subgoal is adopted and after
  the final turn, and held fixed in between (goal_servo: every step). The robot moves on to
  the next node when d bar to the subgoal < delta1 or after H steps on it, and stops for good
  when d bar to the goal image < delta1 and the goal is feasible (as in exploration). A time
  limit ends failures.
- With ExploreConfig.final_spin, reaching the end of the plan first turns the robot in place
  once (the stop test still runs at every step): the goal photo fixes a heading too.
- With ExploreConfig.association_shortlist, AssociateToVertex(o_t) scores the K nodes nearest
  o_t by association_descriptor (recon_jax/shortlist.py; their descriptors computed once, the
  graph does not change) instead of every node; association_recent does not apply (the nodes
  added last are where exploration ended, not where the robot is). The goal's vertex is
  always chosen over every node.
`run_episodes` chains exploration and navigation and scores both against the true maps.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from recon_jax import agent_model as am
from recon_jax import explore as E
from recon_jax import explore_run as ER
from recon_jax import graph as G
from recon_jax import metrics
from recon_jax import shortlist as SL
from recon_jax.sim import robot as R


@struct.dataclass
class NavState:
    """Navigation in N worlds. path: int32 [N, P] node indices (-1 pad); path_len, pos: int32 [N]
    (pos = index in path of the vertex the robot is at; the subgoal is path[pos + 1]);
    z: [N, L] latent of the current subgoal; sub_steps: int32 [N] control steps spent on the
    current subgoal (it carries over into the next cycle while the subgoal stays the same);
    v_goal: int32 [N]; spin: int32 [N] control steps left of the final turn in place;
    spun: bool [N] the final turn was made since the robot last planned a path of 2+ nodes;
    path_cut: bool [N] the plan had more than P nodes and path holds its first P (the robot
    replans when it reaches the last of them; never a silent cut);
    done: bool [N]; steps: int32 [N]; backup, hit: the back-up manoeuvre, carried across
    cycles; node_unit: float32 [N, M, D] the nodes' shortlist descriptors, or None (every node
    is scored); other fields as in explore.ExploreState."""

    env: Any
    obs: jax.Array
    goal: jax.Array
    pose: jax.Array
    graph: G.GraphState
    path: jax.Array
    path_len: jax.Array
    pos: jax.Array
    z: jax.Array
    sub_steps: jax.Array
    v_goal: jax.Array
    spin: jax.Array
    spun: jax.Array
    path_cut: jax.Array
    done: jax.Array
    steps: jax.Array
    key: jax.Array
    backup: R.BackupState
    hit: jax.Array
    node_unit: jax.Array | None = None


def _target(s_path, path_len, pos, cut):
    """Node index of the subgoal, or -1 when the goal image itself is the subgoal. Past the
    end of a cut plan (cut [N]) the subgoal stays its last stored node until the replan."""
    nxt = jnp.where(cut, jnp.minimum(pos + 1, path_len - 1), pos + 1)
    node = jnp.take_along_axis(s_path, jnp.clip(nxt, 0, s_path.shape[1] - 1)[:, None], 1)[:, 0]
    return jnp.where(nxt < path_len, node, -1)


def _image(graph, goal, tgt):
    imgs = jnp.take_along_axis(graph.node_obs, jnp.maximum(tgt, 0)[:, None, None, None, None], 1)
    return jnp.where((tgt >= 0)[:, None, None, None], imgs[:, 0], goal)


def init_nav(cfg: E.ExploreConfig, agent, graph, env_state, obs, goal, pose, key) -> NavState:
    """AssociateToVertex(o_g) once; the first nav_cycle associates o_t and plans.

    The goal is a destination, so its vertex is the node FROM which the goal is predicted
    nearest, argmin_v d(v.o -> o_g): the quantity of the stop test (d(o_t -> o_g) < delta1, so
    the node exploration added where it recognised the goal scores < delta1) and of the graph's
    edges into a node. The reverse, d(o_g -> v.o), is the drive from the goal pose to each
    node, usually behind the robot that stopped short of the goal facing it; a goal model
    trained on pairs that run forward in time predicts that poorly (demo, world 1: it chose
    a node 8 m from the goal over the one exploration added 0.75 m from it).
    """
    m = agent.acting()
    ((_, _, d),) = E.graph_pairs(cfg, m, goal, None, graph, ("from",))
    v_goal, _ = jax.vmap(G.associate)(d, graph)
    n = obs.shape[0]
    node_unit = None
    if E.shortlisting(cfg):
        if am.is_late_fusion(m):
            raise ValueError("ExploreConfig.association_shortlist is for early fusion only")
        node_unit = SL.node_unit_features(
            m, graph.node_obs, graph.valid, cfg.association_chunk, cfg.association_max_pixels,
            cfg.association_descriptor,
        )  # fmt: skip
    zeros = jnp.zeros((n,), jnp.int32)
    return NavState(
        env=env_state,
        obs=obs,
        goal=goal,
        pose=pose,
        graph=graph,
        path=jnp.full((n, cfg.path_max_len), -1, jnp.int32),
        path_len=zeros,
        pos=zeros,
        z=jnp.zeros((n, m.cfg.latent_dim), jnp.float32),
        sub_steps=zeros,
        v_goal=v_goal,
        spin=zeros,
        spun=jnp.zeros((n,), bool),
        path_cut=jnp.zeros((n,), bool),
        backup=R.backup_init(n),
        hit=jnp.zeros((n,), bool),
        done=jnp.zeros((n,), bool),
        steps=zeros,
        key=key,
        node_unit=node_unit,
    )


def nav_cycle(env, cfg: E.ExploreConfig, agent, p: E.ExploreParams, s: NavState):
    """Associate, replan if off the path, then H control steps. Returns (state, outputs)."""
    m = agent.acting()
    g = s.graph
    key, k_run = jax.random.split(s.key)
    feats = m.obs_features(s.obs)
    nav_cfg = dataclasses.replace(cfg, association_recent=0)  # no "recent" nodes here
    ((_, _, d_nodes),) = E.graph_pairs(nav_cfg, m, s.obs, feats, g, ("to",), s.node_unit)
    v, _ = jax.vmap(G.associate)(d_nodes, g)
    idx = jnp.arange(cfg.path_max_len)[None]
    on_path = (s.path == v[:, None]) & (idx >= s.pos[:, None]) & (idx < s.path_len[:, None])
    skip_to = jnp.argmax(on_path, axis=1).astype(jnp.int32)
    # Off the path, or at the last stored node of a cut plan (or the one before it).
    replan = ~jnp.any(on_path, axis=1) | (s.path_cut & (skip_to >= s.path_len - 2))
    g_plan = jax.vmap(G.driven_only)(g) if cfg.nav_edges == "driven" else g
    new_path, new_len, _ = jax.vmap(lambda gg, a, b: G.shortest_path(gg, a, b, cfg.path_max_len))(
        g_plan, v, s.v_goal
    )
    path = jnp.where(replan[:, None], new_path, s.path)
    path_len = jnp.minimum(jnp.where(replan, new_len, s.path_len), cfg.path_max_len)
    path_cut = jnp.where(replan, new_len > cfg.path_max_len, s.path_cut)
    pos = jnp.where(replan, 0, skip_to)
    # A new path or a skip ahead gives a new subgoal: its H-step budget starts now. (Resetting
    # only on a switch, the count from the previous cycle, H, fired the timeout at the first
    # step of the next cycle and skipped the subgoal just planned.)
    sub_steps0 = jnp.where(replan | (pos != s.pos), 0, s.sub_steps)
    # A plan with somewhere to go first re-arms the final turn (final_spin).
    spun0 = s.spun & ~(replan & (path_len > 1))
    spin_len, turn = E.turn_in_place(cfg, p, s.goal.shape[0])

    def step(carry, k):
        env_state, obs, alive, pos, z, sub_steps, fresh, steps, bs, hit, spin, spun = carry
        feats = m.obs_features(obs)
        tgt = _target(path, path_len, pos, path_cut)
        nxt = _target(path, path_len, pos + 1, path_cut)
        # One encoder call: o_t -> goal, current subgoal, next subgoal (adopted on a switch).
        (gm, gls, d_goal), (m_cur, _, d_sub), (m_nxt, _, _) = am.encode_distance_many(
            m,
            [(obs, s.goal, feats), (obs, _image(g, s.goal, tgt), feats),
             (obs, _image(g, s.goal, nxt), feats)],
        )  # fmt: skip
        _, _, arrived = E.goal_test(gm, gls, d_goal, k, p)
        alive = alive & ~arrived
        switch = (tgt >= 0) & ((d_sub < p.delta1) | (sub_steps >= cfg.horizon))
        pos = pos + switch.astype(jnp.int32)
        pos = jnp.where(path_cut, jnp.minimum(pos, path_len - 1), pos)  # waits for the replan
        mean2 = jnp.where(switch[:, None], m_nxt, m_cur)
        # goal_servo: the subgoal's latent from this step's frame (explore.ExploreConfig)
        sub_steps = jnp.where(switch, 0, sub_steps)
        if cfg.final_spin:
            begin = alive & ~spun & (_target(path, path_len, pos, path_cut) < 0)
            spin = jnp.where(begin, spin_len, spin)
            spun = spun | begin
            spinning = spin > 0
            spin = jnp.maximum(spin - 1, 0)
            # The subgoal's latent is taken afresh at the last turning step: after a full turn
            # the robot faces as before, but the turn's own frames are not what it was held for.
            fresh = fresh | (spinning & (spin == 0))
        z = mean2 if cfg.goal_servo else jnp.where((fresh | switch)[:, None], mean2, z)
        action = am.policy_action(m, z, feats, p.max_linear, p.max_angular)
        if cfg.final_spin:  # turn in place: (0, max_angular)
            action = jnp.where(spinning[:, None], turn, action)
        action, bs = E.backup_override(cfg, bs, hit, action, k)
        action = jnp.where(alive[:, None], action, 0.0)
        env_state, obs, info = env.step(env_state, action)
        hit = info["collision"].astype(bool) | info.get("stuck", False)
        carry = (
            env_state,
            obs,
            alive,
            pos,
            z,
            sub_steps + 1,
            jnp.zeros_like(fresh),
            steps + alive.astype(jnp.int32),
            bs,
            hit,
            spin,
            spun,
        )
        return carry, (info["pose"].astype(jnp.float32), alive)

    n = s.obs.shape[0]
    init = (s.env, s.obs, ~s.done, pos, s.z, sub_steps0, jnp.ones((n,), bool), s.steps,
            s.backup, s.hit, s.spin, spun0)  # fmt: skip
    final, (poses, moving) = jax.lax.scan(step, init, jax.random.split(k_run, cfg.horizon))
    env_state, obs, alive, pos, z, sub_steps, _, steps, backup, hit, spin, spun = final
    poses, moving = jnp.moveaxis(poses, 0, 1), jnp.moveaxis(moving, 0, 1)
    drove = jnp.any(moving, axis=1)
    new = s.replace(
        env=env_state,
        obs=obs,
        pose=jnp.where(drove[:, None], poses[:, -1], s.pose),
        path=path,
        path_len=path_len,
        path_cut=path_cut,
        pos=pos,
        z=z,
        sub_steps=sub_steps,
        spin=spin,
        spun=spun,
        done=~alive,
        steps=steps,
        key=key,
        backup=backup,
        hit=hit,
    )
    return new, {"poses": poses, "moving": moving, "replanned": replan, "vertex": v}


@dataclasses.dataclass
class NavRun:
    state: NavState
    trajectories: list  # [T_i + 1, 3]
    steps: np.ndarray
    stopped: np.ndarray
    replans: np.ndarray  # [N] number of replans


def run_navigation(
    env,
    agent,
    graph,
    cfg: E.ExploreConfig,
    key,
    start_poses,
    goal_poses,
    params: E.ExploreParams | None = None,
    log=None,
    fields=None,
) -> NavRun:
    """Alg. 2 from start_poses [N, 3] to the goal images of goal_poses with graphs [N, ...].

    log(cycle, state, outputs), if given, is called after every cycle (progress displays).
    fields: changed worlds to drive in (ER.start_episode; the goal photos stay the originals).
    """
    p = cfg.params() if params is None else params
    k_reset, k_run = jax.random.split(key)
    start = jnp.asarray(start_poses, jnp.float32)
    env_state, obs, goal = ER.start_episode(env, k_reset, start, goal_poses, fields)
    ER.check_resolution(obs, agent)
    init_fn = ER.env_jit(
        env,
        ("init_nav", cfg),
        lambda: jax.jit(lambda a, gr, es, o, gl, ps, k: init_nav(cfg, a, gr, es, o, gl, ps, k)),
    )
    s = init_fn(agent, graph, env_state, obs, goal, start, k_run)
    step_fn = ER.env_jit(
        env, ("nav_cycle", cfg), lambda: jax.jit(lambda a, p, s: nav_cycle(env, cfg, a, p, s))
    )
    pieces = [[np.asarray(start[i])[None]] for i in range(obs.shape[0])]
    replans = np.zeros(obs.shape[0], int)
    was_done = np.zeros(obs.shape[0], bool)
    for c in range(1, cfg.nav_max_cycles + 1):
        s, out = step_fn(agent, p, s)
        poses, moving = np.asarray(out["poses"]), np.asarray(out["moving"])
        replans += np.asarray(out["replanned"]) & np.asarray(moving.any(axis=1))
        done = np.asarray(s.done)
        ER.record_poses(pieces, poses, moving, done & ~was_done)
        was_done = done
        if log is not None:
            log(c, s, out)
        if bool(jnp.all(s.done)):
            break
    return NavRun(
        s, [np.concatenate(pc) for pc in pieces], np.asarray(s.steps), np.asarray(s.done), replans
    )


def world_t_star(cfg: E.ExploreConfig, occ_map, start_pose, goal_pose, return_border=False):
    """T* (s) of one world on its true map (occ bool [G_y, G_x], origin, resolution); with
    return_border also whether its path touches the map's edge (planner.plan_time)."""
    occ, origin, res = occ_map
    return metrics.t_star(
        np.asarray(occ),
        origin,
        res,
        np.asarray(start_pose, np.float64),
        np.asarray(goal_pose, np.float64)[:2],
        v_max=cfg.max_linear,
        w_max=cfg.max_angular,
        return_border=return_border,
    )


def navigation_result(cfg: E.ExploreConfig, nav: NavRun, i, start_pose, goal_pose, t_star):
    """Ground-truth scores of world i's navigation run: success, navigation_time_s, sct."""
    m = metrics.episode_metrics(
        positions=nav.trajectories[i],
        goal_xy=np.asarray(goal_pose)[:2],
        steps=nav.steps[i],
        dt=cfg.dt,
        time_limit_steps=cfg.nav_max_cycles * cfg.horizon,
        t_star_s=t_star,
        stopped=bool(nav.stopped[i]),
    )
    return {"success": bool(m["success"]), "navigation_time_s": m["time_s"],
            "nav_goal_time_s": m["goal_time_s"], "sct": m["sct"]}  # fmt: skip


def episode_result(
    cfg: E.ExploreConfig,
    ex: ER.ExploreRun,
    nav: NavRun,
    i: int,
    start_pose,
    goal_pose,
    occ_map,
    *,
    t_star=None,
    world=None,
    family="",
    coverage_radius=1.0,
) -> dict:
    """World i's scores from an exploration run and the navigation run that followed it.

    t_star: precomputed T* (s), else computed on occ_map. Success and SCT are from ground
    truth. Includes host arrays: trajectory, nav_trajectory [T, 3] and graph (one world).
    """
    occ, origin, res = occ_map
    start_pose, goal_pose = np.asarray(start_pose), np.asarray(goal_pose)
    t_star = world_t_star(cfg, occ_map, start_pose, goal_pose) if t_star is None else t_star
    me = metrics.episode_metrics(
        positions=ex.trajectories[i],
        goal_xy=goal_pose[:2],
        steps=ex.steps[i],
        dt=cfg.dt,
        time_limit_steps=cfg.max_cycles * cfg.horizon,
        t_star_s=t_star,
        stopped=bool(ex.stopped[i]),
    )
    g_i = jax.tree.map(lambda x: np.asarray(x[i]), ex.state.graph)
    return {
        "world": int(i if world is None else world),
        "family": family,
        "goal_distance_m": float(np.hypot(*(goal_pose[:2] - start_pose[:2]))),
        "t_star_s": float(t_star),
        **navigation_result(cfg, nav, i, start_pose, goal_pose, t_star),
        "explore_success": bool(me["success"]),
        "exploration_time_s": me["time_s"],
        "explore_goal_time_s": me["goal_time_s"],
        "explore_sct": me["sct"],
        "believed_at_goal": bool(ex.stopped[i]),
        **metrics.closest_approach(ex.trajectories[i], goal_pose[:2], cfg.dt),
        "graph_nodes": int(g_i.num_nodes),
        "overflow": bool(g_i.overflow),
        "area_covered_m2": metrics.area_covered(
            ex.trajectories[i], np.shape(occ), origin, res, coverage_radius
        ),
        "trajectory": ex.trajectories[i],
        "nav_trajectory": nav.trajectories[i],
        "graph": g_i,
    }


def run_episodes(
    env,
    agent,
    cfg: E.ExploreConfig,
    key,
    start_poses,
    goal_poses,
    maps,
    worlds=None,
    families=None,
    coverage_radius=1.0,
    t_stars=None,
    log=None,
    should_stop=None,
):
    """Explore (Alg. 1) then navigate back to the goal from the start (Alg. 2) in N worlds.

    should_stop: ER.run_exploration's; an interrupted exploration runs no navigation, and its
    results say so ("interrupted": True, the navigation scores None, nav_trajectory the start).

    maps: per world (occupancy bool [G_y, G_x], origin (x, y), resolution) of the TRUE map
    (planner.py convention), for T* and coverage; t_stars: optional precomputed T* per world.
    log(phase, cycle, state, outputs) with phase "explore" | "navigate". Returns (results:
    list of dicts, explore run, nav run). Times are simulated seconds; success is judged from
    ground truth.
    """
    k_exp, k_nav = jax.random.split(key)
    start_poses = np.asarray(start_poses, np.float32)
    goal_poses = np.asarray(goal_poses, np.float32)
    phase_log = (lambda ph: None) if log is None else (lambda ph: lambda *a: log(ph, *a))
    ex = ER.run_exploration(
        env, agent, cfg, k_exp, start_poses, goal_poses, log=phase_log("explore"),
        should_stop=should_stop,
    )  # fmt: skip
    if ex.interrupted:  # what was explored is kept; navigation is not run
        n = len(start_poses)
        nav = NavRun(None, [p[None] for p in start_poses], np.zeros(n, np.int32),
                     np.zeros(n, bool), np.zeros(n, np.int32))  # fmt: skip
    else:
        nav = run_navigation(
            env, ex.agent, ex.state.graph, cfg, k_nav, start_poses, goal_poses,
            log=phase_log("navigate"),
        )  # fmt: skip
    results = [
        episode_result(
            cfg,
            ex,
            nav,
            i,
            start_poses[i],
            goal_poses[i],
            maps[i],
            t_star=None if t_stars is None else t_stars[i],
            world=None if worlds is None else worlds[i],
            family="" if families is None else families[i],
            coverage_radius=coverage_radius,
        )  # fmt: skip
        for i in range(len(start_poses))
    ]
    if ex.interrupted:
        unrun = dict.fromkeys(("success", "navigation_time_s", "nav_goal_time_s", "sct"))
        results = [{**r, **unrun, "interrupted": True} for r in results]
    return results, ex, nav
