"""RECON exploration (paper Alg. 1) over N worlds in parallel.

One jitted `cycle` advances every world by one iteration of Alg. 1's while loop:
  LeastExploredNeighbor -> encode the goal -> feasibility test -> choose the subgoal latent
  (goal / prior sample at the frontier / go to the frontier) -> SubgoalNavigate for H steps with a
  FIXED latent (lax.scan over time of the batched env step) -> AssociateToVertex of the endpoint,
  count += 1 -> ExpandGraph -> store the segment for fine-tuning.
The Python driver `explore_run.run_exploration` repeats cycles, checks termination, fine-tunes.

Choices where the paper is vague (all documented in ExploreConfig):
- The graph starts with the start observation as node 0 (the paper starts empty; then the first
  LeastExploredNeighbor has no vertex to return).
- Feasibility: prior tail probability of the sampled goal latent > eps (am.prior_tail_prob).
- Termination: the agent believes it is at the goal when d bar to the goal < delta1 and the goal
  is feasible. The paper checks once per cycle; with `stop_every_step` we also check at every
  control step so a world stops on arrival instead of driving on for the rest of the horizon.
- Edges: predicted distances below `edge_threshold` (graph.edge_weights), plus a temporal edge
  from the cycle's start vertex to the new node weighted by the steps actually driven.
- Segments are cut at the first collision (like the offline data) and at the stop.
- o_t's distances to the nodes are those of the last cycle's o_H, carried in the state
  (reuse_association): the paper's algorithm, one encoder pass over the map fewer per cycle.
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from recon_jax import agent_model as am
from recon_jax import graph as G
from recon_jax import shortlist as SL
from recon_jax.explore_config import ExploreConfig, ExploreParams
from recon_jax.sim import robot as R


@struct.dataclass
class SegmentBuffer:
    """Fixed-capacity ring buffer of subgoal-navigation segments, per world.

    frames: uint8 [N, S, H + 1, h, w, 3]  o_0 .. o_H of each segment.
    actions: float32 [N, S, H, 2]          executed (v, w).
    length: int32 [N, S]                  valid steps (0 = empty); the label endpoint is
                                          frames[length] (cut at collision / stop).
    cursor: int32 [N]                     next slot to write; total: int32 [N] segments written.
    """

    frames: jax.Array
    actions: jax.Array
    length: jax.Array
    cursor: jax.Array
    total: jax.Array


@struct.dataclass
class ExploreState:
    """State of exploration in N worlds.

    env: the env's state; obs, goal: uint8 [N, h, w, 3]; pose: float32 [N, 3] ground truth
    (metrics only); graph: GraphState [N, ...]; buffer: SegmentBuffer; done: bool [N] (the agent
    believes it reached the goal); steps: int32 [N] control steps driven before stopping;
    streak: int32 [N] control steps in a row, up to the last one driven, at which the stop
    test passed (ExploreParams.stop_confirm_steps); look: int32 [N] the look-around
    (ExploreParams.look_trigger_steps): > 0 steps left of a turn in place, < 0 steps left of
    its cool-down, 0 ready; key: PRNG key; node_feats:
    am.NodeFeatures of the graph's nodes for a late-fusion model (with_node_features), or None:
    association then runs the MobileNets on every pair; d_to_nodes: float32 [N, M] d bar from
    obs to each slot (+inf or stale where not valid), trusted where d_fresh: bool [N] is True
    in every world (ExploreConfig.reuse_association; init_state and mark_stale clear it);
    backup: sim.robot.BackupState of the back-up manoeuvre and hit: bool [N] (a collision or
    stuck at the last step driven), carried so that a manoeuvre begun near a cycle's end runs
    on into the next cycle (None: each cycle starts without one); node_unit: float32 [N, M, D]
    the nodes' unit descriptors (ExploreConfig.association_descriptor: pixel thumbnails or
    decoder features), from which association picks its shortlist
    (ExploreConfig.association_shortlist; node_cache), or None: every node.
    """

    env: Any
    obs: jax.Array
    goal: jax.Array
    pose: jax.Array
    graph: G.GraphState
    buffer: SegmentBuffer
    done: jax.Array
    steps: jax.Array
    streak: jax.Array
    look: jax.Array
    key: jax.Array
    node_feats: am.NodeFeatures | None = None
    d_to_nodes: jax.Array | None = None
    d_fresh: jax.Array | None = None
    backup: R.BackupState | None = None
    hit: jax.Array | None = None
    node_unit: jax.Array | None = None


def shortlisting(cfg: ExploreConfig) -> bool:
    """Whether association scores a shortlist of nodes (fewer than the graph's slots)."""
    return 0 < cfg.association_shortlist < cfg.capacity


def mark_stale(s: ExploreState) -> ExploreState:
    """s whose carried association (d_to_nodes) the next cycle recomputes: call after anything
    outside the cycle changes the model's weights, the graph or obs (fine-tuning does)."""
    return s.replace(d_fresh=jnp.zeros_like(s.d_fresh))


def node_cache(cfg: ExploreConfig, agent: am.AgentModel, node_obs, valid):
    """(node_feats, node_unit) of graph nodes node_obs [N, M, ...] (valid [N, M]) for
    ExploreState: am.NodeFeatures by agent's current weights for a late-fusion model
    (am.is_late_fusion), the shortlist's unit descriptors when association shortlists
    (shortlisting), None for the other. Only these arrays: a jitted caller copies no state."""
    m = agent.acting()
    if shortlisting(cfg):
        if am.is_late_fusion(m):
            raise ValueError("ExploreConfig.association_shortlist is for early fusion only")
        nu = SL.node_unit_features(
            m, node_obs, valid, cfg.association_chunk, cfg.association_max_pixels,
            cfg.association_descriptor,
        )  # fmt: skip
        return None, nu
    if not am.is_late_fusion(m):
        return None, None
    m = am.with_compute_dtype(m, cfg.association_dtype)
    nf = am.node_features(m, node_obs, valid, cfg.association_chunk, cfg.association_max_pixels)
    return nf, None


def cache_follows_weights(cfg: ExploreConfig, agent: am.AgentModel) -> bool:
    """Whether node_cache changes when the weights do (after a fine-tuning round): late-fusion
    node features and decoder descriptors do; pixel thumbnails and no cache do not."""
    if am.is_late_fusion(agent.acting()):
        return True
    return shortlisting(cfg) and cfg.association_descriptor == "decoder"


@functools.lru_cache(maxsize=8)
def _jitted_node_cache(cfg: ExploreConfig):
    """node_cache jitted once per (hashable, frozen) config: a fresh jax.jit per call of
    with_node_features would compile it again each time."""
    return jax.jit(functools.partial(node_cache, cfg))


def with_node_features(cfg: ExploreConfig, agent: am.AgentModel, s: ExploreState) -> ExploreState:
    """s with node_feats / node_unit of node_cache for its graph (unchanged where both are
    None). Call after init_state and after each fine-tuning round (features are only valid
    for the weights that made them). Jitted: run op by op, the pixel thumbnails of every slot
    first made a float32 copy of all node images (15 GB at 1,024 worlds x 64 slots of 160x120:
    BENCHMARKS.md run 23's shortlisted rows peaked 16 GiB above the others)."""
    nf, nu = _jitted_node_cache(cfg)(agent, s.graph.node_obs, s.graph.valid)
    if nf is None and nu is None:
        return s
    return s.replace(node_feats=nf) if nf is not None else s.replace(node_unit=nu)


def node_scorer(cfg: ExploreConfig, m, s: ExploreState):
    """score(o, feats, directions, f_enc=None): node_pairs of frames o [N, ...] (feats: their
    decoder features) against s's graph nodes, as association and ExpandGraph use them. With
    s.node_feats (late fusion) only the dense heads run, on o's frame features f_enc (computed
    when None); otherwise graph_pairs runs the MobileNets on every used pair."""
    if s.node_feats is None:
        nu = s.node_unit if shortlisting(cfg) else None
        return lambda o, feats, dirs, f_enc=None: graph_pairs(cfg, m, o, feats, s.graph, dirs, nu)
    m = am.with_compute_dtype(m, cfg.association_dtype)

    def score(o, feats, dirs, f_enc=None):
        f_enc = m.frame_features(o) if f_enc is None else f_enc
        return am.node_pairs_cached(m, f_enc, feats, s.node_feats, dirs)

    return score


def init_state(cfg: ExploreConfig, env_state, obs, goal, pose, key) -> ExploreState:
    """Graph with the start observation as node 0, empty buffer."""
    n, h, w, _ = obs.shape
    g = jax.vmap(lambda _: G.init_graph(cfg.capacity, (h, w, 3)))(jnp.arange(n))
    # float32, not weak-typed: d_to_nodes is carried, and the cycle returns it as float32;
    # a weak type here made the second cycle miss the jit cache and compile again
    far = jnp.full((n, cfg.capacity), jnp.inf, jnp.float32)
    g, _ = jax.vmap(G.add_node, in_axes=(0, 0, 0, 0, 0, None))(g, obs, pose, far, far, 0.0)
    hz, s = cfg.horizon, cfg.buffer_segments
    buf = SegmentBuffer(
        frames=jnp.zeros((n, s, hz + 1, h, w, 3), jnp.uint8),
        actions=jnp.zeros((n, s, hz, 2), jnp.float32),
        length=jnp.zeros((n, s), jnp.int32),
        cursor=jnp.zeros((n,), jnp.int32),
        total=jnp.zeros((n,), jnp.int32),
    )
    zeros = jnp.zeros((n,), jnp.int32)
    done = jnp.zeros(n, bool)
    return ExploreState(
        env_state, obs, goal, pose, g, buf, done, zeros, zeros, zeros, key,
        d_to_nodes=far, d_fresh=jnp.zeros(n, bool), backup=R.backup_init(n), hit=done,
    )  # fmt: skip


def graph_pairs(cfg: ExploreConfig, m, obs, feats, graph: G.GraphState, directions, node_unit=None):
    """am.node_pairs_chunked between obs [N, ...] and every used slot of graph [N, ...], in the
    configured chunks (association_chunk, capped by association_max_pixels), computed in
    association_dtype. With node_unit (the nodes' unit descriptors, [N, M, D]) only the shortlist
    of association_shortlist slots nearest obs's descriptor (from obs, or its decoder
    features feats) is scored
    (recon_jax/shortlist.py); the other slots read d bar = +inf."""
    m = am.with_compute_dtype(m, cfg.association_dtype)  # m itself if already in that dtype
    run = lambda node_obs, valid: am.node_pairs_chunked(
        m, obs, feats, node_obs, valid, cfg.association_chunk, directions,
        cfg.association_max_pixels,
    )  # fmt: skip
    if node_unit is None:
        return run(graph.node_obs, graph.valid)
    desc = SL.descriptor(cfg.association_descriptor, obs, feats)
    idx, ok = SL.pick(
        node_unit, graph.valid, desc, cfg.association_shortlist, cfg.association_recent
    )
    return SL.pairs_on(run, graph.node_obs, idx, ok)


def goal_test(mean, log_std, d_goal, key, p: ExploreParams):
    """From p(z | o_t, o_g) and d bar: (sampled goal latent [N, L], feasible [N], arrived [N]).

    Feasible: prior tail probability of the SAMPLED latent > eps (the paper tests z ~ p), and
    d bar < feasible_max_steps (inf by default: the paper's test alone).
    Arrived (the agent believes it is at the goal): feasible and d bar < delta1.
    """
    z = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape)
    feasible = am.prior_tail_prob((z - p.prior_mean) / p.prior_std) > p.eps
    feasible = feasible & (d_goal < p.feasible_max_steps)
    return z, feasible, feasible & (d_goal < p.delta1)


