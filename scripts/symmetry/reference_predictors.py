#!/usr/bin/env python3
"""What the benchmark's metrics give to predictors that know part of the answer, on a preset's
test split: where a trained model's numbers stand between chance and the ground truth, and
how much of PA is rotation and how much translation.

* ``chance``: a uniformly random rotation and zero translation (every part at the centroid);
* ``zero_translation``: the GT rotation, zero translation;
* ``random_rotation``: a uniformly random rotation, the GT translation;
* ``input_pose``: identity rotation, zero translation (the parts as given).

Each is scored with :func:`jax_assembly.metrics.object_metrics`, the function ``bin/eval`` uses.

    python scripts/symmetry/reference_predictors.py fracture docs/results/analysis/reference_fracture.json
"""
import json
import sys

import jax
import jax.numpy as jnp
import numpy as np

from jax_assembly import presets
from jax_assembly.geometry import random_rotation
from jax_assembly.metrics import object_metrics
from jax_assembly.train.data import open_split

SHOWN = ("pa", "gd", "rmse_t", "pa_anchored", "gd_anchored", "rmse_t_anchored")


def predictors(key, rot_gt, trans_gt):
    R_rand = random_rotation(key, rot_gt.shape[:-2])
    eye = jnp.broadcast_to(jnp.eye(3), rot_gt.shape)
    zero = jnp.zeros_like(trans_gt)
    return {"chance": (R_rand, zero), "zero_translation": (rot_gt, zero),
            "random_rotation": (R_rand, trans_gt), "input_pose": (eye, zero)}


@jax.jit
def score(key, points, mask, rot_gt, trans_gt):
    return {name: object_metrics(points, mask, R, t, rot_gt, trans_gt)
            for name, (R, t) in predictors(key, rot_gt, trans_gt).items()}


def main(preset="fracture", out=None, split="test"):
    cfg = presets.get(preset)
    ds = open_split(cfg.data, split, seed=12345)
    values, count = {}, 0
    key = jax.random.PRNGKey(0)
    for i, b in enumerate(ds.batches(16, 0, drop_last=False)):
        res = score(jax.random.fold_in(key, i), *(jnp.asarray(b[k]) for k in ("points", "mask", "rot", "trans")))
        for name, m in res.items():
            for k in SHOWN:
                values.setdefault(name, {}).setdefault(k, []).extend(np.asarray(m[k]).tolist())
        count += len(b["mask"])
    table = {name: {k: float(np.nanmean(v)) for k, v in ms.items()} for name, ms in values.items()}
    result = {"preset": preset, "split": split, "objects": count, "metrics": table}
    print(f"{preset} {split} ({count} objects)")
    print(f"{'predictor':18s} " + " ".join(f"{k:>15s}" for k in SHOWN))
    for name, ms in table.items():
        cells = [f"{100 * ms[k]:15.2f}" if k.startswith(("pa", "rmse_t")) else f"{ms[k]:15.3f}" for k in SHOWN]
        print(f"{name:18s} " + " ".join(cells))
    print("(pa in %, rmse_t x1e-2, gd in rad)")
    if out:
        json.dump(result, open(out, "w"), indent=1)


if __name__ == "__main__":
    if sys.argv[1:2] in (["-h"], ["--help"]):
        print(__doc__)
        raise SystemExit(0)
    main(*sys.argv[1:])
