#!/usr/bin/env python3
"""Per category, for a checkpoint of the frame-averaged encoder on a split:

* ``cancellation``: median ``|F| / sum_d pi_d |F_d|``, the size of the averaged feature
  against the softmax-weighted size of its four branch features (1: the branches agree,
  0: they cancel, as they must for a part that its principal-axis sign flips map onto
  itself, see :func:`jax_assembly.model.encoder.fa_encoder_apply`);
* ``max_weight``: median largest branch weight ``pi_d`` (0.25: uniform);
* ``within_0.25``: fraction of parts whose predicted rotation is within 0.25 rad of the
  ground truth; ``cube_0.25``: within 0.25 rad of the ground truth turned by any of the 24
  rotations of a cube (right up to a box's symmetries); ``z_0.25``: up to a turn about z.

    python scripts/symmetry/branch_diagnostics.py mating test docs/results/analysis/branch_diagnostics_mating.json
"""
import itertools
import json
import sys

import jax
import jax.numpy as jnp
import numpy as np

from jax_assembly.model.encoder import fa_encoder_branches
from jax_assembly.train import load_checkpoint
from jax_assembly.train.data import eval_batches, open_split
from jax_assembly.train.evaluate import evaluate


def cube_rotations():
    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product([1, -1], repeat=3):
            M = np.zeros((3, 3))
            for i, p in enumerate(perm):
                M[i, p] = signs[i]
            if np.linalg.det(M) > 0:
                out.append(M)
    return np.array(out)


def gd(A, B):
    return np.arccos(np.clip((np.einsum("...ij,...ij->...", A, B) - 1) / 2, -1, 1))


def main(checkpoint="mating", split="test", out=None):
    params, config = load_checkpoint(checkpoint)
    cfg = config.model
    enc = params["gen"]["encoder"]

    @jax.jit
    @jax.vmap
    def ratio(pts):
        F_d, _, s, _ = fa_encoder_branches(enc, pts - pts.mean(0), cfg)
        pi = jax.nn.softmax(s)
        F = jnp.einsum("d,dfi->fi", pi, F_d)
        return jnp.linalg.norm(F) / jnp.einsum("d,d->", pi, jnp.linalg.norm(F_d, axis=(1, 2))), jnp.max(pi)

    ds = open_split(config.data, split)
    res = evaluate(params, config, eval_batches(ds, 16)(), keep_predictions=True)
    R_gt, r, w = [], [], []
    for b in eval_batches(ds, 16)():
        keep = np.asarray(b["mask"]).any(1)
        R_gt.append(np.asarray(b["rot"])[keep])
        pts = np.asarray(b["points"])[keep]
        a, m = ratio(jnp.asarray(pts.reshape(-1, *pts.shape[2:])))
        r.append(np.asarray(a).reshape(pts.shape[:2]))
        w.append(np.asarray(m).reshape(pts.shape[:2]))
    R_gt, r, w, R = np.concatenate(R_gt), np.concatenate(r), np.concatenate(w), res["rot"]
    cats = np.array(res["category"])
    d_plain = gd(R, R_gt)
    d_cube = np.min([gd(R, np.einsum("ij,npjk->npik", s, R_gt)) for s in cube_rotations()], axis=0)
    zs = [np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
          for a in np.linspace(0, 2 * np.pi, 72, endpoint=False)]
    d_z = np.min([gd(R, np.einsum("ij,npjk->npik", z, R_gt)) for z in zs], axis=0)
    rows = {}
    for c in sorted(set(cats.tolist())) + ["overall"]:
        i = cats == c if c != "overall" else np.ones(len(cats), bool)
        rows[c] = {"cancellation": float(np.median(r[i])), "max_weight": float(np.median(w[i])),
                   "within_0.25": float(np.mean(d_plain[i] < 0.25)), "cube_0.25": float(np.mean(d_cube[i] < 0.25)),
                   "z_0.25": float(np.mean(d_z[i] < 0.25))}
    print(f"{checkpoint} {split} ({len(cats)} objects)")
    print(f"{'category':10s} " + " ".join(f"{k:>12s}" for k in rows["overall"]))
    for c, v in rows.items():
        print(f"{c:10s} " + " ".join(f"{x:12.2f}" for x in v.values()))
    if out:
        with open(out, "w") as f:
            json.dump({"checkpoint": checkpoint, "split": split, "objects": int(len(cats)), "per_category": rows}, f,
                      indent=2, sort_keys=True)


if __name__ == "__main__":
    if sys.argv[1:2] in (["-h"], ["--help"]):
        print(__doc__)
        raise SystemExit(0)
    a = sys.argv[1:]
    main(a[0] if a else "mating", a[1] if len(a) > 1 else "test", a[2] if len(a) > 2 else None)
