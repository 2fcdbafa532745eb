#!/usr/bin/env python3
"""Is the translation held back by the rotation? A checkpoint's test-split parts binned by
their rotation error (geodesic distance, after the azimuth-free turn the loss uses for
surfaces of revolution), with the translation error of each bin against putting the part
at the object's centre. The recipe's head predicts ``t = -R u``, so a wrong ``R`` carries
``t`` off in direction whatever ``u`` is.

    python scripts/symmetry/translation_by_rotation.py mating docs/results/analysis/translation_by_rotation.json
"""
import json
import sys

import jax
import jax.numpy as jnp
import numpy as np

from jax_assembly import losses
from jax_assembly.geometry import geodesic_distance
from jax_assembly.model import assemble
from jax_assembly.train import load_checkpoint
from jax_assembly.train.data import open_split

BINS = (0.0, 0.25, 0.5, 1.0, 2.0, np.pi + 1e-6)


def main(checkpoint="mating", out=None, split="test"):
    params, cfg = load_checkpoint(checkpoint)
    ds = open_split(cfg.data, split, seed=12345)
    free_cats = set(cfg.loss.azimuth_free)
    gd, err, norm = [], [], []
    for b in ds.batches(16, 0, drop_last=False):
        pts, mask = jnp.asarray(b["points"]), jnp.asarray(b["mask"])
        R, t = assemble(params, pts, mask, cfg)
        Rg, tg = jnp.asarray(b["rot"]), jnp.asarray(b["trans"])
        free = jnp.asarray([c in free_cats for c in b["category"]])
        R, t = losses.best_azimuth(R, t, Rg, tg, mask, free)
        m = np.asarray(mask, bool)
        gd += list(np.asarray(geodesic_distance(R, Rg))[m])
        err += list(np.linalg.norm(np.asarray(t - tg), axis=-1)[m])
        norm += list(np.linalg.norm(np.asarray(tg), axis=-1)[m])
    gd, err, norm = map(np.asarray, (gd, err, norm))
    rows = []
    print(f"{checkpoint} on {split}: {len(gd)} parts; |t - t_gt| (median) by rotation error")
    print(f"{'GD bin (rad)':>14s} {'parts':>6s} {'model':>8s} {'centre':>8s}")
    for lo, hi in zip(BINS[:-1], BINS[1:]):
        sel = (gd >= lo) & (gd < hi)
        if not sel.any():
            continue
        row = {"gd_lo": lo, "gd_hi": float(hi), "parts": int(sel.sum()), "model_median": float(np.median(err[sel])),
               "centre_median": float(np.median(norm[sel]))}
        rows.append(row)
        print(f"{lo:5.2f} - {hi:5.2f}  {row['parts']:6d} {row['model_median']:8.3f} {row['centre_median']:8.3f}")
    if out:
        json.dump({"checkpoint": checkpoint, "split": split, "bins": rows}, open(out, "w"), indent=1)


if __name__ == "__main__":
    if sys.argv[1:2] in (["-h"], ["--help"]):
        print(__doc__)
        raise SystemExit(0)
    main(*sys.argv[1:])
