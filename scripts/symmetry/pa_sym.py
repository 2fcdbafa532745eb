#!/usr/bin/env python3
"""A trained model's part accuracy up to the indistinguishable turns of each object: the
measure under which the oracle of ``pa_ceiling.py`` scores 100 %.

    python scripts/symmetry/pa_sym.py RUN SPLIT OUT.json [KEY=VALUE ...]

(``KEY=VALUE`` overrides the run's config, as ``bin/eval --set``: e.g.
``model.refine_iters=10 model.refine_consensus=True`` scores the refined poses.)

For every object, the candidate turns of ``pa_ceiling.py`` (about z by multiples of 10
degrees, with and without a half turn about x) that map the GT-assembled object onto itself
(cut faces left out) are equally likely ground truths. ``pa_sym`` scores the whole
prediction turned by the best of them (one turn per object: ``(s R_i, s t_i)`` for every
part), so it counts a model right whenever its assembly is one of the answers no model can
tell apart; ``pa`` is the paper's protocol (``bin/eval``'s PA, identity turn only).
"""
import collections
import functools
import json
import sys

import jax
import jax.numpy as jnp
import numpy as np

import jax_assembly as ja
from jax_assembly.config import override
from jax_assembly.geometry import apply_pose, masked_mean
from jax_assembly.metrics import part_correct
from jax_assembly.model import forward
from jax_assembly.train import load_checkpoint
from jax_assembly.train.data import open_split

# jax.jit with the XLA options of ja.assemble's own compilation (the public ja.compiler_options)
jit = functools.partial(jax.jit, compiler_options=ja.compiler_options())

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from pa_ceiling import S, indistinguishable  # noqa: E402


@functools.partial(jit, static_argnames="config")
def _scores(params, points, mask, rot_gt, trans_gt, config):
    out = forward(params, points, mask, config.model)
    ok_SxB = indistinguishable(apply_pose(rot_gt, trans_gt, points), mask)

    def turned_pa(s):  # the whole predicted assembly turned by s about the origin: (s R_i, s t_i)
        correct = part_correct(points, s @ out["rot"], out["trans"] @ s.T, rot_gt, trans_gt)
        return masked_mean(correct, mask, axis=-1)                                         # B

    pa_SxB = jax.lax.map(turned_pa, S)
    best = jnp.where(ok_SxB, pa_SxB, -1.0)
    return pa_SxB[0], best.max(0), jnp.argmax(best, 0), ok_SxB.sum(0)


def main(run, split, out, *assignments):
    params, config = load_checkpoint(run)
    if assignments:
        config = override(config, list(assignments))
    ds = open_split(config.data, split, seed=12345, rotation=config.data.eval_rotation)
    bs = config.data.eval_batch_size if config.data.max_parts <= 2 else 2
    pa, pa_sym, turn, n_ok, cats = [], [], [], [], []
    for b in ds.batches(bs, 0, drop_last=False):
        keep = np.asarray(b["mask"]).any(1)
        r = _scores(params, jnp.asarray(b["points"]), jnp.asarray(b["mask"]), jnp.asarray(b["rot"]),
                    jnp.asarray(b["trans"]), config)
        for lst, x in zip((pa, pa_sym, turn, n_ok), r):
            lst += list(np.asarray(x)[keep])
        cats += [str(c) for c in np.asarray(b["category"])[keep]]
    pa, pa_sym, turn, n_ok, cats = map(np.asarray, (pa, pa_sym, turn, n_ok, cats))
    res = {"run": run, "split": split, "overrides": list(assignments), "objects": int(len(cats)), "candidate_turns": int(S.shape[0]),
           "pa": float(pa.mean()), "pa_sym": float(pa_sym.mean()),
           "identity_best": float(np.mean(turn == 0)), "by_category": {}}
    print(f"{run} on {split} ({len(cats)} objects): PA {100 * pa.mean():.2f} %, "
          f"up to the indistinguishable turns {100 * pa_sym.mean():.2f} %")
    by = collections.defaultdict(list)
    for i, c in enumerate(cats):
        by[c].append(i)
    for c, idx in sorted(by.items()):
        res["by_category"][c] = {"objects": len(idx), "pa": float(pa[idx].mean()), "pa_sym": float(pa_sym[idx].mean()),
                                 "median_indistinguishable_turns": float(np.median(n_ok[idx]))}
        print(f"  {c:10s} PA {100 * pa[idx].mean():5.1f} %  up to its turns {100 * pa_sym[idx].mean():5.1f} %  "
              f"(median {np.median(n_ok[idx]):.0f} turns)")
    with open(out, "w") as f:
        json.dump(res, f, indent=1, sort_keys=True)
    print(f"wrote {out}")


if __name__ == "__main__":
    if sys.argv[1:2] in (["-h"], ["--help"]):
        print(__doc__)
        raise SystemExit(0)
    main(*sys.argv[1:])
