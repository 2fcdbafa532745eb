#!/usr/bin/env python3
"""How well a model with ``model.contact_head`` finds the fracture surface: on a split (fresh
points and rotations), per part, the share of its top-K contact logits that are true contact
points (precision at K; K = 15 % of the points, the refinement's contact set), the share of its
true contact points among them (recall), and the share of true contact points overall (what a
random choice of K points would reach as precision).

    python scripts/together/contact_quality.py --workdir runs/probe14_contact --split train --repeats 2
"""
import argparse
import json

import jax
import jax.numpy as jnp
import numpy as np

from jax_assembly import geometry as g
from jax_assembly import losses
from jax_assembly.model import forward
from jax_assembly.train import load_checkpoint
from jax_assembly.train.data import eval_batches, open_split


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--workdir", required=True)
    p.add_argument("--split", default="train")
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--fraction", type=float, default=0.15)
    p.add_argument("--out")
    args = p.parse_args()
    params, config = load_checkpoint(args.workdir)
    if not config.model.contact_head:
        raise SystemExit(f"{args.workdir}: the model has no contact head (model.contact_head=False)")
    radius = config.loss.contact_radius

    @jax.jit
    def score(batch):
        out = forward(params, batch["points"], batch["mask"], config.model, refine=False)
        labels = losses.contact_labels(g.apply_pose(batch["rot"], batch["trans"], batch["points"]), batch["mask"],
                                       radius)
        n = batch["points"].shape[2]
        k = max(4, int(round(args.fraction * n)))
        _, idx = jax.lax.top_k(out["contact_logits"], k)
        hit = jnp.take_along_axis(labels, idx, axis=-1).sum(-1)
        return hit / k, hit / jnp.maximum(labels.sum(-1), 1), labels.mean(-1)

    prec, rec, base = [], [], []
    ds = open_split(config.data, args.split, seed=12345, rotation=config.data.eval_rotation)
    for batch in eval_batches(ds, config.data.eval_batch_size, epochs=args.repeats)():
        arrays = {k: jnp.asarray(batch[k]) for k in ("points", "mask", "rot", "trans")}
        pr, rc, bs = (np.asarray(x) for x in score(arrays))
        m = np.asarray(batch["mask"])
        prec.append(pr[m]), rec.append(rc[m]), base.append(bs[m])
    res = {"parts": int(sum(len(x) for x in prec)), "precision_at_k": float(np.mean(np.concatenate(prec))),
           "recall_at_k": float(np.mean(np.concatenate(rec))), "contact_share": float(np.mean(np.concatenate(base))),
           "fraction": args.fraction, "radius": radius, "workdir": args.workdir, "split": args.split}
    print(json.dumps(res, indent=1))
    if args.out:
        json.dump(res, open(args.out, "w"), indent=1)


if __name__ == "__main__":
    main()
