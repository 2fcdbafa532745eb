#!/usr/bin/env python3
"""What a model with ``model.pair_match`` knows about which part each fracture point meets, and
what the greedy assembly makes of it: on the first ``--limit`` samples of a split (fresh points
and rotations),

* the pair head's neighbour accuracy: for every true fracture point that meets exactly one other
  part, how often that part has the highest ``p_ij`` (and what a uniform guess over the valid
  partners scores);
* PA / PA* of the network's own poses, of the greedy assembly on the parts' whole contact sets
  (``union``: the contact head alone) and of the greedy assembly on the pair head's sets
  (``pairs``), at the same refinement settings (no network prior by default: the fracture
  network's rotations are near chance).

    python -u scripts/pair_eval.py --workdir runs/fracture_pair/checkpoints/2000 --split val --limit 48 --out docs/results/together/neighbours/fracture_pair.val.json
"""
import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

from jax_assembly import geometry as g
from jax_assembly import losses, metrics
from jax_assembly.model import forward
from jax_assembly.model.refine import refine_poses
from jax_assembly.train import load_checkpoint
from jax_assembly.train.data import eval_batches, open_split


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--workdir", required=True)
    p.add_argument("--split", default="val")
    p.add_argument("--limit", type=int, default=48, help="first this many samples")
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--starts", type=int, default=24)
    p.add_argument("--fraction", type=float, default=0.2)
    p.add_argument("--prior", type=float, default=0.0)
    p.add_argument("--variants", nargs="+", default=["network", "union", "pairs"])
    p.add_argument("--out")
    args = p.parse_args()
    params, config = load_checkpoint(args.workdir)
    if not config.model.pair_match:
        raise SystemExit(f"{args.workdir}: the model has no pair head (model.pair_match=0)")
    radius = config.loss.contact_radius
    net = jax.jit(lambda pts, m: forward(params, pts, m, config.model, refine=False))
    refine = jax.jit(refine_poses, static_argnames=("iters", "fraction", "starts", "greedy", "prior"))
    ds = open_split(config.data, args.split, seed=12345, rotation=config.data.eval_rotation)
    pa = {v: [] for v in args.variants}
    pa_star = {v: [] for v in args.variants}
    secs = {v: 0.0 for v in args.variants}
    right, chance, n_done = [], [], 0
    for batch in eval_batches(ds, args.batch, epochs=1)():
        if n_done >= args.limit:
            break
        pts, mask, R, t = (jnp.asarray(batch[k]) for k in ("points", "mask", "rot", "trans"))
        out = net(pts, mask)
        labels = np.asarray(losses.pair_contact_labels(g.apply_pose(R, t, pts), mask, radius))   # B x P x P x N
        log_p = np.asarray(out["pair_log_p"])
        one = labels.sum(2) == 1                                                                # meets exactly one part
        truth = labels.argmax(2)
        guess = log_p.argmax(2)
        right.append((guess == truth)[one])
        partners = np.asarray(mask).sum(1)[:, None, None] - 1                                   # B x 1 x 1
        chance.append(np.broadcast_to(1.0 / np.maximum(partners, 1), one.shape)[one])
        for v in args.variants:
            t0 = time.perf_counter()
            if v == "network":
                Rr, tr = out["rot"], out["trans"]
            else:
                pair = dict(pair_logits_BxPxPxN=out["pair_logits"]) if v == "pairs" else {}
                Rr, tr = refine(pts, mask, out["rot"], out["trans"], out["contact_logits"], iters=10,
                                fraction=args.fraction, starts=args.starts, greedy=True, prior=args.prior, **pair)
            Rr.block_until_ready()
            secs[v] += time.perf_counter() - t0
            m = metrics.object_metrics(pts, mask, Rr, tr, R, t)
            pa[v].append(np.asarray(m["pa"])), pa_star[v].append(np.asarray(m["pa_anchored"]))
        n_done += int(pts.shape[0])
        print(n_done, {v: (round(100 * float(np.mean(np.concatenate(pa[v]))), 2),
                           round(100 * float(np.mean(np.concatenate(pa_star[v]))), 2)) for v in args.variants},
              "neighbour accuracy", round(100 * float(np.mean(np.concatenate(right))), 1), flush=True)
    res = {"workdir": args.workdir, "split": args.split, "samples": n_done, "starts": args.starts,
           "fraction": args.fraction, "prior": args.prior, "iters": 10,
           "neighbour_accuracy": float(np.mean(np.concatenate(right))),
           "neighbour_chance": float(np.mean(np.concatenate(chance))),
           "rows": {v: {"pa": float(np.mean(np.concatenate(pa[v]))), "pa_anchored": float(np.mean(np.concatenate(pa_star[v]))),
                        "seconds": secs[v]} for v in args.variants}}
    print(json.dumps(res, indent=1))
    if args.out:
        json.dump(res, open(args.out, "w"), indent=1)


if __name__ == "__main__":
    main()
