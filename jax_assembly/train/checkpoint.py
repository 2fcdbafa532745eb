"""Orbax checkpoints: latest-N for resuming, best-by-validation-PA, and loading for inference.

Layout of a work directory::

    <workdir>/checkpoints/<step>/{params,opt,config,meta}   latest checkpoints (auto-resume)
    <workdir>/best/<step>/{params,opt,config,meta}          best validation part accuracy

Each checkpoint holds the parameters, the optimiser states / step / rng, the
resolved config as JSON, and metadata (e.g. validation metrics). Loading for
inference needs only ``params`` and ``config``: :func:`load_checkpoint` rebuilds
the parameter structure from the stored config, so no training code path or
config file is needed.
"""
from __future__ import annotations

import json
import os
from typing import Optional

import jax
import numpy as np
import orbax.checkpoint as ocp

from ..config import Config, from_dict, to_dict
from ..model import init_params
from .state import TrainState

__all__ = ["Checkpointer", "load_checkpoint", "resolve_checkpoint_dir", "save_params"]

_ITEMS = ("params", "opt", "config", "meta")


def _opt_tree(state: TrainState):
    return {"opt_gen": state.opt_gen, "opt_disc": state.opt_disc, "step": state.step, "rng": state.rng}


def _best_score(m):
    """Validation PA; ties (e.g. PA 0 early in training) go to the lower chamfer distance."""
    return float(m["pa"]) - 1e-3 * float(m.get("cd", 0.0))


def _manager(directory, max_to_keep, best=False):
    opts = ocp.CheckpointManagerOptions(
        max_to_keep=max_to_keep,
        best_fn=_best_score if best else None,
        best_mode="max",
        keep_checkpoints_without_metrics=not best,
        create=True,
        enable_async_checkpointing=False,
    )
    return ocp.CheckpointManager(os.path.abspath(directory), options=opts, item_names=_ITEMS)


class Checkpointer:
    """Saves and restores a run's :class:`TrainState`; see the module docstring."""

    def __init__(self, workdir: str, config: Config, keep: int = 2):
        self.workdir = os.path.abspath(workdir)
        self.config = config
        self.latest = _manager(os.path.join(self.workdir, "checkpoints"), keep)
        self.best = _manager(os.path.join(self.workdir, "best"), 1, best=True)

    def _args(self, state, meta):
        return ocp.args.Composite(
            params=ocp.args.StandardSave(state.params),
            opt=ocp.args.StandardSave(_opt_tree(state)),
            config=ocp.args.JsonSave(to_dict(self.config)),
            meta=ocp.args.JsonSave(meta or {}),
        )

    def save(self, state: TrainState, meta: Optional[dict] = None):
        step = int(state.step)
        if step in self.latest.all_steps():
            return
        self.latest.save(step, args=self._args(state, meta), force=True)
        self.latest.wait_until_finished()

    def save_best(self, state: TrainState, metrics: dict):
        """Keep this state if its validation ``metrics`` (``pa``, and ``cd`` for ties) are the best so far."""
        step = int(state.step)
        if step in self.best.all_steps():
            return
        score = {"pa": float(metrics["pa"]), "cd": float(metrics.get("cd", 0.0))}
        self.best.save(step, args=self._args(state, {"val": metrics}), metrics=score, force=True)
        self.best.wait_until_finished()

    def latest_step(self):
        return self.latest.latest_step()

    def restore_latest(self, template: TrainState) -> Optional[TrainState]:
        """The newest checkpoint restored into ``template``'s structure, or None if there is none."""
        step = self.latest.latest_step()
        if step is None:
            return None
        abstract = jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct, template)
        # a run saved before a module became optional may hold entries (in the parameters and
        # in both Adam moments) that the model no longer builds: restored, then dropped
        step_dir = os.path.join(self.latest.directory, str(step))
        targets = {name: _align(tree, _stored_tree(os.path.join(step_dir, name)))
                   for name, tree in (("params", abstract.params), ("opt", _opt_tree(abstract)))}
        got = self.latest.restore(step, args=ocp.args.Composite(
            params=ocp.args.StandardRestore(targets["params"]),
            opt=ocp.args.StandardRestore(targets["opt"]),
        ))
        params, opt = _prune_like(got["params"], abstract.params), _prune_like(got["opt"], _opt_tree(abstract))
        return TrainState(step=opt["step"], params=params, opt_gen=opt["opt_gen"],
                          opt_disc=opt["opt_disc"], rng=opt["rng"])

    def close(self):
        self.latest.close()
        self.best.close()


def _is_step_dir(path):
    return os.path.isdir(os.path.join(path, "params")) and os.path.isdir(os.path.join(path, "config"))


