"""Test-time ensembling over point samplings: does combining the poses predicted from K
independent surface samplings of every part beat one sampling?

    python scripts/symmetry/tta.py RUN SPLIT K OUT.json

Sampling 0 is what ``bin/eval`` scores (seed 12345). For k = 1..K-1 the same split is opened
with another seed, and each part's points are brought into sampling 0's input frame of that
part through the ground truth (``jax_assembly.train.evaluate.align_resampled``, as
``bin/eval --stability`` does), so the K inputs show the same part in the same pose and
differ only in which points were drawn. Combined poses, all scored on sampling 0's points:

* ``single``: sampling 0 alone (= ``bin/eval``);
* ``mean``: the chordal mean (``sum_k R_k`` projected onto SO(3)) and the mean translation;
* ``medoid``: per part, the sampling whose rotation has the smallest summed geodesic distance
  to the other K - 1 (robust to a minority of flipped poses), with its translation.
"""
import functools
import json
import sys

import jax
import jax.numpy as jnp
import numpy as np

import jax_assembly as ja
from jax_assembly.geometry import geodesic_distance, nearest_rotation
from jax_assembly.metrics import object_metrics
from jax_assembly.model import forward
from jax_assembly.train import load_checkpoint
from jax_assembly.train.data import open_split
from jax_assembly.train.evaluate import align_resampled

# jax.jit with the XLA options of ja.assemble's own compilation (the public ja.compiler_options)
jit = functools.partial(jax.jit, compiler_options=ja.compiler_options())


@functools.partial(jit, static_argnames="config")
def _pose(params, points, mask, config):
    out = forward(params, points, mask, config.model)
    return out["rot"], out["trans"]


@jit
def _score(points, mask, R, t, R_gt, t_gt):
    return object_metrics(points, mask, R, t, R_gt, t_gt)


def main(run, split, K, out):
    params, config = load_checkpoint(run)
    d = config.data
    sets = [open_split(d, split, seed=12345, rotation=d.eval_rotation)]
    sets += [open_split(d, split, seed=54321 + 1000 * k, rotation=d.eval_rotation) for k in range(1, K)]
    bs = d.eval_batch_size
    acc = {name: {"pa": [], "gd": [], "rmse_t": [], "pa_anchored": []} for name in ("single", "mean", "medoid")}
    cats = []
    for start in range(0, len(sets[0]), bs):
        idx = list(range(start, min(start + bs, len(sets[0]))))
        a = sets[0].batch(idx)
        mask = jnp.asarray(a["mask"])
        Rs, ts = [], []
        for k, ds in enumerate(sets):
            pts = a["points"] if k == 0 else align_resampled(a, ds.batch(idx))
            R, t = _pose(params, jnp.asarray(pts), mask, config)
            Rs.append(np.asarray(R))
            ts.append(np.asarray(t))
        Rs, ts = np.stack(Rs), np.stack(ts)                       # K x B x P x 3 x 3, K x B x P x 3
        R_mean = np.asarray(nearest_rotation(jnp.asarray(Rs.sum(0))))
        gd = np.asarray(geodesic_distance(jnp.asarray(Rs[:, None]), jnp.asarray(Rs[None])))   # K x K x B x P
        pick = gd.sum(1).argmin(0)                                # B x P
        take = lambda x: np.take_along_axis(x, pick[None, ..., None, None] if x.ndim == 5 else pick[None, ..., None], 0)[0]
        poses = {"single": (Rs[0], ts[0]), "mean": (R_mean, ts.mean(0)), "medoid": (take(Rs), take(ts))}
        keep = np.asarray(a["mask"]).any(1)
        cats += [str(c) for c in np.asarray(a["category"])[keep]]
        for name, (R, t) in poses.items():
            m = _score(jnp.asarray(a["points"]), mask, jnp.asarray(R, jnp.float32), jnp.asarray(t, jnp.float32),
                       jnp.asarray(a["rot"]), jnp.asarray(a["trans"]))
            for key in acc[name]:
                acc[name][key].append(np.asarray(m[key])[keep])
        print(f"{start + len(idx)}/{len(sets[0])}", {n: round(100 * float(np.concatenate(v["pa"]).mean()), 2)
                                                   for n, v in acc.items()}, flush=True)
    res = {"run": run, "split": split, "K": K, "num_objects": len(cats), "overall": {}}
    for name, v in acc.items():
        res["overall"][name] = {key: float(np.concatenate(x).mean()) for key, x in v.items()}
    print(json.dumps(res["overall"], indent=1))
    with open(out, "w") as f:
        json.dump(res, f, indent=1, sort_keys=True)


if __name__ == "__main__":
    if sys.argv[1:2] in (["-h"], ["--help"]):
        print(__doc__)
        raise SystemExit(0)
    main(sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4])
