#!/usr/bin/env python3
"""How often each candidate turn of jax_assembly.losses.SYMMETRY_TURNS maps a synthetic
mating object (the GT-assembled whole, 1024 points) or each of its parts onto itself, by
category, on 400 training samples: the data behind loss.symmetric and its tolerance. The
whole object is scored by :func:`jax_assembly.losses.turn_ratios`, what
:func:`~jax_assembly.losses.self_symmetric` compares with the tolerance (1 = no further than
resampling; the cut faces left out), each part by its plain turned chamfer (what the PA threshold 0.01 sees).

    python scripts/symmetry/symmetry_stats.py docs/results/analysis/symmetry_stats.json
"""
import json
import sys

import jax
import jax.numpy as jnp
import numpy as np

from jax_assembly import losses, presets
from jax_assembly.geometry import apply_pose, chamfer_distance
from jax_assembly.train.data import open_split

THRESHOLDS = (0.0025, 0.005, 0.01)
TOLERANCES = (1.1, 1.25, 1.5)
G = jnp.asarray(losses.SYMMETRY_TURNS)
NAMES = ["id", "z90", "z180", "z270", "x180", "x180.z90", "x180.z180", "x180.z270"]


@jax.jit
def turned_chamfer(gt_BxPxNx3):
    W = gt_BxPxNx3.reshape(gt_BxPxNx3.shape[0], -1, 3)
    pid = jnp.broadcast_to(jnp.repeat(jnp.arange(gt_BxPxNx3.shape[1]), gt_BxPxNx3.shape[2])[None], W.shape[:2])
    whole = losses.turn_ratios(G, W, jnp.ones(W.shape[:2], bool), pid)                # G x B, cut faces left out
    part = jax.lax.map(lambda g: chamfer_distance(gt_BxPxNx3 @ g.T, gt_BxPxNx3), G)      # G x B x P
    return whole, part


def main(out):
    cfg = presets.get("mating")
    ds = open_split(cfg.data, "train", seed=0)
    whole_cd, part_cd, cats = [], [], []
    for i, b in enumerate(ds.batches(16, 0, drop_last=True)):
        if i >= 25:
            break
        gt = apply_pose(jnp.asarray(b["rot"]), jnp.asarray(b["trans"]), jnp.asarray(b["points"]))
        w, p = turned_chamfer(gt)
        whole_cd.append(np.asarray(w).T)
        part_cd.append(np.asarray(p).max(axis=2).T)    # the worst of the two parts (mating: both valid)
        cats += list(b["category"])
    whole_cd, part_cd, cats = np.concatenate(whole_cd), np.concatenate(part_cd), np.array(cats)
    res = {"turns": NAMES, "points_whole": int(gt.shape[1] * gt.shape[2]), "samples": len(cats), "by_category": {}}
    for c in sorted(set(cats)):
        sel = cats == c
        res["by_category"][c] = {
            "n": int(sel.sum()),
            "whole_median_ratio": np.median(whole_cd[sel], 0).round(3).tolist(),
            "part_median_chamfer": np.median(part_cd[sel], 0).round(5).tolist(),
            **{f"whole_accepted@{t}": (whole_cd[sel] <= t).mean(0).round(3).tolist() for t in TOLERANCES},
            **{f"part_accepted@{t}": (part_cd[sel] < t).mean(0).round(3).tolist() for t in THRESHOLDS},
            "whole_any_turn@1.25": float(((whole_cd[sel][:, 1:] <= 1.25).any(1)).mean()),
        }
    json.dump(res, open(out, "w"), indent=1)
    for c, r in res["by_category"].items():
        print(f"{c:10s} n={r['n']:3d} whole@1.25 {r['whole_accepted@1.25']}  part@0.01 {r['part_accepted@0.01']}")


if __name__ == "__main__":
    if sys.argv[1:2] in (["-h"], ["--help"]):
        print(__doc__)
        raise SystemExit(0)
    main(sys.argv[1] if len(sys.argv) > 1 else "symmetry_stats.json")
