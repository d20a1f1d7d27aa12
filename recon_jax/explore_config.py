"""Exploration and navigation settings: the static (shape-setting) ExploreConfig and the traced
ExploreParams it hands to the jitted cycles, so sweeps over thresholds and speeds reuse one
compilation. Re-exported by recon_jax.explore; the choices where the paper is vague are
documented on the fields.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
from flax import struct


@dataclasses.dataclass(frozen=True)
class ExploreConfig:
    """Exploration / navigation settings. Shape-setting fields are static (recompile on change);
    those returned by `params()` are traced and may be swept with vmap without recompiling.

    Paper hyperparameters (appendix table): delta1 = 4, delta2 = 15, eps = 1e-2, beta = 1,
    gamma = 10 epochs, H = 5 s.
    """

    # static
    capacity: int = 256  # graph slots; one node per cycle -> 256 cycles = 21 min at H = 5 s
    control_hz: float = 4.0  # RECON data: ~4 Hz (reference/recon-family.md 1.1)
    horizon_s: float = 5.0  # H
    time_limit_s: float = 1200.0  # exploration time limit (a failure when hit)
    nav_time_limit_s: float = 300.0
    buffer_segments: int = 64  # per world, ring buffer of H-step segments (oldest overwritten)
    path_max_len: int = 64
    stop_every_step: bool = True
    temporal_edges: bool = True
    # After a collision or getting stuck, run the data collection's back-up manoeuvre (reverse
    # 1 s, turn 1 s; sim/robot.py) before the policy drives again. Without it a robot that
    # drives into a car keeps pushing against it for the rest of the cycle, and the next cycle
    # starts there too (measured: whole 3-minute demo explorations pinned to one car).
    backup: bool = True
    # Baseline / ablation hooks (recon_jax/baselines); the defaults are RECON.
    # "random_actions": at the frontier execute a random action sequence (the data-collection
    # random walk, scaled to the action limits) instead of a rollout to a prior-sampled latent
    # (Alg. 1 line 7): the ECR / "Random Actions" ablation and ViNG.
    subgoal_strategy: str = "recon"
    # "random_neighbor": pick a uniformly random neighbour within delta2 instead of the least
    # visited one (ViNG: no visitation counts).
    frontier: str = "least_explored"
    # LeastExploredNeighbor's candidates: False (measured default) excludes the node the robot
    # is associated with unless it has no neighbour; True is the paper's literal V_n, which
    # holds v itself (E(v, v) = 0), so a node with the lowest count is its own frontier and the
    # robot explores from it. Not yet compared on the benchmark (graph.least_explored_neighbor).
    frontier_includes_current: bool = False
    # False: no memory ("Reactive"): every cycle either rolls out to the goal latent (feasible)
    # or explores from where the robot is; no nodes are added.
    use_graph: bool = True
    # Association / ExpandGraph encode o_t <-> node pairs in chunks of this many graph slots
    # and skip chunks no world has filled yet (am.node_pairs_chunked); <= 0 or >= capacity:
    # all slots in one call. Changes the cost only (results agree to float rounding).
    association_chunk: int = 16
    # ... and fewer slots per call when N x C x directions image pairs would exceed this many
    # pixels (am.effective_chunk): 32,768 pairs of 64x48, what 1,024 worlds at C = 16 use and
    # an H100 ran; 4,096 worlds at C = 16 (131,072 pairs) ran out of its memory. <= 0: no cap.
    association_max_pixels: int = 32768 * 64 * 48
    # Compute dtype of association and graph expansion (the encoder over o_t x every node):
    # "bfloat16" halves the activations' bytes and uses the GPU's bf16 tensor cores; the
    # parameters stay float32 and the distances come back as float32. Its error against
    # float32 is measured in tests/test_explore.py and by bench_explore --association-dtype.
    association_dtype: str = "float32"
    # Reuse of work: the cycle's o_t is the last cycle's o_H, and the graph has changed since
    # only by the node added from that same o_H, so o_t's distances to every slot are the last
    # cycle's o_H -> node pass plus one pair (o_H, o_H) for the new slot: carried in the state
    # (ExploreState.d_to_nodes) instead of a third encoder pass over the used slots each cycle
    # (association, both directions at o_H, and o_t's again). The frontier's latent then comes
    # from one pair, o_t -> the chosen neighbour. Recomputed in full when the cache is stale
    # (after fine-tuning; explore.mark_stale). Same results up to float rounding of other batch
    # sizes (tests/test_explore.py). With association_shortlist the carried distances cover
    # o_H's shortlist of the last graph plus the new node, a superset of o_t's own shortlist, so
    # o_t may associate with a node it would not have shortlisted (never a farther-predicted
    # one than a recomputation finds). Early fusion only; a late-fusion model's cached node
    # features already make association cheap.
    reuse_association: bool = True
    # Not in the paper: association and ExpandGraph score a frame against this many nodes only:
    # the association_recent nodes added last, then those whose descriptors (association_
    # descriptor: "pixels", 8 x 6 thumbnails, or "decoder", the decoder's MobileNet features)
    # are nearest the frame's (cosine; recon_jax/shortlist.py), instead of every node. The
    # cycle's cost then stops growing with the graph (2 x K encoder pairs instead of 2 x
    # nodes); a graph of at most K nodes is scored in full. Past K the association can differ
    # and edges to nodes outside the shortlist are not made: measured by
    # experiments/association_shortlist.py (docs/BENCHMARKS.md "Association shortlist"; with
    # pixels and K = 32 the same node as every-node association in 86% of the cycles on the
    # shipped model). 0 = every node (the paper). Early fusion only.
    association_shortlist: int = 0
    association_recent: int = 0
    association_descriptor: str = "pixels"
    # After a look-around (look_trigger_steps), none for this many simulated seconds.
    look_cooldown_s: float = 10.0
    # Not in the paper: while the subgoal is an image (the goal in exploration's goal mode, a
    # graph node or the goal in navigation), take its latent afresh from p(z | o_t, o_g) at every
    # control step instead of once per subgoal: closed-loop steering at an image. The stop test
    # computes that encoding at every step anyway (stop_every_step), so it costs nothing. False
    # = SubgoalNavigate with a fixed latent, as the paper. Prior samples stay fixed either way.
    goal_servo: bool = False
    # Not in the paper: in navigation (Alg. 2), when the robot reaches the end of its plan (the
    # goal's vertex, or the goal image becomes the subgoal), turn in place one full turn at
    # max_angular, running the stop test at every step, before driving at the goal image. The
    # goal photo fixes a heading as well as a place: the distance head predicts a long way
    # from the right place facing the wrong way (experiments/goal_landscape.py: facing the goal
    # position instead of the photo's heading, the stop test fires at 0-14 % of the poses in
    # the success radius against 28-44 % with the photo's heading), so a robot that arrives
    # from another direction drives past. One turn per arrival; costs 2 pi / max_angular s.
    final_spin: bool = False
    # Not in the paper: "driven" plans navigation (Alg. 2) over the edges the robot drove while
    # exploring (the temporal edges) and ignores the purely predicted ones; "all" (the paper)
    # uses every edge. The model's distances between node images hardly follow space (node-pair
    # Spearman 0.10 on 12 held-out graphs, experiments/graph_edges.py), so predicted edges give
    # one-hop plans to the goal's vertex; driven edges retrace the explored route.
    nav_edges: str = "all"
    # traced
    delta1: float = 4.0
    delta2: float = 15.0
    eps: float = 1e-2
    # Not in the paper: the goal is also infeasible when its predicted distance is at least
    # this many steps (inf = the paper's test alone). A model trained with a small beta passes
    # far goals through r(z) > eps MORE often than near ones (experiments/eval_distance.py
    # "feasibility"), so Alg. 1 drives at every goal latent and never explores; its distance
    # head separates near from far goals far better.
    feasible_max_steps: float = math.inf
    edge_threshold: float = 20.0  # = TrainConfig.max_horizon: longer predictions extrapolate
    # Not in the paper: exploration stops only after the stop test (feasible and d < delta1)
    # has passed at this many control steps in a row (1 = the paper: at the first pass). A
    # false stop ends a run as a failure (27 of 100 RECON runs in the H100 Table 1, RESULTS.md
    # 3c); a single frame that looks like the goal is a weaker sign than several in a row.
    stop_confirm_steps: float = 1.0
    # Not in the paper: exploration's look-around. When the goal seems near (predicted distance
    # under this many steps) but the stop test does not pass, the robot turns in place one full
    # turn at max_angular, running the stop test at every step, then drives on and does not
    # look around again for look_cooldown_s. The photo is recognised from within about 15
    # degrees of its heading only (RESULTS.md 1g), and 21 of 100 RECON runs in the H100 Table 1
    # came within the success radius and drove past (3c). 0 = off (the paper). Measured in
    # RESULTS.md 3d.
    look_trigger_steps: float = 0.0
    max_linear: float = 1.0  # m/s, robot limits used to clip the decoder's action
    max_angular: float = 1.0  # rad/s
    # KL weight of fine-tuning. The paper's is 1, but it must match the beta the checkpoint was
    # pretrained with (the shipped models: 0.01): at beta 1 the KL term pulls a beta-0.01
    # posterior onto the prior within a few rounds (measured, RESULTS.md 1e).
    beta: float = 0.01
    # fine-tuning (Eq. 2 on the collected data, weights shared across worlds)
    finetune: bool = True
    # Not in the paper: this share of each fine-tuning batch pairs o_t with a frame of another
    # segment of the same world, labelled finetune_negative_distance steps (am.sample_batch).
    # Without it fine-tuning sees only goals under H steps away and learns that every place is
    # near (measured, RESULTS.md 1e). 0 = the paper's rule.
    finetune_negative_fraction: float = 0.25
    finetune_negative_distance: float = 40.0  # = TrainConfig.negative_distance
    # control steps in time between o_t and a negative's goal (= TrainConfig.same_file_min_gap):
    # consecutive segments share a frame, which would otherwise be both a near and a far goal.
    finetune_negative_min_gap: int = 40
    finetune_epochs: int = 10  # gamma
    finetune_every: int = 1  # cycles between fine-tuning rounds
    finetune_batch: int = 64
    finetune_chunk: int = 10  # steps per jitted call
    # cap per round (gamma epochs of a growing buffer grow without bound); runs in whole chunks,
    # so it must be a multiple of finetune_chunk (checked)
    finetune_max_steps: int = 100
    learning_rate: float = 1e-4

    def __post_init__(self):
        # A typo in a strategy name would otherwise run RECON's default without a word.
        choices = {
            "association_dtype": ("float32", "bfloat16"),
            "subgoal_strategy": ("recon", "random_actions"),
            "frontier": ("least_explored", "random_neighbor"),
            "nav_edges": ("all", "driven"),
            "association_descriptor": ("pixels", "decoder"),
        }
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ValueError(
                    f"ExploreConfig.{name} must be one of {', '.join(allowed)}, "
                    f"not {getattr(self, name)!r}"
                )
        if not 0 <= self.association_recent <= max(self.association_shortlist, 0):
            raise ValueError(
                f"ExploreConfig.association_recent ({self.association_recent}) must be in 0.."
                f"association_shortlist ({self.association_shortlist})"
            )
        # A cap that is not a whole number of chunks would be overrun by the last chunk.
        chunk, cap = self.finetune_chunk, self.finetune_max_steps
        if chunk < 1 or cap < chunk or cap % chunk:
            raise ValueError(
                f"ExploreConfig.finetune_max_steps ({cap}) must be a positive multiple of "
                f"finetune_chunk ({chunk} >= 1)"
            )

    @property
    def horizon(self) -> int:
        return max(1, round(self.horizon_s * self.control_hz))

    @property
    def dt(self) -> float:
        return 1.0 / self.control_hz

    @property
    def look_cooldown(self) -> int:
        """look_cooldown_s in control steps."""
        return max(0, round(self.look_cooldown_s * self.control_hz))

    @property
    def max_cycles(self) -> int:
        """Exploration cycles within the time limit (whole cycles, never past the limit; >= 1)."""
        return _whole_cycles(self.time_limit_s, self.control_hz, self.horizon)

    @property
    def nav_max_cycles(self) -> int:
        """Navigation cycles within nav_time_limit_s (same rule as max_cycles)."""
        return _whole_cycles(self.nav_time_limit_s, self.control_hz, self.horizon)

    @classmethod
    def from_env(cls, env_cfg, **overrides) -> ExploreConfig:
        """Takes control_hz and the action limits from a sim EnvConfig (recon_jax.sim.env).

        Unless `capacity` is given, the graph holds max_cycles + 1 nodes (the start and one per
        cycle), so an exploration that runs to its time limit never overflows (a fixed 256
        would drop nodes after 255 cycles: 21 min at H = 5 s, 8.5 min at H = 2 s).
        """
        base = {
            "control_hz": float(env_cfg.control_hz),
            "max_linear": float(env_cfg.max_linear),
            "max_angular": float(env_cfg.max_angular),
        }
        cfg = cls(**{**base, **overrides})
        if "capacity" in overrides:
            return cfg
        return dataclasses.replace(cfg, capacity=cfg.max_cycles + 1)

    def params(self) -> ExploreParams:
        f = lambda v: jnp.asarray(v, jnp.float32)
        return ExploreParams(
            delta1=f(self.delta1),
            delta2=f(self.delta2),
            eps=f(self.eps),
            feasible_max_steps=f(self.feasible_max_steps),
            edge_threshold=f(self.edge_threshold),
            stop_confirm_steps=f(self.stop_confirm_steps),
            look_trigger_steps=f(self.look_trigger_steps),
            max_linear=f(self.max_linear),
            max_angular=f(self.max_angular),
            prior_mean=f(0.0),
            prior_std=f(1.0),
        )


def _whole_cycles(limit_s: float, hz: float, horizon: int) -> int:
    # floor (with a little slack for float error): a run never drives past its time limit.
    return max(1, math.floor(limit_s * hz / horizon + 1e-6))


@struct.dataclass
class ExploreParams:
    """Traced hyperparameters (float32 scalars, or [N] to give each world its own value)."""

    delta1: jax.Array
    delta2: jax.Array
    eps: jax.Array
    feasible_max_steps: jax.Array
    edge_threshold: jax.Array
    stop_confirm_steps: jax.Array
    look_trigger_steps: jax.Array
    max_linear: jax.Array
    max_angular: jax.Array
    # The exploration prior, [] / [L] / [N, L]: N(0, I) for RECON; the "Vanilla Sampling"
    # ablation passes a Gaussian fitted to its encoder's outputs (baselines.vanilla). Prior
    # samples and the feasibility test both use it.
    prior_mean: jax.Array
    prior_std: jax.Array
