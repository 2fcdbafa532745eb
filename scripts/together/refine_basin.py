#!/usr/bin/env python3
"""How far the contact refinement (jax_assembly.solve.icp) brings a part back when the
contact points are the true ones: on every sample of a mating folder, the non-anchor part is
turned by D degrees about a uniformly random axis through its assembled centroid (and shifted by
0.03 per axis), the true contact points (losses.contact_labels, radius 0.04) serve as logits, and
PA is measured before and after the refinement (fraction 0.15 and 0.3 of the points; 10 rounds).

    python scripts/together/refine_basin.py --root data/probe --subset probe14 --out docs/results/together/refine_basin.json
"""
import argparse
import json

import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial.transform import Rotation

from jax_assembly import geometry as g
from jax_assembly import losses, metrics
from jax_assembly.data import open_dataset
from jax_assembly.solve import refine_poses


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", default="data/probe")
    p.add_argument("--subset", default="probe14")
    p.add_argument("--split", default="train")
    p.add_argument("--degrees", type=float, nargs="+", default=[10, 20, 30, 45, 60])
    p.add_argument("--iters", type=int, default=10)
    p.add_argument("--out")
    args = p.parse_args()
    ds = open_dataset(args.root, subset=args.subset, split=args.split, num_points=512, min_parts=2, max_parts=2)
    b = ds.batch(np.arange(len(ds)))
    pts, mask, R, t = (jnp.asarray(b[k]) for k in ("points", "mask", "rot", "trans"))
    labels = losses.contact_labels(g.apply_pose(R, t, pts), mask, 0.04)
    logits = jnp.where(labels, 4.0, -4.0)
    anchor = np.asarray(metrics.anchor_index(pts, mask))
    refine = jax.jit(refine_poses, static_argnames=("iters", "fraction"))
    rng = np.random.default_rng(0)
    rows = {}
    for deg in args.degrees:
        Rp, tp = np.asarray(R).copy(), np.asarray(t).copy()
        for i in range(len(Rp)):
            q = 1 - anchor[i]
            dR = Rotation.from_rotvec(np.deg2rad(deg) * Rotation.random(random_state=rng).apply([1.0, 0, 0])).as_matrix()
            Rp[i, q] = dR @ Rp[i, q]
            tp[i, q] = tp[i, q] + 0.03 * rng.normal(size=3)
        Rp, tp = jnp.asarray(Rp, jnp.float32), jnp.asarray(tp, jnp.float32)
        row = {"PA before": float(metrics.object_metrics(pts, mask, Rp, tp, R, t)["pa"].mean())}
        for frac in (0.15, 0.3):
            Rr, tr = refine(pts, mask, Rp, tp, logits, iters=args.iters, fraction=frac)
            row[f"PA after (fraction {frac})"] = float(metrics.object_metrics(pts, mask, Rr, tr, R, t)["pa"].mean())
        rows[f"{deg:g} deg"] = row
        print(f"{deg:g} deg: " + ", ".join(f"{k} {100 * v:.1f} %" for k, v in row.items()), flush=True)
    if args.out:
        json.dump({"samples": len(ds), "iters": args.iters, "rows": rows}, open(args.out, "w"), indent=1)


if __name__ == "__main__":
    main()
