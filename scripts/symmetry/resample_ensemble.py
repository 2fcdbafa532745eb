#!/usr/bin/env python3
"""Does combining the poses predicted for several independent samplings of each part help?

Each part of a split is sampled with ``K x N`` points (one draw, one random pose); the points
are dealt at random into ``K`` views of ``N`` points, the model poses every view, and the ``K``
poses of a part are combined into one, by

* ``view0``: the first view's pose alone (what ``bin/eval`` scores; the baseline);
* ``medoid``: the view whose rotation has the smallest summed geodesic distance to the other
  views' (and that view's translation): it picks a mode, so two views that disagree by a
  turn of a symmetric part are not averaged into a pose between them;
* ``mean``: the chordal mean of the rotations (the nearest rotation to their sum) and the
  mean translation;
* ``dense``: one forward pass on all ``K x N`` points (the model was trained at ``N``).

All are scored with :func:`jax_assembly.metrics.object_metrics` on the first view's points,
so the comparison is paired (same objects, poses and points).

    python scripts/symmetry/resample_ensemble.py mating val 4 docs/results/analysis/resample_ensemble_mating_val.json
"""
import dataclasses
import functools
import json
import sys

import jax
import jax.numpy as jnp
import numpy as np

from jax_assembly.geometry import geodesic_distance, nearest_rotation
from jax_assembly.metrics import object_metrics
from jax_assembly.model import forward
from jax_assembly.train import load_checkpoint
from jax_assembly.train.data import open_split

SHOWN = ("pa", "gd", "rmse_t", "pa_anchored", "gd_anchored")


@functools.partial(jax.jit, static_argnames=("config", "K"))
def score(params, pts_BxPxKNx3, mask_BxP, rot_gt, trans_gt, perm_KN, config, K):
    B, P, KN, _ = pts_BxPxKNx3.shape
    N = KN // K
    views_KxBxPxNx3 = jnp.moveaxis(pts_BxPxKNx3[:, :, perm_KN].reshape(B, P, K, N, 3), 2, 0)
    pose = jax.vmap(lambda v: forward(params, v, mask_BxP, config.model))
    out = pose(views_KxBxPxNx3)
    R_K, t_K = out["rot"], out["trans"]                                   # K x B x P x 3 x 3, K x B x P x 3
    d_KxK = geodesic_distance(R_K[:, None], R_K[None, :])                 # K x K x B x P
    medoid_BxP = jnp.argmin(d_KxK.sum(1), axis=0)
    R_med = jnp.take_along_axis(R_K, medoid_BxP[None, :, :, None, None], axis=0)[0]
    t_med = jnp.take_along_axis(t_K, medoid_BxP[None, :, :, None], axis=0)[0]
    R_mean = nearest_rotation(R_K.sum(0))
    t_mean = t_K.mean(0)
    dense = forward(params, pts_BxPxKNx3, mask_BxP, config.model)
    pts0 = views_KxBxPxNx3[0]
    preds = {"view0": (R_K[0], t_K[0]), "medoid": (R_med, t_med), "mean": (R_mean, t_mean),
             "dense": (dense["rot"], dense["trans"])}
    return {name: object_metrics(pts0, mask_BxP, R, t, rot_gt, trans_gt) for name, (R, t) in preds.items()}


def main(checkpoint="mating", split="val", K=4, out=None, batch=8):
    params, config = load_checkpoint(checkpoint)
    N = config.data.num_points
    dcfg = dataclasses.replace(config.data, num_points=K * N)
    ds = open_split(dcfg, split)
    perm = jnp.asarray(np.random.default_rng(0).permutation(K * N))
    values = {}
    for b in ds.batches(batch, 0, shuffle=False, drop_last=False):
        m = score(params, *(jnp.asarray(b[k]) for k in ("points", "mask", "rot", "trans")), perm,
                  config=config, K=K)
        for name, ms in m.items():
            for k in SHOWN:
                values.setdefault(name, {}).setdefault(k, []).extend(np.asarray(ms[k]).tolist())
    table = {name: {k: float(np.mean(v)) for k, v in ms.items()} for name, ms in values.items()}
    n = len(values["view0"]["pa"])
    result = {"checkpoint": checkpoint, "split": split, "views": K, "points_per_view": N, "objects": n,
              "metrics": table}
    print(f"{checkpoint} {split}: {n} objects, {K} views of {N} points")
    print(f"{'combination':12s} " + " ".join(f"{k:>12s}" for k in SHOWN))
    for name, ms in table.items():
        print(f"{name:12s} " + " ".join(f"{100 * ms[k]:12.2f}" if k.startswith(("pa", "rmse_t")) else f"{ms[k]:12.3f}"
                                        for k in SHOWN))
    if out:
        with open(out, "w") as f:
            json.dump(result, f, indent=2, sort_keys=True)
    return result


if __name__ == "__main__":
    if sys.argv[1:2] in (["-h"], ["--help"]):
        print(__doc__)
        raise SystemExit(0)
    a = sys.argv[1:]
    main(a[0] if a else "mating", a[1] if len(a) > 1 else "val", int(a[2]) if len(a) > 2 else 4,
         a[3] if len(a) > 3 else None)
