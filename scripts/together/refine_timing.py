#!/usr/bin/env python3
"""Time of the contact refinement's searches alone, per sample, in one run: the search part by
part, the greedy assembly and the greedy assembly with its overlap penalty, on random two-part
inputs of the mating benchmark's size (8 samples of 2 x 512 points, 10 rounds, top 30 %, 48
starts); the median of ``--reps`` compiled calls.

    python scripts/together/refine_timing.py --out docs/results/together/neighbours/refine_timing.json
"""
import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial.transform import Rotation

from jax_assembly.solve import refine_poses


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--reps", type=int, default=5)
    p.add_argument("--out")
    args = p.parse_args()
    rng = np.random.default_rng(0)
    B, P, N = 8, 2, 512
    pts = jnp.asarray(0.2 * rng.normal(size=(B, P, N, 3)), jnp.float32)
    mask = jnp.ones((B, P), bool)
    R = jnp.asarray(Rotation.random(B * P, random_state=1).as_matrix().reshape(B, P, 3, 3), jnp.float32)
    t = jnp.asarray(0.1 * rng.normal(size=(B, P, 3)), jnp.float32)
    logits = jnp.asarray(rng.normal(size=(B, P, N)), jnp.float32)
    run = jax.jit(refine_poses, static_argnames=("iters", "fraction", "starts", "greedy", "prior", "overlap"))
    variants = {"search": dict(starts=48), "greedy": dict(starts=48, greedy=True),
                "greedy_overlap": dict(starts=48, greedy=True, overlap=1.0)}
    res = {}
    for name, kw in variants.items():
        run(pts, mask, R, t, logits, iters=10, fraction=0.3, **kw)[0].block_until_ready()   # compile
        times = []
        for _ in range(args.reps):
            t0 = time.perf_counter()
            run(pts, mask, R, t, logits, iters=10, fraction=0.3, **kw)[0].block_until_ready()
            times.append(time.perf_counter() - t0)
        res[name] = float(np.median(times)) / B
    out = {"seconds_per_sample": res, "greedy_over_search": res["greedy"] / res["search"],
           "overlap_over_greedy": res["greedy_overlap"] / res["greedy"], "batch": B, "points": N, "reps": args.reps,
           "device": jax.devices()[0].device_kind}
    print(json.dumps(out, indent=1))
    if args.out:
        json.dump(out, open(args.out, "w"), indent=1)


if __name__ == "__main__":
    main()
