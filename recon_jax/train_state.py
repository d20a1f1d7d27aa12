"""Training state and the jitted, data-parallel train / eval steps.

The NNX model is split once into (graphdef, params, batch_stats); the steps are plain `jax.jit`
functions over a `TrainState` pytree with `nnx.merge` inside (measurably faster than `nnx.jit`,
reference/jax-style.md habit 4). Data parallelism is expressed with shardings alone: a 1-D mesh
over every device of every process, the batch sharded on 'data', the state replicated. XLA inserts
the gradient all-reduce, and BatchNorm statistics are computed over the global batch, so a sharded
step computes the same function as a single-device step on the same global batch.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx, struct
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from recon_jax import losses
from recon_jax.config import ModelConfig, TrainConfig
from recon_jax.data import photometric
from recon_jax.models.goal_model import LatentGoalModel

BATCH_KEYS = ("obs", "goal", "action", "distance")
# Passed on when the data has them: "negative" marks examples with no action target (mined
# negatives, revisit positives, turned goals: losses.target_weights). Dropping it would fit
# those examples' recorded commands, which drove toward some other goal.
OPTIONAL_BATCH_KEYS = ("negative",)


@struct.dataclass
class TrainState:
    """Everything a train step reads and writes.

    graphdef: static structure of the model (train mode), part of the treedef, not a leaf.
    params: nnx.State of nnx.Param leaves (float32 even under bf16 compute).
    batch_stats: nnx.State of nnx.BatchStat leaves (BatchNorm running mean / var).
    opt_state: optax Adam state over params.
    step: [] int32, number of optimizer updates applied so far.
    rng: [] typed PRNG key; the key of step s is fold_in(rng, s), so the key stream depends only
      on the step count (this is what makes a resumed run bit-identical to an uninterrupted one).
    """

    graphdef: nnx.GraphDef = struct.field(pytree_node=False)
    params: nnx.State
    batch_stats: nnx.State
    opt_state: optax.OptState
    step: jax.Array
    rng: jax.Array


def make_model(model_cfg: ModelConfig, *, seed: int = 0, bf16: bool = False) -> LatentGoalModel:
    """The model in train mode; bf16 sets the compute dtype only (params stay float32)."""
    dtype = jnp.bfloat16 if bf16 else jnp.float32
    return LatentGoalModel(model_cfg, rngs=nnx.Rngs(seed), dtype=dtype)


def make_optimizer(train_cfg: TrainConfig) -> optax.GradientTransformation:
    """Adam at the configured learning rate (paper: 1e-4)."""
    return optax.adam(train_cfg.learning_rate)


# The training key's fold-in from the seed. nnx.Rngs(seed) draws the init's keys as
# fold_in(key(seed), 0, 1, 2, ...), one per initialised array, so a small number (1 was used)
# is also one of the init's keys; this one is far beyond any model's count of arrays.
TRAIN_STREAM = 0x7EC0_57AE


def init_train_state(model_cfg: ModelConfig, train_cfg: TrainConfig, tx=None) -> TrainState:
    """Fresh state from train_cfg.seed (the model init and the sampling key share the seed).

    tx: optimizer (default: make_optimizer(train_cfg)); must match the one of the train step.
    """
    model = make_model(model_cfg, seed=train_cfg.seed, bf16=train_cfg.bf16)
    graphdef, params, batch_stats = nnx.split(model, nnx.Param, nnx.BatchStat)
    tx = tx or make_optimizer(train_cfg)
    return TrainState(
        graphdef=graphdef,
        params=params,
        batch_stats=batch_stats,
        opt_state=tx.init(params),
        step=jnp.zeros((), jnp.int32),
        rng=jax.random.fold_in(jax.random.key(train_cfg.seed), TRAIN_STREAM),
    )


def abstract_train_state(model_cfg: ModelConfig, train_cfg: TrainConfig) -> TrainState:
    """Shapes and dtypes of `init_train_state` without allocating (restore target)."""
    return jax.eval_shape(lambda: init_train_state(model_cfg, train_cfg))


# ---------------------------------------------------------------------------------------------
# Sharding


def data_mesh() -> Mesh:
    """1-D mesh named 'data' over all devices of all processes (global device order)."""
    return Mesh(np.array(jax.devices()), ("data",))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())


def batch_sharding(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec("data"))


def replicate_state(state: TrainState, mesh: Mesh) -> TrainState:
    """Places every leaf of the state, replicated, on the mesh.

    Multi-process: every process holds the same full values (same seed), and device_put cannot
    target other hosts' devices, so each process contributes its copy as its local data.
    """
    sharding = replicated(mesh)
    if jax.process_count() == 1:
        return jax.device_put(state, sharding)

    def put(x):
        if jnp.issubdtype(x.dtype, jax.dtypes.prng_key):
            return jax.random.wrap_key_data(
                put(jax.random.key_data(x)), impl=jax.random.key_impl(x)
            )
        return jax.make_array_from_process_local_data(sharding, np.asarray(x), x.shape)

    return jax.tree.map(put, state)


def global_batch(local_batch: dict, mesh: Mesh) -> dict:
    """Per-process numpy batch -> global jax.Arrays sharded on 'data'.

    Each process passes its own rows (per-process batch = global batch / process_count); the
    global batch is the concatenation over processes in process order. The per-process batch must
    divide evenly over the process's local devices.
    """
    sharding = batch_sharding(mesh)
    keys = BATCH_KEYS + tuple(k for k in OPTIONAL_BATCH_KEYS if k in local_batch)
    return {
        k: jax.make_array_from_process_local_data(sharding, np.asarray(local_batch[k]))
        for k in keys
    }


# ---------------------------------------------------------------------------------------------
# Steps


def photometric_config(train_cfg: TrainConfig) -> photometric.PhotometricConfig:
    """The train config's photometric jitter (share 0 = off)."""
    return photometric.PhotometricConfig(
        share=train_cfg.photometric_share,
        gain=train_cfg.photometric_gain,
        color=train_cfg.photometric_color,
        contrast=train_cfg.photometric_contrast,
        gamma=train_cfg.photometric_gamma,
    )