def goal_check(m, obs, goal, feats, key, p: ExploreParams):
    """(d bar to goal [N], sampled goal latent [N, L], feasible [N], believed at goal [N])."""
    mean, log_std, d_goal = am.encode_distance(m, obs, goal, feats)
    return (d_goal, *goal_test(mean, log_std, d_goal, key, p))


def backup_override(cfg: ExploreConfig, bs, hit, action, key):
    """(action [N, 2], BackupState): the back-up manoeuvre's command where one runs or where
    hit [N] (collision / stuck at the previous step) starts one; the policy's action elsewhere.
    Identity when cfg.backup is False. A world's turn direction comes from its own key."""
    if not cfg.backup:
        return action, bs
    keys = jax.random.split(jax.random.fold_in(key, 0x0BAC), action.shape[0])
    bs = R.backup_trigger(bs, hit, keys)
    a_bk, backing, bs = R.backup_action(bs)
    return jnp.where(backing[:, None], a_bk, action), bs


def confirmed(passed, streak, p: ExploreParams):
    """(arrived [N], streak [N]): the stop test's run of passes extended by this step's verdict
    passed [N] (reset by a fail); arrived once the run reaches p.stop_confirm_steps."""
    streak = jnp.where(passed, streak + 1, 0).astype(jnp.int32)
    return streak >= p.stop_confirm_steps, streak


