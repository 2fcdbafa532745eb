#!/usr/bin/env python3
"""How well a shipped contact head finds the fracture surface on two sets of samples: the
checkpoint's stored test samples (``samples.npz``, the benchmark) and a Breaking-Bad-layout
folder (e.g. ``scripts/together/make_external_probe.py``'s shapes the generator never makes). For each
part, the top ``fraction`` of its points by contact logit are compared with the true contact
points (``losses.contact_labels``, radius 0.04): the precision of that top set, the precision a
random choice would have (the contact share) and the share of the true contact points the top
set holds (recall).

    python scripts/together/contact_transfer.py mating_object data/external external --repeats 8 --out docs/results/together/external/contact_transfer.json

``--split`` takes several splits of the folder (one row each); a checkpoint that is not shipped
(a run directory or checkpoint path) has no stored samples, so its rows are the folder's only.
Samples go through the network ``--chunk`` objects at a time.
"""
import argparse
import os
import sys


import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from common import write_json  # noqa: E402  (scripts/common.py)
import jax_assembly as ja  # noqa: E402
from jax_assembly import geometry as g
from jax_assembly import losses
from jax_assembly.data import open_dataset
from jax_assembly.model import forward
from jax_assembly.pretrained import pretrained_path


def _chunked_scores(params, config, ds, fraction, radius, chunk):
    parts = [_scores(params, config, ds.batch(np.arange(i, min(i + chunk, len(ds))), epoch=0), fraction, radius)
             for i in range(0, len(ds), chunk)]
    return tuple(np.concatenate(a) for a in zip(*parts))


def _scores(params, config, batch, fraction, radius):
    pts, mask = jnp.asarray(batch["points"]), jnp.asarray(batch["mask"])
    gt = g.apply_pose(jnp.asarray(batch["rot"]), jnp.asarray(batch["trans"]), pts)
    labels = np.asarray(losses.contact_labels(gt, mask, radius))
    logits = np.asarray(forward(params, pts, mask, config, refine=False)["contact_logits"])
    k = max(1, int(round(fraction * pts.shape[2])))
    top = np.argsort(-logits, axis=-1)[..., :k]
    found = np.take_along_axis(labels, top, axis=-1).sum(-1)
    m = np.asarray(mask, bool)
    return found[m] / k, labels.mean(-1)[m], found[m] / np.maximum(labels.sum(-1)[m], 1)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoint")
    p.add_argument("root")
    p.add_argument("subset")
    p.add_argument("--split", nargs="+", default=["test"])
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--fraction", type=float, default=0.3)
    p.add_argument("--radius", type=float, default=0.04)
    p.add_argument("--chunk", type=int, default=32)
    p.add_argument("--out")
    args = p.parse_args()
    params, config = ja.load_checkpoint(args.checkpoint)
    rows = {}
    if not os.path.exists(args.checkpoint):  # a shipped name: its stored test samples too
        stored = dict(np.load(os.path.join(os.path.dirname(pretrained_path(args.checkpoint)), "samples.npz")))
        rows["benchmark (stored test samples)"] = _scores(params, config, stored, args.fraction, args.radius)
    for split in args.split:
        draws = []
        for r in range(args.repeats):
            ds = open_dataset(args.root, subset=args.subset, split=split, num_points=config.data.num_points,
                              seed=r, rotation="so3")
            draws.append(_chunked_scores(params, config, ds, args.fraction, args.radius, args.chunk))
        rows[f"{args.subset} ({split}, {args.repeats} draws)"] = tuple(np.concatenate(a) for a in zip(*draws))
    out = {"checkpoint": args.checkpoint, "fraction": args.fraction, "radius": args.radius, "rows": {}}
    for name, (h, s, r) in rows.items():
        out["rows"][name] = dict(parts=int(len(h)), top_precision=float(h.mean()), contact_share=float(s.mean()),
                                 top_recall=float(r.mean()))
        print(f"{name}: {len(h)} parts, precision of the top {args.fraction:.0%} {h.mean():.3f} "
              f"(a random choice: the contact share {s.mean():.3f}), share of the contact points in it {r.mean():.3f}")
    if args.out:
        write_json(args.out, out)


if __name__ == "__main__":
    main()
