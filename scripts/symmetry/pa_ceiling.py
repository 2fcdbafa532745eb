#!/usr/bin/env python3
"""The part accuracy an oracle could reach on a synthetic benchmark's test split (mating,
or fracture with ``fracture`` as the third argument) under the paper's protocol, given that the canonical frame of a symmetric object cannot be told
from its parts.

A turn ``s`` about the object's centroid is *indistinguishable* when the GT-assembled whole
object maps onto itself (:func:`jax_assembly.losses.self_symmetric` on its 1024 GT points:
the turn moves them, cut faces left out, no more than 1.25 x resampling does; the cut direction is drawn
uniformly, so ``s`` applied to every part is an equally likely ground truth). Candidates:
rotations about z by multiples of 10 degrees, with and without a half turn about x. An
oracle that knows everything else and picks one of the indistinguishable turns scores part
``i`` with probability ``|{s : chamfer(s x_i, x_i) < 0.01}| / |S|``: the metric only forgives
the turns that leave that part (cut face included) where it was.

    python scripts/symmetry/pa_ceiling.py docs/results/analysis/pa_ceiling.json
    python scripts/symmetry/pa_ceiling.py docs/results/analysis/pa_ceiling_fracture.json test fracture

(The fracture generator's Voronoi seeds are uniform in the object's volume, so they too are
drawn from a distribution that the object's symmetries leave unchanged.)
"""
import collections
import json
import sys

import jax
import jax.numpy as jnp
import numpy as np

from jax_assembly import losses, presets
from jax_assembly.config import LossConfig
from jax_assembly.geometry import apply_pose, chamfer_distance
from jax_assembly.metrics import PA_THRESHOLD
from jax_assembly.train.data import open_split

TOLERANCE = LossConfig().sym_tolerance


def turns():
    out = []
    for flip in (np.eye(3), np.diag([1.0, -1.0, -1.0])):
        for a in np.deg2rad(np.arange(0, 360, 10)):
            c, s = np.cos(a), np.sin(a)
            out.append(flip @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]))
    return jnp.asarray(np.stack(out), jnp.float32)


S = turns()


def indistinguishable(gt_BxPxNx3, mask_BxP):
    """``[S, B]`` bool: which candidate turns map each GT-assembled object onto itself (cut faces left out)."""
    W = gt_BxPxNx3.reshape(gt_BxPxNx3.shape[0], -1, 3)
    valid = jnp.repeat(mask_BxP, gt_BxPxNx3.shape[2], axis=1)
    pid = jnp.broadcast_to(jnp.repeat(jnp.arange(gt_BxPxNx3.shape[1]), gt_BxPxNx3.shape[2])[None], valid.shape)
    return losses.self_symmetric(S, W, valid, TOLERANCE, pid)


@jax.jit
def per_sample(gt_BxPxNx3, mask_BxP):
    whole = indistinguishable(gt_BxPxNx3, mask_BxP)                                                 # S x B
    part = jax.lax.map(lambda g: chamfer_distance(gt_BxPxNx3 @ g.T, gt_BxPxNx3), S) < PA_THRESHOLD   # S x B x P
    n_sym = whole.sum(0)
    return jnp.sum(whole[:, :, None] & part, axis=0) / n_sym[:, None], n_sym


def main(out, split="test", preset="mating"):
    cfg = presets.get(preset)
    ds = open_split(cfg.data, split, seed=12345)
    ceil, nsym, cats = [], [], []
    for b in ds.batches(16 if cfg.data.max_parts <= 2 else 2, 0, drop_last=False):
        gt = apply_pose(jnp.asarray(b["rot"]), jnp.asarray(b["trans"]), jnp.asarray(b["points"]))
        m = np.asarray(b["mask"], bool)
        c, n = per_sample(gt, jnp.asarray(m))
        c = np.asarray(c)
        for j in range(len(m)):
            ceil += list(c[j][m[j]])
            cats += [b["category"][j]] * int(m[j].sum())
            nsym.append((b["category"][j], int(n[j])))
    ceil, cats = np.array(ceil), np.array(cats)
    res = {"preset": preset, "split": split, "parts": len(ceil), "whole_tolerance": TOLERANCE, "pa_threshold": PA_THRESHOLD,
           "candidate_turns": int(S.shape[0]), "oracle_pa": float(ceil.mean()), "by_category": {}}
    by = collections.defaultdict(list)
    for c, n in nsym:
        by[c].append(n)
    for c in sorted(set(cats)):
        res["by_category"][c] = {"parts": int((cats == c).sum()), "oracle_pa": float(ceil[cats == c].mean()),
                                 "median_indistinguishable_turns": float(np.median(by[c]))}
    json.dump(res, open(out, "w"), indent=1)
    print(f"oracle PA ({split}, {len(ceil)} parts): {100 * res['oracle_pa']:.1f} %")
    for c, r in res["by_category"].items():
        print(f"  {c:10s} {100 * r['oracle_pa']:5.1f} %  (median {r['median_indistinguishable_turns']:.0f} of "
              f"{S.shape[0]} turns indistinguishable)")


if __name__ == "__main__":
    if sys.argv[1:2] in (["-h"], ["--help"]):
        print(__doc__)
        raise SystemExit(0)
    main(*(sys.argv[1:] or ["pa_ceiling.json"]))