def resolve_checkpoint_dir(path: str) -> str:
    """A checkpoint step directory from: a step dir, a ``checkpoints``/``best`` dir
    (newest step), a work dir (its best checkpoint if any, else the newest), or the name of a
    checkpoint shipped with the package (``"mating"``)."""
    if not os.path.exists(os.path.expanduser(path)):
        from ..pretrained import pretrained_path  # a shipped name; FileNotFoundError lists them
        path = pretrained_path(path)
    path = os.path.abspath(os.path.expanduser(path))
    if _is_step_dir(path):
        return path

    def newest(d):
        steps = [int(s) for s in os.listdir(d) if s.isdigit() and _is_step_dir(os.path.join(d, s))] if os.path.isdir(d) else []
        return os.path.join(d, str(max(steps))) if steps else None

    for candidate in (newest(os.path.join(path, "best")), newest(os.path.join(path, "checkpoints")), newest(path)):
        if candidate:
            return candidate
    raise FileNotFoundError(f"{path} holds no checkpoint (expected <step>/params and <step>/config)")


def load_checkpoint(path: str):
    """``(params, config)`` from a checkpoint written by training (or a shipped one).

    ``path`` may be a work dir, a ``checkpoints``/``best`` dir, a step dir, or the
    name of a pretrained checkpoint shipped with the package.
    """
    step_dir = resolve_checkpoint_dir(path)
    with open(os.path.join(step_dir, "config", "metadata")) as f:
        config = from_dict(json.load(f))
    abstract = jax.eval_shape(lambda: init_params(jax.random.PRNGKey(0), config))
    stored_tree = _stored_tree(os.path.join(step_dir, "params"))
    # inference-only checkpoints may omit the decoder / discriminator; checkpoints written
    # before a module was made optional may hold parameters the model no longer builds
    # (e.g. the G projection of a run without part correlation): restored, then dropped
    target = _align(abstract, stored_tree)
    params = ocp.StandardCheckpointer().restore(os.path.join(step_dir, "params"), target)
    return _prune_like(params, abstract), config


def _stored_tree(item_dir):
    """The tree of array metadata orbax stored for one checkpoint item."""
    stored = ocp.StandardCheckpointer().metadata(item_dir)
    stored = getattr(stored, "item_metadata", stored)
    return getattr(stored, "tree", stored)


def _same_sequence(a, b):
    return isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)) and len(a) == len(b)


def _rebuild(like, items):
    """A sequence of ``like``'s type (tuple, list or named tuple such as an optax state) from ``items``."""
    items = list(items)
    if isinstance(like, tuple) and hasattr(like, "_fields"):
        return type(like)(*items)
    return type(like)(items)


def _prune_like(tree, like):
    """``tree`` restricted to the keys present in ``like`` (recursively, through dicts and the
    tuples / named tuples of optimiser states)."""
    if isinstance(tree, dict) and isinstance(like, dict):
        return {k: _prune_like(v, like[k]) for k, v in tree.items() if k in like}
    if _same_sequence(tree, like):
        return _rebuild(tree, (_prune_like(t, l) for t, l in zip(tree, like)))
    return tree


def _align(abstract, stored):
    """The restore target: ``abstract``'s entries that are stored, plus stored entries the
    model does not build (as shape/dtype structs from the stored metadata). Dicts are matched
    by key, tuples (stored as lists) by position, named tuples (optax states, stored as
    dicts) by field."""
    if isinstance(abstract, dict) and isinstance(stored, dict):
        out = {k: _align(v, stored[k]) for k, v in abstract.items() if k in stored}
        out.update({k: _from_metadata(v) for k, v in stored.items() if k not in abstract})
        return out
    if _same_sequence(abstract, stored):
        return _rebuild(abstract, (_align(a, s) for a, s in zip(abstract, stored)))
    if hasattr(abstract, "_fields") and isinstance(stored, dict) and set(abstract._fields) == set(stored):
        return _rebuild(abstract, (_align(getattr(abstract, f), stored[f]) for f in abstract._fields))
    return abstract


def _from_metadata(stored):
    if isinstance(stored, dict):
        return {k: _from_metadata(v) for k, v in stored.items()}
    return jax.ShapeDtypeStruct(tuple(stored.shape), stored.dtype)


def save_params(path: str, params, config: Config):
    """Write an inference-only checkpoint (``params`` + ``config``) readable by :func:`load_checkpoint`."""
    path = os.path.abspath(path)
    ckpt = ocp.Checkpointer(ocp.CompositeCheckpointHandler())
    ckpt.save(path, ocp.args.Composite(params=ocp.args.StandardSave(jax.tree_util.tree_map(np.asarray, params)),
                                       config=ocp.args.JsonSave(to_dict(config))), force=True)
