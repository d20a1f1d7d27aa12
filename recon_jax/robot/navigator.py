"""Camera frames in, velocity commands out: RECON's exploration (Alg. 1) and navigation (Alg. 2).

The robot calls `step(frame)` once per camera frame at the control rate and `command(now)` from
its own control loop; `command` returns (0, 0) when frames stopped arriving for watchdog_s.

Both modes hold a subgoal latent z_w for H steps (SubgoalNavigate) and act with the decoder mean
(linear, angular) of q(a | z_w, o_t), clipped to the speed and turn-rate limits. A decision point
comes every H steps (and at the first frame):

explore (Alg. 1 without fine-tuning):
  * the frame is associated with its nearest node (predicted steps, AssociateToVertex); if that
    node is closer than delta1 its count goes up, otherwise the frame becomes a new node (count 1)
    with edges in both directions to every node (ExpandGraph). Adding only novel frames keeps the
    map compact; the paper adds every endpoint, which revisits would fill with duplicates.
  * o_n = the least-explored node within delta2 of the associated node (that node included:
    frontier_includes_current, the paper's V_n; graph.least_explored_neighbor says why the
    simulated agent excludes it by default); then
    goal feasible (chi-square tail of ||z_g||^2 > eps, z_g ~ p(z | o_t, o_g)) -> z_w = z_g;
    else at frontier (d(o_t, o_n) < delta1) -> z_w ~ r(z); else z_w ~ p(z | o_t, o_n).
navigate (Alg. 2): associate o_t; if that node is not on the current plan, replan the shortest
  path (Dijkstra over edges < edge_threshold, as the simulated agent's graph keeps) to the goal's
  node; z_w = posterior mean towards the next node on the path (the goal image itself once at
  the goal's node). A subgoal also ends early when the decoder's distance under z_w drops below
  delta1, so the robot does not idle at a passed node.
  With final_spin (ExploreConfig.final_spin in the JAX agent) the robot first turns in place once,
  at max_angular, when the plan reaches the goal's node: the goal photo fixes a heading too.
In both modes the goal is checked every step, as explore.goal_test: a latent sampled from
p(z | o_t, o_g) feasible (and the predicted distance to o_g < feasible_max_steps; inf = off) and
that distance < delta1 -> the stop test passes. Navigation stops at the first pass (as
navigate.nav_cycle); exploration once it passed at stop_confirm_steps frames in a row (as
explore.confirmed; 1 = the paper), and the same frame's draw is Alg. 1's feasibility verdict at a
decision point (as explore.cycle). Stopped: "reached", commands (0, 0).
Exploration's look-around (ExploreConfig.look_trigger_steps, 0 = off): when the goal seems
nearer than look_trigger_steps but the robot has not stopped, it turns in place one full turn at
max_angular (the stop test still runs every frame), then does not look around again for
look_cooldown_s; the H-step subgoal clock runs on meanwhile, as in explore.subgoal_navigate.
"""

from __future__ import annotations

import math
import time

import numpy as np

from recon_jax.robot import prior
from recon_jax.robot.runtime import (
    OPTIONAL_EXPLORATION_FIELDS,
    ExportedModel,
    exploration_option_problem,
)
from recon_jax.robot.topomap import TopoMap

MODES = ("explore", "navigate")


