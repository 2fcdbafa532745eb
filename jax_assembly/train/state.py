"""The train state (one pytree) and the two optax optimisers."""
from __future__ import annotations

from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import optax

from ..config import Config
from ..model import init_params

__all__ = ["TrainState", "make_schedule", "make_optimizers", "create_state"]


@flax.struct.dataclass
class TrainState:
    """Everything a training run needs to continue bit-for-bit.

    ``params = {"gen": ..., "disc": ...}``; ``opt_gen`` / ``opt_disc`` are the two
    optimisers' states (the optimisers themselves are rebuilt from the config).
    With ``model.norm="batch"``, ``params["stats"]`` holds the batch norms' running averages
    (updated by the train step, trained by neither optimiser); the other norms are stateless.
    """

    step: jnp.ndarray
    params: Any
    opt_gen: Any
    opt_disc: Any
    rng: jnp.ndarray


def make_schedule(lr, config: Config):
    t = config.train
    if t.schedule == "constant":
        sched = optax.constant_schedule(lr)
    elif t.schedule == "cosine":
        sched = optax.cosine_decay_schedule(lr, max(t.steps - t.warmup_steps, 1), alpha=t.final_lr_fraction)
    else:
        raise ValueError(f"unknown train.schedule {t.schedule!r}; expected 'constant' or 'cosine'")
    if t.warmup_steps:
        sched = optax.join_schedules([optax.linear_schedule(0.0, lr, t.warmup_steps), sched], [t.warmup_steps])
    return sched


def _adam(lr, config):
    parts = []
    if config.train.clip_norm:
        parts.append(optax.clip_by_global_norm(config.train.clip_norm))
    parts.append(optax.adam(make_schedule(lr, config)))
    return optax.chain(*parts)


def make_optimizers(config: Config):
    """``(tx_gen, tx_disc)``: separate Adam optimisers (optional cosine schedule,
    warm-up and global-norm clipping) for the generator and the discriminator."""
    return _adam(config.train.lr, config), _adam(config.train.disc_lr, config)


def create_state(key, config: Config) -> TrainState:
    k_init, k_rng = jax.random.split(key)
    params = init_params(k_init, config)
    tx_gen, tx_disc = make_optimizers(config)
    return TrainState(
        step=jnp.zeros((), jnp.int32),
        params=params,
        opt_gen=tx_gen.init(params["gen"]),
        opt_disc=tx_disc.init(params["disc"]),
        rng=k_rng,
    )
