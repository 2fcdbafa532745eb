#!/usr/bin/env python3
"""How much a part's sign-free PCA frame (the frame-averaged encoder's frame) moves between
two independent samplings of its surface points, by category, and how well separated its
eigenvalues are.

    python scripts/symmetry/pca_stability.py mating test docs/results/analysis/pca_stability_mating.json

Each part of the split is sampled twice (the loader's seeds 12345 and 54321), the second
sampling is brought into the first one's input frame through the ground truth
(``jax_assembly.train.evaluate.align_resampled``), both are centred, and the angle between
their PCA frames is taken up to the four right-handed sign flips. The
eigenvalue gap is ``min(l2 - l1, l3 - l2) / l3`` (ascending eigenvalues of the first
sampling's second-moment matrix).
"""
import collections
import json
import sys

import numpy as np

from jax_assembly import presets
from jax_assembly.geometry import SIGN_FLIPS, pca_frame
from jax_assembly.train.data import open_split
from jax_assembly.train.evaluate import align_resampled


def main(preset, split, out):
    cfg = presets.get(preset)
    a, b = open_split(cfg.data, split, seed=12345), open_split(cfg.data, split, seed=54321)
    flips = np.asarray(SIGN_FLIPS)
    per = collections.defaultdict(list)
    for start in range(0, len(a), 16):
        idx = list(range(start, min(start + 16, len(a))))
        sa = a.batch(idx)
        mask = np.asarray(sa["mask"], bool)
        # both samplings of every part in the first one's input frame, centred
        both = np.stack([sa["points"], align_resampled(sa, b.batch(idx))])[:, mask]      # 2 x parts x N x 3
        E, w = (np.asarray(x) for x in pca_frame(both - both.mean(-2, keepdims=True)))
        cos = (np.einsum("pij,fpij->fp", E[0], E[1][None] * flips[:, None, None, :]) - 1) / 2   # flips x parts
        angle = np.arccos(np.clip(cos.max(0), -1, 1))
        gap = np.minimum(w[0, :, 1] - w[0, :, 0], w[0, :, 2] - w[0, :, 1]) / w[0, :, 2]
        cats = np.repeat(np.asarray(sa["category"]), mask.sum(1))
        for c, x, y in zip(cats, angle, gap):
            per[str(c)].append((float(x), float(y)))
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
    if sys.argv[1:2] in (["-h"], ["--help"]):
        print(__doc__)
        raise SystemExit(0)
    main(*sys.argv[1:4])