class Navigator:
    """On-robot RECON. `model_or_dir`: an export directory or an object with ExportedModel's
    methods (prepare, encode, features, head, distances and its size attributes)."""

    def __init__(
        self,
        model_or_dir,
        mode: str = "explore",
        *,
        rate_hz: float | None = None,
        max_linear: float | None = None,
        max_angular: float | None = None,
        watchdog_s: float = 1.0,
        seed: int = 0,
        topomap: TopoMap | None = None,
        capacity: int | None = None,
        threads: int | None = None,
        clock=time.monotonic,
        final_spin: bool | None = None,
        frontier_includes_current: bool | None = None,
        stop_confirm_steps: float | None = None,
        feasible_max_steps: float | None = None,
        look_trigger_steps: float | None = None,
        look_cooldown_s: float | None = None,
    ):
        if mode not in MODES:
            raise ValueError(f"Navigator: mode must be one of {MODES}, got {mode!r}")
        is_path = isinstance(model_or_dir, str) or hasattr(model_or_dir, "__fspath__")
        self.model = ExportedModel(model_or_dir, threads=threads) if is_path else model_or_dir
        hp = self.model.hparams
        self.mode = mode
        self.rate_hz = float(rate_hz if rate_hz is not None else hp["rate_hz"])
        self.max_linear = float(max_linear if max_linear is not None else hp["max_linear"])
        self.max_angular = float(max_angular if max_angular is not None else hp["max_angular"])
        self.delta1, self.delta2, self.eps = (float(hp[k]) for k in ("delta1", "delta2", "eps"))
        # navigation plans over the edges the simulated agent's graph keeps (< edge_threshold;
        # exports before it was recorded: delta2, as the shim planned then)
        self.edge_threshold = float(hp.get("edge_threshold", self.delta2))
        self.horizon_steps = max(1, round(float(hp["horizon_s"]) * self.rate_hz))
        self.watchdog_s = float(watchdog_s)
        self.final_spin = bool(
            final_spin if final_spin is not None else hp.get("final_spin", False)
        )
        fic = frontier_includes_current
        self.frontier_includes_current = bool(
            fic if fic is not None else hp.get("frontier_includes_current", True)
        )
        # The stop test and the look-around as the simulated agent's (ExploreConfig); None
        # here or missing from the export: its default (runtime.OPTIONAL_EXPLORATION_FIELDS).
        given = {
            "stop_confirm_steps": stop_confirm_steps,
            "feasible_max_steps": feasible_max_steps,
            "look_trigger_steps": look_trigger_steps,
            "look_cooldown_s": look_cooldown_s,
        }
        opt = {
            k: hp.get(k, OPTIONAL_EXPLORATION_FIELDS[k][0]) if v is None else v
            for k, v in given.items()
        }
        for key, value in opt.items():  # the keywords too: 0 confirmations would stop at once
            problem = exploration_option_problem(key, value)
            if problem is not None:
                raise ValueError(f"Navigator: {key} {problem}")
        self.stop_confirm_steps = float(opt["stop_confirm_steps"])
        fmax = opt["feasible_max_steps"]
        self.feasible_max_steps = math.inf if fmax is None else float(fmax)  # null: off
        self.look_trigger_steps = float(opt["look_trigger_steps"])
        self.look_cooldown_s = float(opt["look_cooldown_s"])
        self.look_cooldown = max(0, round(self.look_cooldown_s * self.rate_hz))  # control steps
        # One full turn at max_angular, in control steps (as explore.turn_in_place): the final
        # spin's and the look-around's.
        self.spin_steps = math.ceil(2 * math.pi / (self.max_angular / self.rate_hz))
        self._spin_left, self._spun = 0, False
        # streak: frames in a row at which the stop test passed (ExploreState.streak); look:
        # > 0 frames left of a look-around, < 0 frames left of its cool-down, 0 ready
        # (ExploreState.look).
        self.streak, self.look = 0, 0
        self.clock = clock
        self.rng = np.random.default_rng(seed)
        shape = (self.model.height, self.model.width, 3)
        cap = int(capacity if capacity is not None else hp.get("map_capacity", 512))
        self.map = topomap if topomap is not None else TopoMap(cap, shape)
        if self.map.image_shape != shape:
            raise ValueError(f"Navigator: map images are {self.map.image_shape}, model {shape}")
        if mode == "navigate" and self.map.size == 0:
            raise ValueError("Navigator: navigate mode needs a non-empty topological map")
        self._node_feats = np.zeros((self.map.capacity, self.model.feature_dim), np.float32)
        self._feats_known = np.zeros(self.map.capacity, bool)
        self.goal: np.ndarray | None = None
        self.goal_node: int | None = None
        self.path: list[int] | None = None
        self.status = "idle"  # idle | running | reached
        self.subgoal_kind: str | None = None  # goal | explore | frontier | node | direct
        self.subgoal_node: int | None = None
        self.current_node: int | None = None
        self.replans = 0
        self._z: np.ndarray | None = None
        self._steps_left = 0
        self._cmd = (0.0, 0.0)
        self._last_step: float | None = None

    # ---- robot-facing API -------------------------------------------------------------------
    def set_goal(self, image) -> None:
        """Sets o_g. In navigate mode the goal is associated with its map node here."""
        self.goal = self.model.prepare(image)
        self.status = "running"
        self.path, self._steps_left = None, 0
        self._spin_left, self._spun = 0, False
        self.streak, self.look = 0, 0  # a new episode, as explore.init_state
        if self.mode == "navigate":
            # From each node TO the goal, as navigate.init_nav: the goal is a destination.
            nodes = np.arange(self.map.size)
            d = self.model.distances_to(self._nodes(), self.goal, self._features_of(nodes))
            self.goal_node = int(np.argmin(d))

    def step(self, image, now: float | None = None) -> tuple[float, float]:
        """One control step on a new camera frame -> (linear, angular), within the limits."""
        now = self.clock() if now is None else float(now)
        obs = self.model.prepare(image)
        self._last_step = now
        if self.status == "reached" or (self.mode == "navigate" and self.goal is None):
            self._cmd = (0.0, 0.0)
            return self._cmd
        feats = self.model.features(obs[None])
        d_goal = zg = None
        feasible = False
        if self.goal is not None:
            zg_mean, zg_log_std = self.model.encode(obs[None], self.goal[None])
            d_goal = float(self.model.head(zg_mean, feats)[0][0, 2] * self.model.distance_scale)
            zg, feasible, passed = self._goal_test(zg_mean, zg_log_std, d_goal)
            if self.mode == "explore":  # explore.confirmed; navigation stops at the first pass
                self.streak = self.streak + 1 if passed else 0
                passed = self.streak >= self.stop_confirm_steps
            if passed:
                self.status = "reached"
                self._cmd = (0.0, 0.0)
                return self._cmd
        if self.status == "idle":
            self.status = "running"
        if self._steps_left <= 0 and self._spin_left == 0:
            if self.mode == "explore":
                self._decide_explore(obs, feats, zg, feasible)
            else:
                self._decide_navigate(obs, feats)
            self._steps_left = self.horizon_steps
        if self._spin_left > 0:  # the final turn: the goal test above runs at every step
            self._spin_left -= 1
            if self._spin_left == 0:
                self._steps_left = 0  # then take the goal's latent afresh
            self._cmd = (0.0, self.max_angular)
            return self._cmd
        self._steps_left -= 1
        if self.mode == "explore" and self._look_around(d_goal):
            self._cmd = (0.0, self.max_angular)  # the subgoal's H-step clock runs on meanwhile
            return self._cmd
        mean, _ = self.model.head(self._z[None], feats)
        if self.mode == "navigate" and mean[0, 2] * self.model.distance_scale < self.delta1:
            self._steps_left = 0  # subgoal reached: decide again on the next frame
        # Clip as Python floats: a float32 clip can overshoot the limit by an ulp.
        lin, ang = float(mean[0, 0]), float(mean[0, 1])
        self._cmd = (
            min(max(lin, -self.max_linear), self.max_linear),
            min(max(ang, -self.max_angular), self.max_angular),
        )
        return self._cmd

    def command(self, now: float | None = None) -> tuple[float, float]:
        """What the control loop should send now: the last command, or (0, 0) if no frame arrived
        in the last watchdog_s (or none yet, or the goal is reached)."""
        now = self.clock() if now is None else float(now)
        if self._last_step is None or now - self._last_step > self.watchdog_s:
            return (0.0, 0.0)
        return self._cmd

    # ---- Alg. 1 / Alg. 2 decision points ---------------------------------------------------
    def _nodes(self) -> np.ndarray:
        return self.map.images[: self.map.size]

    def _features_of(self, idx: np.ndarray) -> np.ndarray:
        missing = idx[~self._feats_known[idx]]
        if len(missing):
            self._node_feats[missing] = self.model.features(self.map.images[missing])
            self._feats_known[missing] = True
        return self._node_feats[idx]

    def _goal_test(self, zg_mean, zg_log_std, d_goal: float):
        """(z_g [L], feasible, passed) as explore.goal_test: z_g sampled from p(z | o_t, o_g) is
        feasible when it passes the prior's tail test (a close-looking but atypical pair is not
        the goal) and d_goal < feasible_max_steps; the stop test passes when also d_goal <
        delta1. One draw per frame, used for both, as the simulated agent's."""
        zg = self._sample(zg_mean, zg_log_std)
        feasible = bool(prior.feasible(zg, self.eps)) and d_goal < self.feasible_max_steps
        return zg, feasible, feasible and d_goal < self.delta1

    def _look_around(self, d_goal: float | None) -> bool:
        """Whether this frame's command is the look-around's turn; advances self.look as
        explore.subgoal_navigate does for a robot that has not stopped. look_trigger_steps 0 is
        off (a linear head's distance can be < 0)."""
        trigger = self.look_trigger_steps
        near = d_goal is not None and trigger > 0 and d_goal < trigger
        if self.look == 0 and near:
            self.look = self.spin_steps
        turning = self.look > 0
        if turning:  # count down the turn, then the cool-down (negative) counts up to 0
            self.look = -self.look_cooldown if self.look == 1 else self.look - 1
        else:
            self.look = min(self.look + 1, 0)
        return turning

    def _sample(self, mean, log_std) -> np.ndarray:
        """z ~ N(mean[0], exp(log_std[0])^2) from the navigator's own generator."""
        return mean[0] + np.exp(log_std[0]) * self.rng.standard_normal(mean.shape[1])

    def _sample_posterior(self, obs, target) -> np.ndarray:
        return self._sample(*self.model.encode(obs[None], target[None]))

    def _expand(self, obs, feats, d_out) -> int:
        """ExpandGraph: obs becomes a node with edges to and from every existing node."""
        old = np.arange(self.map.size)
        i = self.map.add_node(obs)
        if i < 0:
            return -1
        self._node_feats[i], self._feats_known[i] = feats[0], True
        if len(old):
            self.map.set_edges(i, old, d_out)
            old_feats = self._features_of(old)
            mean, _ = self.model.encode(
                self.map.images[old], np.broadcast_to(obs, (len(old), *obs.shape))
            )
            d_in = self.model.head(mean, old_feats)[0][:, 2] * self.model.distance_scale
            self.map.set_edges(i, old, d_in, incoming=True)
        return i

    def _decide_explore(self, obs, feats, zg, feasible: bool) -> None:
        """zg, feasible: this frame's goal test (_goal_test; None, False without a goal)."""
        d, _ = self.model.distances(obs, feats, self._nodes())
        v = int(np.argmin(d)) if len(d) else -1
        if v < 0 or d[v] >= self.delta1:
            new = self._expand(obs, feats, d)
            if new >= 0:
                v, d = new, np.append(d, 0.0)
            else:  # map full (overflow flagged): the visit counts for the nearest node
                self.map.counts[v] += 1
        else:
            self.map.counts[v] += 1  # the subgoal ended at node v
        self.current_node = v
        n = self.map.least_explored_neighbor(v, self.delta2, self.frontier_includes_current)
        self.subgoal_node = n
        if feasible:
            self._z, self.subgoal_kind = zg, "goal"
            return
        if d[n] < self.delta1:
            self._z, self.subgoal_kind = self.rng.standard_normal(self.model.latent_dim), "explore"
        else:
            self._z, self.subgoal_kind = self._sample_posterior(obs, self.map.images[n]), "frontier"

    def _decide_navigate(self, obs, feats) -> None:
        d, _ = self.model.distances(obs, feats, self._nodes())
        v = int(np.argmin(d))
        self.current_node = v
        if self.path is None or v not in self.path:
            self.path = self.map.shortest_path(v, self.goal_node, self.edge_threshold)
            self.replans += 1
            if self.path is not None and len(self.path) > 1:
                self._spun = False  # somewhere to go first: the final turn is due again
        if self.path is None:  # goal node unreachable on the map: head for the goal directly
            target, self.subgoal_kind, self.subgoal_node = self.goal, "direct", None
        else:
            self.path = self.path[self.path.index(v) :]
            if len(self.path) == 1:
                target, self.subgoal_kind, self.subgoal_node = self.goal, "goal", v
                if self.final_spin and not self._spun:
                    self._spun, self._spin_left = True, self.spin_steps
            else:
                nxt = self.path[1]
                target, self.subgoal_kind, self.subgoal_node = self.map.images[nxt], "node", nxt
        mean, _ = self.model.encode(obs[None], target[None])
        self._z = mean[0]
