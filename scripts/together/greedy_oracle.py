#!/usr/bin/env python3
"""What the contact refinement's searches can do with the true fracture points: every sample of
a split gets poses that know nothing (uniformly random rotations, translations 0.2 per axis),
the true contact points (losses.contact_labels, radius 0.04) serve as logits, and the anchored
PA* is measured after 10 rounds of ICP from the random poses (``none``), after the search part by
part (``search``, ``refine_starts``), after the greedy pairwise assembly (``greedy``,
``refine_greedy``) or after the greedy assembly told which contact points meet which part
(``neighbours``: losses.pair_contact_labels as the pair logits), without the network prior
(``prior=0``); ``--overlap`` sets the greedy assembly's overlap penalty.

    python -u scripts/together/greedy_oracle.py --split val --fraction 0.2 --starts 24 --limit 24 --variants none greedy --out docs/results/together/greedy/oracle.fracture.val.json
    python -u scripts/together/greedy_oracle.py --split val --fraction 0.2 --starts 24 --limit 24 --variants neighbours --out docs/results/together/neighbours/oracle.fracture.val.json
    python -u scripts/together/greedy_oracle.py --split val --fraction 0.2 --starts 24 --limit 24 --variants greedy --overlap 1 --out docs/results/together/neighbours/oracle_overlap1.fracture.val.json
"""
import argparse
import json
import time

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
    p.add_argument("--root", default="data/synthetic")
    p.add_argument("--task", default="fracture")
    p.add_argument("--split", default="val")
    p.add_argument("--starts", type=int, default=48)
    p.add_argument("--fraction", type=float, default=0.3)
    p.add_argument("--limit", type=int, default=0, help="first this many samples (0: all)")
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--variants", nargs="+", default=["none", "search", "greedy"])
    p.add_argument("--radius", type=float, default=0.04, help="contact radius of the labels")
    p.add_argument("--overlap", type=float, default=0.0, help="the greedy assembly's overlap penalty")
    p.add_argument("--out")
    args = p.parse_args()
    ds = open_dataset(args.root, subset=args.task, split=args.split, num_points=512)
    n = len(ds) if not args.limit else min(args.limit, len(ds))
    rng = np.random.default_rng(0)
    refine = jax.jit(refine_poses, static_argnames=("iters", "fraction", "starts", "greedy", "prior", "overlap"))
    greedy = dict(starts=args.starts, greedy=True, overlap=args.overlap)
    kw = {"none": dict(starts=0), "search": dict(starts=args.starts), "greedy": greedy, "neighbours": greedy}
    sums = {v: [] for v in args.variants}
    times = {v: 0.0 for v in args.variants}
    for lo in range(0, n, args.batch):
        b = ds.batch(np.arange(lo, min(n, lo + args.batch)))
        pts, mask, R, t = (jnp.asarray(b[k]) for k in ("points", "mask", "rot", "trans"))
        gt = g.apply_pose(R, t, pts)
        labels = losses.contact_labels(gt, mask, args.radius)
        logits = jnp.where(labels, 4.0, -4.0)
        pair_logits = jnp.where(losses.pair_contact_labels(gt, mask, args.radius), 4.0, -4.0)
        B, P = mask.shape
        Rp = jnp.asarray(Rotation.random(B * P, random_state=rng).as_matrix().reshape(B, P, 3, 3), jnp.float32)
        tp = jnp.asarray(0.2 * rng.normal(size=(B, P, 3)), jnp.float32)
        for v in args.variants:
            t0 = time.perf_counter()
            pair = dict(pair_logits_BxPxPxN=pair_logits) if v == "neighbours" else {}
            Rr, tr = refine(pts, mask, Rp, tp, logits, iters=10, fraction=args.fraction, prior=0.0, **kw[v], **pair)
            Rr.block_until_ready()
            times[v] += time.perf_counter() - t0
            m = metrics.object_metrics(pts, mask, Rr, tr, R, t)
            sums[v].append(np.asarray(m["pa_anchored"]))
        print(lo + B, {v: round(100 * float(np.mean(np.concatenate(s))), 2) for v, s in sums.items()}, flush=True)
    rows = {v: {"pa_anchored": float(np.mean(np.concatenate(s))), "seconds": times[v]} for v, s in sums.items()}
    print(json.dumps(rows, indent=1))
    if args.out:
        json.dump({"task": args.task, "split": args.split, "samples": n, "starts": args.starts,
                   "fraction": args.fraction, "radius": args.radius, "overlap": args.overlap, "iters": 10, "rows": rows}, open(args.out, "w"), indent=1)


if __name__ == "__main__":
    main()
