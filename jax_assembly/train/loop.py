"""The training loop: resume, jitted steps, logging, evaluation, checkpoints.

Resume order (what a restarted run does, in this order):

1. read ``<workdir>/checkpoints``; if a checkpoint exists, restore the whole
   train state from the newest one (params, both optimiser states, step, rng);
2. drop ``metrics.jsonl`` records newer than that step (they came from steps
   that will be recomputed);
3. continue the batch stream at that step: batches are a pure function of
   ``(seed, step)``, so the resumed run sees exactly the batches, and computes
   exactly the losses, of an uninterrupted one.

Only when there is nothing to resume does ``train.init_from`` apply (a warm start):
the parameters come from that checkpoint (a run dir, a step dir or a shipped name; see
:func:`warm_start`), the optimisers, step and rng start fresh.

``Ctrl-C`` saves a checkpoint of the last completed step before exiting.
"""
from __future__ import annotations

import json
import math
import os
import sys
import time
from typing import Callable, Iterable, Iterator, Optional, Protocol

import jax
import jax.numpy as jnp
import numpy as np

from ..config import Config, to_dict
from .checkpoint import Checkpointer, load_checkpoint, resolve_checkpoint_dir
from .evaluate import evaluate, format_table, summarize, summary_json
from .state import TrainState, create_state, make_optimizers
from ..batch import arrays as batch_arrays
from .step import make_train_step

__all__ = ["BatchSource", "ArrayBatchSource", "make_mesh", "shard_batch", "train", "warm_start", "NonFiniteLossError"]


class NonFiniteLossError(FloatingPointError):
    """A loss term became NaN or Inf; the message names it."""


class BatchSource(Protocol):
    """What :func:`train` consumes: a deterministic stream of batches by global step."""

    def iterate(self, start_step: int) -> Iterator[dict]:
        """Batches for steps ``start_step, start_step + 1, ...`` (forever)."""


class ArrayBatchSource:
    """Batches drawn from fixed in-memory arrays (tests, tiny experiments).

    ``arrays`` maps batch keys to arrays with a leading sample axis; each epoch is
    a permutation seeded by ``(seed, epoch)``.
    """

    def __init__(self, arrays: dict, batch_size: int, seed: int = 0):
        self.arrays = {k: np.asarray(v) for k, v in arrays.items()}
        self.n = len(next(iter(self.arrays.values())))
        if batch_size > self.n:
            raise ValueError(f"batch_size {batch_size} > {self.n} samples")
        self.batch_size, self.seed = batch_size, seed
        self.steps_per_epoch = self.n // batch_size

    def iterate(self, start_step: int):
        step = start_step
        while True:
            epoch, i = divmod(step, self.steps_per_epoch)
            perm = np.random.default_rng([self.seed, epoch]).permutation(self.n)
            idx = perm[i * self.batch_size:(i + 1) * self.batch_size]
            yield {k: v[idx] for k, v in self.arrays.items()}
            step += 1


def make_mesh(devices=None):
    """A 1-D ``("data",)`` mesh over all (or the given) devices."""
    from jax.sharding import Mesh
    devices = np.asarray(devices if devices is not None else jax.devices())
    return Mesh(devices, ("data",))


def shard_batch(batch: dict, mesh=None):
    """``device_put`` the numeric batch entries, split over ``mesh``'s data axis if given."""
    arrays = batch_arrays(batch)
    if mesh is None:
        return jax.device_put(arrays)
    from jax.sharding import NamedSharding, PartitionSpec as P
    n = mesh.devices.size
    b = arrays["points"].shape[0]
    if b % n:
        raise ValueError(f"batch size {b} is not divisible by the {n} devices of the mesh")
    return jax.device_put(arrays, NamedSharding(mesh, P("data")))


def _replicate(state, mesh):
    if mesh is None:
        return state
    from jax.sharding import NamedSharding, PartitionSpec as P
    return jax.device_put(state, NamedSharding(mesh, P()))


def _truncate_log(path, step):
    if not os.path.exists(path):
        return
    with open(path) as f:
        keep = [ln for ln in f if ln.strip() and json.loads(ln).get("step", 0) <= step]
    with open(path, "w") as f:
        f.writelines(keep)


def _check_finite(metrics, step):
    bad = [k for k, v in metrics.items() if not math.isfinite(float(v))]
    if bad:
        raise NonFiniteLossError(
            f"non-finite value at step {step}: " + ", ".join(f"{k}={float(metrics[k])}" for k in bad)
            + ". The newest checkpoint predates this step; lower train.lr or set train.clip_norm.")


