#!/usr/bin/env python3
"""How much a part's sign-free PCA frame (the frame-averaged encoder's frame) moves between
two independent samplings of its surface points, by category, and how well separated its
eigenvalues are.

    python docs/results/pca_stability.py mating test docs/results/recipe/pca_stability_mating.json

Each part of the split is sampled twice (the loader's seeds 12345 and 54321), both samplings
are brought to the canonical orientation through the ground truth and centred, and the
angle between their PCA frames is taken up to the four right-handed sign flips. The
eigenvalue gap is ``min(l2 - l1, l3 - l2) / l3`` (ascending eigenvalues of the first
sampling's second-moment matrix).
"""
import collections
import json
import sys

import numpy as np

from jax_assembly import presets
from jax_assembly.geometry import SIGN_FLIPS
from jax_assembly.train.data import open_split


def frame(p):
    w, E = np.linalg.eigh(p.T @ p / len(p))
    return w, E * np.sign(np.linalg.det(E))


def main(preset, split, out):
    cfg = presets.get(preset)
    a, b = open_split(cfg.data, split, seed=12345), open_split(cfg.data, split, seed=54321)
    flips = np.asarray(SIGN_FLIPS)
    per = collections.defaultdict(list)
    for i in range(len(a)):
        sa, sb = a.sample(i, 0), b.sample(i, 0)
        valid_b = np.flatnonzero(sb["mask"])
        for p in np.flatnonzero(sa["mask"]):
            q = valid_b[np.argmin(np.linalg.norm(sb["trans"][valid_b] - sa["trans"][p], axis=-1))]
            pa, pb = sa["points"][p] @ sa["rot"][p].T, sb["points"][q] @ sb["rot"][q].T
            wa, Ea = frame(pa - pa.mean(0))
            _, Eb = frame(pb - pb.mean(0))
            cos = [(np.trace(Ea.T @ (Eb * f)) - 1) / 2 for f in flips]
            per[str(sa["category"])].append((float(np.arccos(np.clip(max(cos), -1, 1))),
                                             float(min(wa[1] - wa[0], wa[2] - wa[1]) / wa[2])))
    res = {"preset": preset, "split": split, "by_category": {}}
    for c, v in sorted(per.items()):
        v = np.asarray(v)
        res["by_category"][c] = {"parts": len(v), "frame_change_median": float(np.median(v[:, 0])),
                                 "frame_change_p90": float(np.quantile(v[:, 0], 0.9)),
                                 "frame_change_over_0.5": float(np.mean(v[:, 0] > 0.5)),
                                 "eigen_gap_median": float(np.median(v[:, 1]))}
        print(f"{c:10s} frame change median {np.median(v[:, 0]):.3f} rad (p90 {np.quantile(v[:, 0], 0.9):.3f}), "
              f"eigenvalue gap median {np.median(v[:, 1]):.3f}")
    allv = np.concatenate([np.asarray(v) for v in per.values()])
    res["frame_change_median"] = float(np.median(allv[:, 0]))
    with open(out, "w") as f:
        json.dump(res, f, indent=1, sort_keys=True)
    print(f"overall median {res['frame_change_median']:.3f} rad; wrote {out}")


if __name__ == "__main__":
    main(*sys.argv[1:4])
