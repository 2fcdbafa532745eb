#!/usr/bin/env python3
"""How far a trained learned matcher's assignment is from chance, on the rows with a partner.

For the samples of the first ``--limit`` shapes of a split (one pass, the loader's point draw and rotations),
the matcher's candidates and the true partners among them (``matcher.labels``): per row of a
candidate of i that has a partner among j's candidates, the negative log-probability of its
partners under the matcher's row (with the slot, as the loss sees it, and renormalised without
the slot), the same for a uniform row (over j's ``K`` candidates and the slot, and over the ``K``
alone), for a row told which of j's candidates face i and uniform among those, and whether the
row's best-scored candidate of j (the slot left out) is a partner, beside the share a uniform pick
would hit.

    python scripts/matching/assignment_chance.py runs/ovf16/matcher.npz --root data/synthetic --limit 4
"""
import argparse
import dataclasses
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from common import write_json  # noqa: E402  (scripts/common.py)
from jax_assembly import presets  # noqa: E402
from jax_assembly.model import matcher as mm  # noqa: E402
from jax_assembly.train.data import DatasetBatchSource, open_split  # noqa: E402


def row_stats(row_log_KxK1, pos_KxM, face_M):
    """Per row with a partner: ``(nll, nll_uniform, nll_noslot, nll_uniform_noslot, nll_face, hit,
    hit_uniform)`` for one ordered pair (``face_M``: j's candidates with a partner in i)."""
    K = pos_KxM.shape[1]
    r = row_log_KxK1[:, :K]
    rn = r - np.log(np.sum(np.exp(r), 1, keepdims=True))
    out = []
    for a in np.where(pos_KxM.any(1))[0]:
        n = pos_KxM[a].sum()
        out.append((-np.log(np.exp(r[a][pos_KxM[a]]).sum()), -np.log(n / (K + 1)),
                    -np.log(np.exp(rn[a][pos_KxM[a]]).sum()), -np.log(n / K), -np.log(n / face_M.sum()),
                    float(pos_KxM[a, np.argmax(rn[a])]), n / K))
    return out


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("params", help="a learned matcher's parameters (.npz from train_matcher.py)")
    p.add_argument("--preset", default="fracture")
    p.add_argument("--root", default="", help="the benchmark's folder (default: the preset's)")
    p.add_argument("--points", type=int, default=0,
                   help="points sampled per piece (0: the preset's data.num_points; the matcher's file does not record it, so give the training run's --points)")
    p.add_argument("--split", default="train")
    p.add_argument("--limit", type=int, default=4, help="the first LIMIT shapes of the split, all their samples")
    p.add_argument("--true-candidates", action="store_true",
                   help="candidates: each piece's true contact points (as train_matcher.py --true-candidates)")
    p.add_argument("--epoch", type=int, default=0,
                   help="the loader's epoch whose point draw and rotations are scored (0: the one --fixed trains on)")
    p.add_argument("--out", default="")
    args = p.parse_args()
    params, cfg = mm.load_params(args.params)
    data = presets.get(args.preset).data
    if args.root:
        data = dataclasses.replace(data, root=args.root)
    if args.points:
        data = dataclasses.replace(data, num_points=args.points)
    ds = open_split(data, args.split, seed=0, limit=args.limit)
    @jax.jit
    def apply(prm, x, m, r, t):
        cand = mm.contact_candidates(x, m, r, t, cfg.candidates, cfg.eps) if args.true_candidates else None
        return mm.matcher_apply(prm, x, m, cfg, cand)

    rows, seen = [], 0
    source = DatasetBatchSource(ds, 2)
    for batch in source.iterate(args.epoch * source.steps_per_epoch):
        for b in range(batch["points"].shape[0]):
            if seen >= len(ds):
                break
            seen += 1
            pts, mask, rot, trans = (jnp.asarray(batch[k][b]) for k in ("points", "mask", "rot", "trans"))
            out = apply(params, pts, mask, rot, trans)
            pos = np.asarray(mm.labels(pts, mask, rot, trans, out.cand, cfg)[0])
            row = np.asarray(out.row_log)
            P = int(mask.sum())
            for i in range(P):
                for j in range(P):
                    if i != j and pos[i, j].any():
                        rows += row_stats(row[i, j], pos[i, j], pos[i, j].any(0))
        if seen >= len(ds):
            break
    m = np.mean(np.asarray(rows), 0)
    names = ["nll", "nll_uniform", "nll_noslot", "nll_uniform_noslot", "nll_told_facing", "top1_partner", "top1_uniform"]
    doc = {"command": "python scripts/matching/assignment_chance.py " + " ".join(sys.argv[1:]), "samples": seen,
           "rows_with_partner": len(rows), **{k: float(v) for k, v in zip(names, m)}}
    print(f"{args.split}[:{seen}]: {len(rows)} rows with a partner; NLL {m[0]:.3f} (uniform {m[1]:.3f}); without the slot "
          f"{m[2]:.3f} (uniform {m[3]:.3f}; told which of j's candidates face i {m[4]:.3f}); best-scored partner true "
          f"{100 * m[5]:.1f} % (uniform {100 * m[6]:.1f} %)")
    if args.out:
        write_json(args.out, doc)


if __name__ == "__main__":
    main()
