#!/usr/bin/env python3
"""A/B of XLA:CPU compiler options on bin/bench's training step and ``ja.assemble``: every variant
compiled in one process, calls interleaved (so all see the same machine load), medians of the wall
time and of this process's CPU time (less sensitive to other jobs on a shared machine).

    python scripts/performance/ab_compiler_options.py [--preset mating_paper] [--objects 4] [--parts 8] [--reps 5]
        [--what train assemble] [--out ab.json]

Variants: ``dot`` (YNNPACK for matrix products only: jax_assembly._jit's default), ``none`` (no
YNNPACK fusions: XLA's own kernels for everything).
"""
import argparse
import dataclasses
import json
import os
import sys

import jax

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from common import add_ab_arguments, interleaved_medians  # noqa: E402  (scripts/common.py)

from jax_assembly.bench import synthetic_batch  # noqa: E402
from jax_assembly.model import forward, model_config  # noqa: E402
from jax_assembly.presets import get  # noqa: E402
from jax_assembly.train import create_state  # noqa: E402
from jax_assembly.train.step import train_step  # noqa: E402

VARIANTS = {"dot": {"xla_cpu_experimental_ynn_fusion_type": "LIBRARY_FUSION_TYPE_INDIVIDUAL_DOT"},
            "none": {"xla_cpu_experimental_ynn_fusion_type": ""}}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_ab_arguments(ap)
    args = ap.parse_args(argv)
    base = get(args.preset)
    config = dataclasses.replace(base, data=dataclasses.replace(base.data, max_parts=args.parts, num_points=512))
    B, P = args.objects, args.parts
    batch = jax.device_put(synthetic_batch(B, P, 512))
    one = jax.device_put(synthetic_batch(1, P, 512))
    calls = {}
    for name, opts in VARIANTS.items():
        if "train" in args.what:
            state = create_state(jax.random.PRNGKey(0), config)
            step = jax.jit(lambda s, b: train_step(s, b, config), compiler_options=opts).lower(state, batch).compile()
            holder = {"s": state}

            def call(step=step, holder=holder):
                holder["s"], m = step(holder["s"], batch)
                return m
            calls[f"train/{name}"] = call
        if "assemble" in args.what:
            params = create_state(jax.random.PRNGKey(0), config).params
            cfg = model_config(config)
            fwd = jax.jit(lambda p, x, m: forward(p, x, m, cfg)["rot"], compiler_options=opts).lower(
                params, one["points"], one["mask"]).compile()
            calls[f"assemble/{name}"] = lambda fwd=fwd, params=params: fwd(params, one["points"], one["mask"])
    res = interleaved_medians(calls, args.reps)
    for n, r in res.items():
        print(f"{n:20s} wall {r['wall_ms']:9.1f} ms   cpu {r['cpu_ms']:9.1f} ms")
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"args": vars(args), "results": res}, f, indent=1)


if __name__ == "__main__":
    main()
