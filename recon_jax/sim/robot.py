"""Scripted robot behaviours: the automated back-up manoeuvre of the paper's data collection.

After a collision (or getting stuck) the robot reverses for `reverse_steps` commands and then
turns in place for `turn_steps` commands, away in a random direction, before a new random-walk
trajectory starts (appendix "Self-Supervised Data Collection": "an automated backup maneuver
that drives the robot out of collision"). Pure and batched: state is a pytree of [N] arrays.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct


@dataclasses.dataclass(frozen=True)
class BackupConfig:
    """Reverse at reverse_speed (m/s, > 0) then turn at turn_rate (rad/s); durations in commands
    (defaults at 4 Hz: 1 s back, 1 s turn)."""

    reverse_steps: int = 4
    turn_steps: int = 4
    reverse_speed: float = 0.5
    turn_rate: float = 1.5

    @property
    def total_steps(self) -> int:
        return self.reverse_steps + self.turn_steps


@struct.dataclass
class BackupState:
    """remaining [N] int32: commands left in the manoeuvre (0 = inactive);
    turn_sign [N] float32: +1 turns left, -1 right."""

    remaining: jax.Array
    turn_sign: jax.Array


def backup_init(num_worlds: int) -> BackupState:
    return BackupState(jnp.zeros(num_worlds, jnp.int32), jnp.ones(num_worlds, jnp.float32))


def backup_trigger(
    bs: BackupState, trigger, keys, cfg: BackupConfig = BackupConfig()
) -> BackupState:
    """Start the manoeuvre where trigger [N] is True and none is running yet; keys [N] (one
    PRNG key per world, so a world's turn direction never depends on the batch) pick the turn."""
    start = trigger & (bs.remaining == 0)
    sign = jnp.where(jax.vmap(lambda k: jax.random.bernoulli(k, 0.5))(keys), 1.0, -1.0)
    return BackupState(
        remaining=jnp.where(start, cfg.total_steps, bs.remaining),
        turn_sign=jnp.where(start, sign, bs.turn_sign),
    )


def backup_action(bs: BackupState, cfg: BackupConfig = BackupConfig()):
    """(action [N,2], active [N] bool, next BackupState): the manoeuvre's command this step."""
    active = bs.remaining > 0
    reversing = bs.remaining > cfg.turn_steps
    v = jnp.where(reversing, -cfg.reverse_speed, 0.0)
    w = jnp.where(reversing, 0.0, cfg.turn_rate * bs.turn_sign)
    action = jnp.where(active[:, None], jnp.stack([v, w], -1), 0.0)
    return action, active, bs.replace(remaining=jnp.maximum(bs.remaining - 1, 0))