class _Progress:
    """A tqdm bar if available and wanted, else periodic plain lines."""

    def __init__(self, total, initial, enabled, log):
        self.bar = None
        self.log = log
        self.total, self.t0, self.initial = total, time.time(), initial
        if enabled:
            try:
                from tqdm import tqdm
                self.bar = tqdm(total=total, initial=initial, dynamic_ncols=True, file=sys.stderr, desc="train")
            except ImportError:
                pass

    def update(self, step, loss):
        if self.bar is not None:
            self.bar.update(1)
            self.bar.set_postfix(loss=f"{loss:.4f}")

    def close(self):
        if self.bar is not None:
            self.bar.close()


def _leaf_shapes(tree):
    """``{path: (shape, dtype)}`` of a parameter tree."""
    return {jax.tree_util.keystr(path): (tuple(np.shape(a)), np.dtype(a.dtype).name)
            for path, a in jax.tree_util.tree_flatten_with_path(tree)[0]}


def warm_start(state: TrainState, source: str, config: Config) -> TrainState:
    """``state`` with its parameters taken from the checkpoint ``source`` (fresh optimiser
    states for them; step and rng as in ``state``).

    The generator's parameters must match ``config``'s model exactly (same tree, shapes and
    dtypes), otherwise a ValueError names the first difference. With ``train.init_partial``
    the model may have parameters the checkpoint lacks (a head added to a trained model):
    those keep their initialisation; every parameter the checkpoint has must still be in the
    model with the same shape and dtype. The discriminator's are taken when the checkpoint
    holds a matching set and kept as initialised otherwise (shipped checkpoints are
    inference-only).
    """
    params, _ = load_checkpoint(source)
    if params.get("gen") is None:
        raise ValueError(f"train.init_from={source!r} holds no generator parameters")
    new = dict(state.params)
    for part in ("gen", "disc"):
        got = params.get(part)
        if got is None or not jax.tree_util.tree_leaves(state.params[part]):
            continue
        want, have = _leaf_shapes(state.params[part]), _leaf_shapes(got)
        partial = part == "gen" and config.train.init_partial
        if partial:
            bad = sorted(k for k in have if want.get(k) != have[k])
        else:
            bad = sorted(k for k in want.keys() | have.keys() if want.get(k) != have.get(k))
        if bad:
            if part == "disc":
                continue
            path = bad[0]
            hint = ("every parameter of the checkpoint must be in the model with the same shape"
                    if partial else "warm starts need the same architecture (train.init_partial=True "
                    "keeps the initialisation of parameters the checkpoint lacks)")
            raise ValueError(f"train.init_from={source!r}: its generator does not match this config's model "
                             f"({path} is {have.get(path, 'missing')} there, {want.get(path, 'missing')} here); "
                             f"{hint}")
        flat = {jax.tree_util.keystr(p): a for p, a in jax.tree_util.tree_flatten_with_path(got)[0]}
        new[part] = jax.tree_util.tree_map_with_path(
            lambda p, a: jnp.asarray(flat[jax.tree_util.keystr(p)], a.dtype) if jax.tree_util.keystr(p) in flat else a,
            state.params[part])
    tx_gen, tx_disc = make_optimizers(config)
    return state.replace(params=new, opt_gen=tx_gen.init(new["gen"]), opt_disc=tx_disc.init(new["disc"]))


def fresh_parameters(state: TrainState, source: str) -> list:
    """Paths of the generator parameters in ``state`` that the checkpoint ``source`` lacks
    (what a partial warm start leaves initialised)."""
    params, _ = load_checkpoint(source)
    have = _leaf_shapes(params.get("gen") or {})
    return sorted(k for k in _leaf_shapes(state.params["gen"]) if k not in have)