def turn_in_place(cfg: ExploreConfig, p: ExploreParams, n: int):
    """(control steps of one full turn at max_angular, int32 [] or [N]; the turn's action
    (0, max_angular) [N, 2]): the look-around here and navigation's final_spin."""
    steps = jnp.ceil(2 * jnp.pi / (p.max_angular * cfg.dt)).astype(jnp.int32)
    action = jnp.stack([jnp.zeros((n,)), jnp.broadcast_to(p.max_angular, (n,))], axis=-1)
    return steps, action


def subgoal_navigate(
    env, m, cfg, p, env_state, obs, goal, z, active, key, ext=None, servo=None, streak=None,
    look=None, first_tested=False, backup=None, hit=None,
):  # fmt: skip
    """SubgoalNavigate for H steps with a fixed latent z [N, L] in all worlds (lax.scan).

    servo [N] (with cfg.goal_servo): worlds whose subgoal is the goal image itself re-encode
    their latent as the mean of p(z | o_t, o_g) at every step.

    active [N]: worlds still exploring; they stop (zero action) when they believe they are at
    the goal (cfg.stop_every_step: the stop test passed at p.stop_confirm_steps steps in a row,
    counting on from streak [N], default zeros). ext: optional (actions [N, H, 2], use [N]):
    worlds with use execute these open-loop actions instead of the policy (random action
    sequences). look [N] (ExploreState.look, default zeros): the look-around's counter; with
    cfg.stop_every_step, a world whose goal seems nearer than p.look_trigger_steps turns in place.
    first_tested: the caller already ran the stop test on o_0 (and streak counts it), so step 0
    does not test that frame again: a second draw of the feasibility test would give the same
    frame a second chance to stop. backup, hit: the back-up manoeuvre's state at step 0
    (default: none running). Also returns them after the last step.
    Returns (env_state, obs, alive [N], seg_len [N], frames
    [N, H + 1, ...] (o_0 .. o_H), actions [N, H, 2], poses [N, H, 3], moving [N, H], streak [N]
    (through o_{H-1}), look [N]).
    """
    servoing = cfg.goal_servo and servo is not None
    n = obs.shape[0]
    turn_len, turn = turn_in_place(cfg, p, n)

    def step(carry, xs):
        t, k, ext_t = xs
        env_state, obs, alive, seg_ok, seg_len, bs, hit, run, look = carry
        feats = m.obs_features(obs)
        z_t = z
        if cfg.stop_every_step or servoing:
            g_mean, g_log_std, d_goal = am.encode_distance(m, obs, goal, feats)
            if cfg.stop_every_step:
                _, _, passed = goal_test(g_mean, g_log_std, d_goal, k, p)
                arrived, run_now = confirmed(passed, run, p)
                caller_tested = first_tested & (t == 0)  # o_0's verdict and streak: the caller's
                arrived = arrived & ~caller_tested
                run = jnp.where(caller_tested, run, run_now)
                alive = alive & ~arrived
            if servoing:
                z_t = jnp.where(servo[:, None], g_mean, z)
        action = am.policy_action(m, z_t, feats, p.max_linear, p.max_angular)
        if ext is not None:
            action = jnp.where(ext[1][:, None], ext_t, action)
        if cfg.stop_every_step:  # the look-around: its turn needs the per-step stop test
            # look_trigger_steps 0 is off: d_goal is a linear head's output and can be < 0
            trigger = (p.look_trigger_steps > 0) & (d_goal < p.look_trigger_steps)
            look = jnp.where(alive & (look == 0) & trigger, turn_len, look)
            action = jnp.where((look > 0)[:, None], turn, action)
            # turning: count down, then the cool-down (negative) counts up to 0 (ready).
            after = jnp.where(look == 1, -cfg.look_cooldown, look - 1)
            look = jnp.where(alive, jnp.where(look > 0, after, jnp.minimum(look + 1, 0)), look)
        action, bs = backup_override(cfg, bs, hit, action, k)
        action = jnp.where(alive[:, None], action, 0.0)
        env_state, new_obs, info = env.step(env_state, action)
        # Cut at the first collision (or stuck) like the offline data, and at the stop.
        bad = info["collision"].astype(bool) | info.get("stuck", False)
        seg_ok = seg_ok & alive & ~bad
        seg_len = seg_len + seg_ok.astype(jnp.int32)
        out = (obs, action, info["pose"].astype(jnp.float32), alive)
        return (env_state, new_obs, alive, seg_ok, seg_len, bs, bad, run, look), out

    z_n = jnp.zeros((n,), bool)
    zeros = jnp.zeros((n,), jnp.int32)
    streak = zeros if streak is None else streak
    look = zeros if look is None else look
    backup = R.backup_init(n) if backup is None else backup
    hit = z_n if hit is None else hit
    init = (env_state, obs, active, active, zeros, backup, hit, streak, look)
    keys = jax.random.split(key, cfg.horizon)
    ext_seq = None if ext is None else jnp.moveaxis(ext[0], 1, 0)  # [H, N, 2]
    steps = jnp.arange(cfg.horizon)
    final, (frames, actions, poses, moving) = jax.lax.scan(step, init, (steps, keys, ext_seq))
    env_state, obs_h, alive, _, seg_len, backup, hit, streak, look = final
    tm = lambda x: jnp.moveaxis(x, 0, 1)  # [H, N, ...] -> [N, H, ...]
    frames = jnp.concatenate([tm(frames), obs_h[:, None]], axis=1)
    out = (env_state, obs_h, alive, seg_len, frames, tm(actions), tm(poses), tm(moving), streak)
    return *out, look, backup, hit