def make_train_step(train_cfg: TrainConfig, mesh: Mesh | None = None, tx=None):
    """Returns jitted `step(state, batch, beta) -> (state, metrics)`.

    mesh: None for one device; else batch sharded on 'data', state replicated over the mesh.
    tx: optimizer (default: Adam at train_cfg.learning_rate).

    batch: {"obs", "goal": uint8 [B,H,W,3], "action": f32 [B,2], "distance": f32 [B]}, B global.
    beta: f32 [] traced (sweeping it does not recompile). The input state is donated.
    metrics: dict of f32 [] (see losses.recon_loss) plus grad_norm, replicated.
    """
    tx = tx or make_optimizer(train_cfg)

    kl_warmup = max(int(train_cfg.kl_warmup_steps), 0)
    variance_warmup = max(int(train_cfg.variance_warmup_steps), 0)
    jitter_cfg = photometric_config(train_cfg)

    def step(state: TrainState, batch, beta):
        key = jax.random.fold_in(state.rng, state.step)
        if jitter_cfg.share > 0:  # static: with the default 0 the step is the paper's, unchanged
            batch = photometric.jitter_pair(jax.random.fold_in(key, 1), batch, jitter_cfg)
        # Warm-ups are functions of the step counter in the state, so a resumed run continues
        # the same schedule.
        if kl_warmup:
            beta = beta * jnp.minimum(1.0, (state.step + 1).astype(jnp.float32) / kl_warmup)
        fit_std = state.step >= variance_warmup

        # copy=True: fresh Variables at this trace level, so train-mode BatchNorm may update them.
        def loss_fn(params, batch_stats):
            model = nnx.merge(state.graphdef, params, batch_stats, copy=True)
            loss, metrics = losses.recon_loss(
                model, batch, key, beta, fit_std, train_cfg.kl_free_nats, train_cfg.action_weight
            )
            return loss, (metrics, nnx.state(model, nnx.BatchStat))

        grads, (metrics, batch_stats) = jax.grad(loss_fn, has_aux=True)(
            state.params, state.batch_stats
        )
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        new_state = dataclasses.replace(
            state,
            params=optax.apply_updates(state.params, updates),
            batch_stats=batch_stats,
            opt_state=opt_state,
            step=state.step + 1,
        )
        metrics = dict(metrics, grad_norm=optax.global_norm(grads), beta=jnp.float32(beta))
        return new_state, metrics

    if mesh is None:
        return jax.jit(step, donate_argnums=0)
    repl = replicated(mesh)
    return jax.jit(step, donate_argnums=0, out_shardings=(repl, repl))


# One jitted function per (learning rate, warm-ups, mesh): repeated train() calls in one process
# (resume, tests, sweeps) reuse the compiled step instead of tracing and compiling a fresh closure.
_STEP_CACHE: dict = {}


def cached_steps(train_cfg: TrainConfig, mesh: Mesh | None = None):
    """(make_train_step, make_eval_step) for this learning rate, warm-ups, loss weights and
    mesh, built once."""
    key = (
        train_cfg.learning_rate,
        train_cfg.kl_warmup_steps,
        train_cfg.variance_warmup_steps,
        train_cfg.kl_free_nats,
        train_cfg.action_weight,
        photometric_config(train_cfg),
        mesh,
    )
    if key not in _STEP_CACHE:
        _STEP_CACHE[key] = (make_train_step(train_cfg, mesh), make_eval_step(mesh))
    return _STEP_CACHE[key]


def make_eval_step(mesh: Mesh | None = None):
    """Returns jitted `eval_step(state, batch, beta) -> metrics` with BatchNorm in eval mode.

    The latent is the encoder mean (no sampling noise), so validation is deterministic. The
    objective is Eq. 2 as written, at the full beta, unit action weight, no free nats and the
    learned variance throughout: a fixed yardstick, so validation values compare across steps
    and across runs with different warm-ups and weights (the train step's "loss" follows those
    schedules and is not the same number).
    """

    def eval_step(state: TrainState, batch, beta):
        model = nnx.merge(state.graphdef, state.params, state.batch_stats)
        model.eval()  # running averages; changes only the traced copy's static flags
        enc_mean, enc_log_std = model.encode(batch["obs"], batch["goal"])
        kl = (
            losses.kl_to_standard_normal(enc_mean, enc_log_std)
            if model.cfg.bottleneck
            else jnp.zeros(enc_mean.shape[:1])
        )
        dec_mean, dec_log_std = model.decode(enc_mean, batch["obs"])
        y = losses.labels(model.cfg, batch["action"], batch["distance"])
        weight = losses.target_weights(batch, y)
        nll = losses.gaussian_nll(y, dec_mean, dec_log_std, weight)
        return {
            "loss": jnp.mean(nll + beta * kl),
            "nll": jnp.mean(nll),
            "kl": jnp.mean(kl),
            **losses.distance_metrics(model.cfg, dec_mean, y, weight),
            "action_mae": losses.action_mae(dec_mean, y, weight),
        }

    if mesh is None:
        return jax.jit(eval_step)
    return jax.jit(eval_step, out_shardings=replicated(mesh))
