#!/usr/bin/env python3
"""A/B of the EdgeConv's max over neighbours: ``jnp.max(jnp.take(y, idx), axis=1)`` (autodiff
scatters an ``[N, k, C]`` gradient) against ``jax_assembly.graph.neighbor_max`` (the same value,
a gradient that scatters one ``[N, C]`` array). One process, interleaved calls, median ms.

    python scripts/performance/neighbor_max_ab.py [--points 256] [--k 16] [--channels 32] [--batch 32] [--reps 7]

It times the operation alone, at the frame-averaged encoder's shapes (``batch`` point sets of
``points`` x ``channels``, each with a ``k``-neighbour graph). The committed
docs/results/bench/neighbor_max_ab.json measured the whole generator loss of the mating recipe
(8 objects x 2 parts x 256 points) when the change was made: gradient 641 -> 308 ms.
"""
import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

import jax_assembly as ja
from jax_assembly.graph import neighbor_max


def gather_then_max(y_NxC, idx_Nxk):
    return jnp.max(jnp.take(y_NxC, idx_Nxk, axis=0), axis=1)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=256)
    ap.add_argument("--k", type=int, default=16)
    ap.add_argument("--channels", type=int, default=32)
    ap.add_argument("--batch", type=int, default=32, help="point sets per call (objects x parts x 4 frames)")
    ap.add_argument("--reps", type=int, default=7)
    args = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    B, N, k, C = args.batch, args.points, args.k, args.channels
    y = jnp.asarray(rng.normal(size=(B, N, C)), jnp.float32)
    idx = jnp.asarray(rng.integers(0, N, size=(B, N, k)), jnp.int32)
    w = jnp.asarray(rng.normal(size=(C,)), jnp.float32)
    opts = ja.compiler_options()
    fns = {}
    for name, op in (("gather_then_max", gather_then_max), ("neighbor_max", neighbor_max)):
        def loss(y, op=op):
            return jnp.sum(jax.nn.leaky_relu(jax.vmap(op)(y, idx), 0.2) * w)
        f, g = jax.jit(loss, compiler_options=opts), jax.jit(jax.grad(loss), compiler_options=opts)
        jax.block_until_ready(f(y))
        jax.block_until_ready(g(y))
        fns[name] = (f, g)
    times = {n: {"fwd": [], "grad": []} for n in fns}
    for _ in range(args.reps):  # interleaved, so both see the same machine load
        for n, (f, g) in fns.items():
            t = time.perf_counter()
            jax.block_until_ready(f(y))
            times[n]["fwd"].append(time.perf_counter() - t)
            t = time.perf_counter()
            jax.block_until_ready(g(y))
            times[n]["grad"].append(time.perf_counter() - t)
    out = {n: {key: round(1000 * float(np.median(v)), 3) for key, v in d.items()} for n, d in times.items()}
    out["grad_speedup"] = round(out["gather_then_max"]["grad"] / max(out["neighbor_max"]["grad"], 1e-9), 2)
    g0, g1 = fns["gather_then_max"][1](y), fns["neighbor_max"][1](y)
    out["max_grad_diff"] = float(jnp.max(jnp.abs(g0 - g1)))
    out["setup"] = (f"{B} point sets x {N} points x {C} channels, k = {k}; median of {args.reps} interleaved calls, ms")
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