def train(
    config: Config,
    workdir: str,
    batch_source: BatchSource,
    val_batches: Optional[Callable[[], Iterable[dict]]] = None,
    *,
    log: Callable[[str], None] = print,
    progress: bool = True,
    stop_at: Optional[int] = None,
    mesh="auto",
) -> TrainState:
    """Train (or resume) a run in ``workdir`` for ``config.train.steps`` steps.

    ``val_batches()`` gives the validation batches for periodic and final
    evaluation (best-PA checkpointing needs it). ``stop_at`` ends the run early
    at that step, as an interruption would (used to test resuming). With
    ``mesh="auto"`` the batch is sharded over all devices when there are several.
    """
    t = config.train
    if config.model.object_pose:
        raise ValueError("model.object_pose is an inference stage and is not trained here: train the object "
                         "model on whole objects (data.whole_object=True, e.g. --config mating_object) and join it "
                         "to the first stage with jax_assembly.train.attach_object_pose (scripts/together/attach_object_pose.py)")
    os.makedirs(workdir, exist_ok=True)
    with open(os.path.join(workdir, "config.json"), "w") as f:
        json.dump(to_dict(config), f, indent=2, sort_keys=True)
    metrics_path = os.path.join(workdir, "metrics.jsonl")
    if mesh == "auto":
        mesh = make_mesh() if len(jax.devices()) > 1 else None

    state = create_state(jax.random.PRNGKey(t.seed), config)
    ckpt = Checkpointer(workdir, config, keep=t.keep_checkpoints)
    restored = ckpt.restore_latest(state)
    if restored is not None:
        state = restored
        log(f"resumed from step {int(state.step)} ({ckpt.latest.directory})")
        _truncate_log(metrics_path, int(state.step))
    elif t.init_from:
        fresh = fresh_parameters(state, t.init_from) if t.init_partial else []
        state = warm_start(state, t.init_from, config)
        log(f"initialised the parameters from {resolve_checkpoint_dir(t.init_from)} (train.init_from)"
            + (f"; {len(fresh)} kept their initialisation (train.init_partial): {', '.join(fresh)}" if fresh else ""))
    start = int(state.step)
    state = _replicate(state, mesh)
    step_fn = make_train_step(config, mesh)
    end = t.steps if stop_at is None else min(stop_at, t.steps)

    def run_eval(state, step):
        if val_batches is None:
            return None
        t_eval = time.time()
        summary = summarize(evaluate(state.params, config, val_batches()))
        rec = {"step": step, "split": "val", "eval_split": config.data.eval_split, "time": time.time() - t_eval, **summary["overall"]}  # eval seconds
        with open(metrics_path, "a") as f:
            f.write(json.dumps(rec) + "\n")
        ckpt.save_best(state, summary["overall"])
        o = summary["overall"]
        log(f"step {step}: {config.data.eval_split} PA {100 * o['pa']:.1f}%  RMSE(R) {o['rmse_r']:.1f} deg  "
            f"GD {o['gd']:.3f}  RMSE(T) {100 * o['rmse_t']:.2f}e-2  CD {1000 * o['cd']:.2f}e-3")
        return summary

    bar = _Progress(end, start, progress, log)
    window, t_window = [], time.time()
    step = start
    summary = None
    try:
        batches = batch_source.iterate(start)
        while step < end:
            batch = shard_batch(next(batches), mesh)
            t0 = time.time()
            state, metrics = step_fn(state, batch)
            metrics = jax.device_get(metrics)
            if step == start:
                log(f"first step (compile + run) took {time.time() - t0:.1f} s")
            step += 1
            _check_finite(metrics, step)
            window.append(metrics)
            bar.update(step, float(metrics["loss"]))
            if step % t.log_every == 0 or step == end:
                rec = {"step": step, "split": "train", "time": time.time() - t_window,
                       **{k: float(np.mean([m[k] for m in window])) for k in window[0]}}
                with open(metrics_path, "a") as f:
                    f.write(json.dumps(rec) + "\n")
                window, t_window = [], time.time()
            if t.eval_every and step % t.eval_every == 0 and step < end:
                t_eval = time.time()
                run_eval(state, step)
                t_window += time.time() - t_eval  # train records count training time only
            if t.ckpt_every and step % t.ckpt_every == 0:
                ckpt.save(state)
        ckpt.save(state)
        if step == t.steps:
            summary = run_eval(state, step)
    except KeyboardInterrupt:
        try:
            ckpt.save(state)
            log(f"interrupted: saved a checkpoint at step {int(state.step)}")
        except Exception:  # the interrupted step had already consumed (donated) the state
            log(f"interrupted mid-step: the newest checkpoint is step {ckpt.latest_step()}")
        raise
    finally:
        bar.close()
        ckpt.close()
    if summary is not None:
        with open(os.path.join(workdir, "results.json"), "w") as f:
            f.write(summary_json(summary))
        log(format_table(summary, title=f"{config.name}: validation after {step} steps"))
    return state
