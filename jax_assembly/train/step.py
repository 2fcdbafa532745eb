"""Jitted update steps: generator, discriminator, and the alternating train step."""
from __future__ import annotations

import dataclasses
import functools

import jax
import optax

from .._jit import jit
from ..config import Config
from .objective import discriminator_loss, generator_loss
from .state import TrainState, make_optimizers, make_schedule

__all__ = ["gen_step", "disc_step", "train_step", "make_train_step", "eval_loss"]

def _adv_on(config):
    """The discriminator trains only when the generator uses it (``loss.adv > 0``). Its
    objective L_D has a single term, so it has no weight (Adam would cancel a constant
    scale anyway); ``train.disc_lr`` sets its step size."""
    return bool(config.model.adv and config.loss.adv > 0)


def gen_step(state: TrainState, batch, config: Config):
    """One generator update. Touches ``params["gen"]``, ``opt_gen``, ``rng`` only, and with
    ``model.norm="batch"`` ``params["stats"]`` (the running averages of this batch's forward pass)."""
    rng, key = jax.random.split(state.rng)
    tx_gen, _ = make_optimizers(config)

    def loss_fn(gen):
        return generator_loss({**state.params, "gen": gen}, batch, key, config)

    (total, (terms, aux)), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params["gen"])
    updates, opt_gen = tx_gen.update(grads, state.opt_gen, state.params["gen"])
    gen = optax.apply_updates(state.params["gen"], updates)
    metrics = {"loss": total, **{f"loss/{k}": v for k, v in terms.items()},
               "grad_norm": optax.global_norm(grads), "lr": make_schedule(config.train.lr, config)(state.step)}
    params = {**state.params, "gen": gen}
    if "stats" in aux:
        params["stats"] = aux["stats"]
    new = state.replace(params=params, opt_gen=opt_gen, rng=rng)
    return new, metrics, aux


def disc_step(state: TrainState, aux, config: Config):
    """One discriminator update on the assembled shapes of the generator step.
    Touches ``params["disc"]`` and ``opt_disc`` only."""
    _, tx_disc = make_optimizers(config)
    loss, grads = jax.value_and_grad(discriminator_loss)(
        state.params["disc"], aux["fake"], aux["real"], aux["valid"], config)
    updates, opt_disc = tx_disc.update(grads, state.opt_disc, state.params["disc"])
    disc = optax.apply_updates(state.params["disc"], updates)
    new = state.replace(params={**state.params, "disc": disc}, opt_disc=opt_disc)
    return new, {"loss/disc": loss}


def train_step(state: TrainState, batch, config: Config):
    """Generator update, then (when adversarial training is on) a discriminator update
    on the same step's assembled shapes; ``step`` increments once."""
    state, metrics, aux = gen_step(state, batch, config)
    if _adv_on(config):
        state, dm = disc_step(state, aux, config)
        metrics.update(dm)
    return state.replace(step=state.step + 1), metrics


_NOT_IN_STEP = dict(log_every=0, eval_every=0, eval_samples=0, ckpt_every=0, keep_checkpoints=0, prefetch=0,
                   init_from="", init_partial=False)
"""Train settings the update step does not read (logging, evaluation, checkpoints, warm start)."""


def make_train_step(config: Config, mesh=None):
    """The jitted train step, with the state's buffers donated (cached per config and
    mesh, so repeated runs in one process compile once; configs that differ only in
    logging, evaluation, checkpointing or warm start share one).

    With a ``jax.sharding.Mesh`` (axis ``"data"``), the batch is sharded over
    the mesh and the state replicated; XLA inserts the gradient all-reduce.
    """
    return _make_train_step(dataclasses.replace(config, train=dataclasses.replace(config.train, **_NOT_IN_STEP)), mesh)


@functools.lru_cache(maxsize=16)
def _make_train_step(config: Config, mesh):
    fn = functools.partial(train_step, config=config)
    if mesh is None:
        return jit(fn, donate_argnums=0)
    from jax.sharding import NamedSharding, PartitionSpec as P
    rep = NamedSharding(mesh, P())
    data = NamedSharding(mesh, P("data"))
    return jit(fn, donate_argnums=0, in_shardings=(rep, data), out_shardings=(rep, rep))


@functools.partial(jit, static_argnames="config")
def eval_loss(params, batch, key, config: Config):
    """Generator loss terms on a batch without updating anything (batch norms in eval mode)."""
    total, (terms, _) = generator_loss(params, batch, key, config, train=False)
    return {"loss": total, **{f"loss/{k}": v for k, v in terms.items()}}
