#!/usr/bin/env python3
"""How much of the branch-hypotheses model's error is the choice among its hypotheses?

For a ``model.fa_branches="hypotheses"`` checkpoint on a split of two-part objects, scores
(with :func:`jax_assembly.metrics.object_metrics`) the poses chosen per part by

* ``score``: the highest branch score (the model's own prediction);
* ``oracle``: the hypothesis closest to the ground truth (GD + translation distance): an
  upper bound that no model without the answer reaches;
* ``contact``: of the ``D x D`` pairs of the two parts' hypotheses, the one whose assembled
  parts touch most: the fraction of each part's points within ``tau`` of the other part's,
  averaged over both (the cut faces of a correct assembly coincide), plus ``lam`` times
  the two parts' log-softmax scores. ``lam`` is read from the arguments.

    python scripts/hypothesis_selection.py runs/mating_hyp val docs/results/analysis/hypothesis_selection_mating_hyp_val.json
"""
import functools
import json
import sys

import jax
import jax.numpy as jnp
import numpy as np

from jax_assembly.geometry import apply_pose, geodesic_distance, nearest_sq_dists
from jax_assembly.metrics import object_metrics
from jax_assembly.model import forward
from jax_assembly.train import load_checkpoint
from jax_assembly.train.data import open_split

SHOWN = ("pa", "gd", "rmse_t", "pa_anchored")


def _pick(x, idx_BxP):
    return jnp.take_along_axis(x, idx_BxP.reshape(idx_BxP.shape + (1,) * (x.ndim - 2)), axis=2)[:, :, 0]


@functools.partial(jax.jit, static_argnames=("config", "taus", "lams"))
def score(params, pts, mask, rot_gt, trans_gt, config, taus, lams):
    out = forward(params, pts, mask, config.model)
    R, t, logits = out["rot_hyp"], out["trans_hyp"], out["branch_logits"]     # B x 2 x D ...
    B, P, D = logits.shape
    cost = geodesic_distance(R, rot_gt[:, :, None]) + jnp.linalg.norm(t - trans_gt[:, :, None], axis=-1)
    choices = {"score": jnp.argmax(logits, -1), "oracle": jnp.argmin(cost, -1)}
    posed = apply_pose(R, t, pts[:, :, None])                                   # B x 2 x D x N x 3
    a = posed[:, 0][:, :, None]                                                 # B x D x 1 x N x 3
    b = posed[:, 1][:, None, :]                                                 # B x 1 x D x N x 3
    a, b = jnp.broadcast_arrays(a, b)
    d_ab = nearest_sq_dists(a, b)                                               # B x D x D x N
    d_ba = nearest_sq_dists(b, a)
    logp = jax.nn.log_softmax(logits, -1)
    pair_logp = logp[:, 0][:, :, None] + logp[:, 1][:, None, :]                 # B x D x D
    for tau in taus:
        contact = 0.5 * (jnp.mean(d_ab < tau ** 2, -1) + jnp.mean(d_ba < tau ** 2, -1))
        for lam in lams:
            best = jnp.argmax((contact + lam * pair_logp).reshape(B, -1), -1)
            choices[f"contact_tau{tau}_lam{lam}"] = jnp.stack([best // D, best % D], -1)
    return {name: object_metrics(pts, mask, _pick(R, c), _pick(t, c), rot_gt, trans_gt) for name, c in choices.items()}


def main(checkpoint, split="val", out=None, taus=(0.03, 0.05), lams=(0.0, 0.02, 0.1)):
    params, config = load_checkpoint(checkpoint)
    if config.model.fa_branches != "hypotheses" or config.data.max_parts != 2:
        raise SystemExit("needs a two-part model.fa_branches='hypotheses' checkpoint")
    ds = open_split(config.data, split)
    values = {}
    for b in ds.batches(8, 0, shuffle=False, drop_last=False):
        m = score(params, *(jnp.asarray(b[k]) for k in ("points", "mask", "rot", "trans")), config=config,
                  taus=tuple(taus), lams=tuple(lams))
        for name, ms in m.items():
            for k in SHOWN:
                values.setdefault(name, {}).setdefault(k, []).extend(np.asarray(ms[k]).tolist())
    table = {name: {k: float(np.mean(v)) for k, v in ms.items()} for name, ms in values.items()}
    print(f"{checkpoint} {split}: {len(values['score']['pa'])} objects")
    for name, ms in table.items():
        print(f"{name:28s} " + " ".join(f"{k} {100 * v:6.2f}" if k != "gd" else f"gd {v:.3f}" for k, v in ms.items()))
    if out:
        with open(out, "w") as f:
            json.dump({"checkpoint": checkpoint, "split": split, "metrics": table}, f, indent=2, sort_keys=True)


if __name__ == "__main__":
    if sys.argv[1:2] in (["-h"], ["--help"]):
        print(__doc__)
        raise SystemExit(0)
    a = sys.argv[1:]
    main(a[0], a[1] if len(a) > 1 else "val", a[2] if len(a) > 2 else None)