def cycle(env, cfg: ExploreConfig, agent: am.AgentModel, p: ExploreParams, s: ExploreState):
    """One iteration of Alg. 1 in every world. Returns (state, per-cycle outputs)."""
    m = agent.acting()
    key, k_goal, k_prior, k_front, k_nav = jax.random.split(s.key, 5)
    feats = m.obs_features(s.obs)
    n = s.obs.shape[0]
    # o_t -> every used node slot (association, the frontier's latent) and o_t -> o_g.
    nodes = node_scorer(cfg, m, s)
    m_assoc = am.with_compute_dtype(m, cfg.association_dtype)
    reuse = cfg.reuse_association and s.node_feats is None
    if reuse:  # last cycle's o_H -> nodes (ExploreConfig.reuse_association), unless stale
        d_nodes = jax.lax.cond(
            jnp.all(s.d_fresh), lambda: s.d_to_nodes, lambda: nodes(s.obs, feats, ("to",))[0][2]
        )
    else:
        ((n_mean, n_log_std, d_nodes),) = nodes(s.obs, feats, ("to",))
    g_mean, g_log_std, d_goal = am.encode_distance(m, s.obs, s.goal, feats)
    # LeastExploredNeighbor(G, o_t; delta2) and its distance d bar_t^n.
    v, _ = jax.vmap(G.associate)(d_nodes, s.graph)
    delta2 = jnp.broadcast_to(p.delta2, (n,))  # scalar or per-world [N]
    if cfg.frontier == "random_neighbor":
        k_nb = jax.random.split(jax.random.fold_in(k_front, 1), n)
        nb = jax.vmap(_random_neighbor)(s.graph, v, delta2, k_nb)
    else:
        nb = jax.vmap(
            functools.partial(G.least_explored_neighbor, include_self=cfg.frontier_includes_current)
        )(s.graph, v, delta2)
    take = lambda x: jnp.take_along_axis(x, nb[:, None, None], axis=1)[:, 0]
    d_nb = jnp.take_along_axis(d_nodes, nb[:, None], axis=1)[:, 0]
    short = shortlisting(cfg) and s.node_feats is None
    if reuse or short:  # the frontier's latent: one pair, o_t -> the chosen neighbour's image
        nb_obs = jnp.take_along_axis(s.graph.node_obs, nb[:, None, None, None, None], axis=1)[:, 0]
        nb_mean, nb_log_std, d_pair = am.encode_distance(m_assoc, s.obs, nb_obs, feats)
        if short:  # the neighbour need not be in o_t's shortlist: its own distance
            d_nb = d_pair
    else:
        nb_mean, nb_log_std = take(n_mean), take(n_log_std)
    # Encode the relative goal; the while-loop test "not reached goal". Step 0 of
    # SubgoalNavigate does not test this frame again (first_tested): it starts from this
    # test's streak, so the frame is tested and counted once.
    z_goal, feasible, passed = goal_test(g_mean, g_log_std, d_goal, k_goal, p)
    arrived, streak_now = confirmed(passed, s.streak, p)
    active = ~s.done & ~arrived
    # Choose the subgoal latent.
    z_prior = jax.random.normal(k_prior, z_goal.shape)
    z_front = nb_mean + jnp.exp(nb_log_std) * jax.random.normal(k_front, nb_mean.shape)
    z_prior = p.prior_mean + p.prior_std * z_prior
    at_frontier = (d_nb < p.delta1) | (not cfg.use_graph)
    mode = jnp.where(feasible, 0, jnp.where(at_frontier, 1, 2)).astype(jnp.int32)
    z_w = jnp.where((mode == 0)[:, None], z_goal, jnp.where((mode == 1)[:, None], z_prior, z_front))
    ext = None
    if cfg.subgoal_strategy == "random_actions":
        ext = (_random_actions(jax.random.fold_in(k_prior, 1), n, cfg.horizon, p), mode == 1)
    # SubgoalNavigate.
    env_state, obs_h, alive, seg_len, frames, actions, poses, moving, streak, look, bs, hit = (
        subgoal_navigate(env, m, cfg, p, s.env, s.obs, s.goal, z_w, active, k_nav, ext,
                         servo=mode == 0, streak=streak_now, look=s.look, first_tested=True,
                         backup=s.backup, hit=s.hit)
    )  # fmt: skip
    if not cfg.stop_every_step:  # the cycle's own test is the only one
        streak = streak_now
    steps_taken = jnp.sum(moving, axis=1).astype(jnp.int32)
    pose_h = jnp.where((steps_taken > 0)[:, None], poses[:, -1], s.pose)
    # AssociateToVertex(o_H), count += 1; ExpandGraph(o_H) in worlds that drove this cycle.
    # One pass over the used slots for both directions: o_H -> node j, node j -> o_H.
    feats_h = m.obs_features(obs_h)
    cached = s.node_feats is not None  # late fusion: o_H's frame features, once for both uses
    enc_h = m_assoc.frame_features(obs_h) if cached else None
    (_, _, d_h_nodes), (_, _, d_nodes_h) = nodes(obs_h, feats_h, ("to", "from"), enc_h)
    v_h, _ = jax.vmap(G.associate)(d_h_nodes, s.graph)
    g = jax.vmap(G.increment_count)(s.graph, v_h)
    g, new = jax.vmap(G.add_node)(
        g, obs_h, pose_h, d_h_nodes, d_nodes_h, jnp.broadcast_to(p.edge_threshold, (n,))
    )
    if cfg.temporal_edges:
        cur = jax.vmap(lambda gg, a, b: gg.dist[jnp.maximum(a, 0), jnp.maximum(b, 0)])(g, v, new)
        w = jnp.minimum(cur, steps_taken.astype(jnp.float32))
        g = jax.vmap(lambda gg, a, b, ww: G.set_edge(gg, a, b, ww, driven=True))(g, v, new, w)
    moved = steps_taken > 0
    # Reactive: the graph stays the start node; its drives are still stored for fine-tuning.
    drove = moved if cfg.use_graph else jnp.zeros_like(moved)
    g = jax.tree.map(lambda a, b: jnp.where(_bcast(drove, a), a, b), g, s.graph)
    node_feats, node_unit = s.node_feats, s.node_unit
    if cached:  # the new node's features, where it was added
        node_feats = am.set_node_features(node_feats, new, enc_h, feats_h, drove)
    if node_unit is not None:
        desc_h = SL.descriptor(cfg.association_descriptor, obs_h, feats_h)
        node_unit = SL.set_slot(node_unit, new, desc_h, drove)
    buffer = _store(s.buffer, frames, actions, seg_len, moved & (seg_len > 0))
    # The next cycle's o_t -> nodes: this pass, and for the slot just filled with o_H, (o_H, o_H).
    d_next, fresh = s.d_to_nodes, s.d_fresh
    if reuse:
        _, _, d_self = am.encode_distance(m_assoc, obs_h, obs_h, feats_h)
        filled = drove & (new >= 0)
        slot = jnp.arange(cfg.capacity)[None, :] == new[:, None]
        d_next = jnp.where(filled[:, None] & slot, d_self[:, None], d_h_nodes)
        fresh = jnp.ones_like(s.d_fresh)
    new_state = ExploreState(
        env=env_state,
        obs=obs_h,
        goal=s.goal,
        pose=pose_h,
        graph=g,
        buffer=buffer,
        done=s.done | arrived | (active & ~alive),
        steps=s.steps + steps_taken,
        streak=streak,
        look=look,
        key=key,
        node_feats=node_feats,
        d_to_nodes=d_next,
        d_fresh=fresh,
        backup=bs,
        hit=hit,
        node_unit=node_unit,
    )
    out = {"poses": poses, "moving": moving, "mode": mode, "d_goal": d_goal, "feasible": feasible}
    return new_state, out


