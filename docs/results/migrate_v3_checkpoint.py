"""One-off, for docs/results/recipe/mating_v3_12k.*: the mating_v3 run's newest checkpoint
(written when a run without part correlation still carried the G projection in its
parameters and optimiser state) rewritten without it,
into a new work dir, so that the run can be resumed by the current code (which restores
the optimiser state into the structure the model builds now, and no longer builds that
projection without the correlation). No longer needed: ``Checkpointer.restore_latest`` now
drops stored entries the model does not build (``tests/test_train.py``); kept as the record of
how that run was made.

    python docs/results/migrate_v3_checkpoint.py runs/mating_v3 runs/mating_v3_12k 12000
"""
import dataclasses
import json
import os
import shutil
import sys

import jax

from jax_assembly.config import from_dict
from jax_assembly.train.checkpoint import Checkpointer
from jax_assembly.train.state import create_state, TrainState

src, dst, steps = sys.argv[1], sys.argv[2], int(sys.argv[3])
cfg = from_dict(json.load(open(os.path.join(src, "config.json"))))
cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, steps=steps))
old = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, corr=True))
state = Checkpointer(src, old).restore_latest(create_state(jax.random.PRNGKey(cfg.train.seed), old))

def prune(x):
    if isinstance(x, dict):
        return {k: prune(v) for k, v in x.items() if k != "g_proj"}
    if isinstance(x, tuple) and hasattr(x, "_fields"):
        return type(x)(*[prune(v) for v in x])
    if isinstance(x, (tuple, list)):
        return type(x)(prune(v) for v in x)
    return x

new = TrainState(step=state.step, params=prune(state.params), opt_gen=prune(state.opt_gen),
                 opt_disc=state.opt_disc, rng=state.rng)
ref = create_state(jax.random.PRNGKey(0), cfg)
assert jax.tree_util.tree_structure(ref) == jax.tree_util.tree_structure(new), "structure mismatch"
os.makedirs(dst, exist_ok=True)
shutil.copy(os.path.join(src, "metrics.jsonl"), os.path.join(dst, "metrics.jsonl"))
ck = Checkpointer(dst, cfg)
ck.save(new)
print("wrote step", int(new.step), "to", dst)