def _random_neighbor(g: G.GraphState, v, delta2, key):
    """ViNG's frontier: a uniformly random node v' != v with E(v, v') < delta2 (v itself when
    there is none), ignoring visitation counts."""
    row = g.dist[jnp.maximum(v, 0)]
    is_nb = g.valid & (row < delta2) & (jnp.arange(g.capacity) != v)
    pick = jax.random.categorical(key, jnp.where(is_nb, 0.0, -jnp.inf))
    return jnp.where(jnp.any(is_nb) & (v >= 0), pick, v).astype(jnp.int32)


def _random_actions(key, n, horizon, p: ExploreParams):
    """[N, H, 2] random action sequences: the time-correlated random walk of the offline data
    collection (sim/collect.py), drawn at unit limits and scaled (the walk is linear in them)."""
    from recon_jax.sim.collect import walk_init, walk_step  # no mujoco import

    k0, k1 = jax.random.split(key)
    ws = walk_init(jax.random.split(k0, n), 1.0, 1.0)

    def body(ws, k):
        a, ws = walk_step(ws, jax.random.split(k, n), 1.0, 1.0)
        return ws, a

    _, acts = jax.lax.scan(body, ws, jax.random.split(k1, horizon))
    lim = jnp.stack(jnp.broadcast_arrays(p.max_linear, p.max_angular), -1).reshape(-1, 1, 2)
    return jnp.moveaxis(acts, 0, 1) * lim


def _bcast(mask, x):
    return mask.reshape(mask.shape + (1,) * (x.ndim - mask.ndim))


def _store(buf: SegmentBuffer, frames, actions, seg_len, keep):
    """Writes each world's segment at its cursor when keep[i] (ring buffer: oldest overwritten)."""
    n = frames.shape[0]
    i = jnp.arange(n)
    c = buf.cursor
    put = lambda dst, src: dst.at[i, c].set(jnp.where(_bcast(keep, src), src, dst[i, c]))
    s = buf.length.shape[1]
    return SegmentBuffer(
        frames=put(buf.frames, frames),
        actions=put(buf.actions, actions),
        length=put(buf.length, seg_len),
        cursor=jnp.where(keep, (c + 1) % s, c),
        total=buf.total + keep.astype(jnp.int32),
    )
