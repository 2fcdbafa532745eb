#!/usr/bin/env python3
"""Where a training step (or ``ja.assemble``) spends its time: an XLA profiler trace of a few
calls, summed per compiled operation (thunk) and printed largest first, with the HLO text of the
biggest fusions' roots so they can be traced back to the model's code.

    python scripts/performance/profile_step.py [--preset mating_paper] [--what train|assemble]
        [--objects 4] [--parts 8] [--reps 3] [--top 40] [--set KEY=VALUE ...] [--out profile.json]

It uses random parts and the compiled step at ``bin/bench``'s shapes. The sums
are wall time inside each operation on the calling thread pool; on a shared machine they carry
its load, so read them as shares of the step, not as absolute times.
"""
import argparse
import collections
import dataclasses
import glob
import gzip
import json
import os
import re
import tempfile
import time

import jax
import numpy as np

import jax_assembly as ja
from jax_assembly.bench import synthetic_batch
from jax_assembly.config import override
from jax_assembly.model import forward, model_config
from jax_assembly.presets import get
from jax_assembly.train import create_state
from jax_assembly.train.step import train_step


def _events(trace_dir):
    path = glob.glob(os.path.join(trace_dir, "**", "perfetto_trace.json.gz"), recursive=True)[0]
    d = json.load(gzip.open(path))
    return d["traceEvents"] if isinstance(d, dict) else d


def _hlo_roots(hlo_text):
    """``{computation or instruction name: one-line summary}`` of the fusions in an HLO module."""
    out = {}
    for m in re.finditer(r"^\s*(%?[\w.\-]+) = (\S+) (fusion|sort|gather|scatter|dot|custom-call|copy|transpose|reduce)\((.*)$",
                         hlo_text, re.M):
        name = m.group(1).lstrip("%")
        out[name] = f"{m.group(3)} -> {m.group(2)}"
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="mating_paper")
    ap.add_argument("--what", choices=("train", "assemble"), default="train")
    ap.add_argument("--objects", type=int, default=4)
    ap.add_argument("--parts", type=int, default=8)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--top", type=int, default=40)
    ap.add_argument("--set", dest="assignments", action="append", default=[])
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    base = override(get(args.preset), args.assignments)
    config = dataclasses.replace(base, data=dataclasses.replace(base.data, max_parts=args.parts, num_points=512))
    B, P = args.objects, args.parts
    batch = synthetic_batch(B, P, config.data.num_points)
    if args.what == "train":
        batch = jax.device_put(batch)
        state = create_state(jax.random.PRNGKey(0), config)
        compiled = jax.jit(lambda s, b: train_step(s, b, config), donate_argnums=0,
                           compiler_options=ja.compiler_options()).lower(state, batch).compile()
        holder = {"s": state}

        def call():
            holder["s"], m = compiled(holder["s"], batch)
            return m
    else:
        params = ja.init_params(jax.random.PRNGKey(0), config)
        cfg = model_config(config)
        compiled = jax.jit(lambda p, x, m: (lambda o: (o["rot"], o["trans"]))(forward(p, x, m, cfg)),
                           compiler_options=ja.compiler_options()).lower(params, batch["points"], batch["mask"]).compile()

        def call():  # ja.assemble's computation (its jitted forward pass)
            return compiled(params, batch["points"], batch["mask"])
    jax.block_until_ready(call())
    jax.block_until_ready(call())
    ts = []
    for _ in range(args.reps):
        t = time.perf_counter()
        jax.block_until_ready(call())
        ts.append(time.perf_counter() - t)
    trace_dir = tempfile.mkdtemp(prefix="profile_step_")
    with jax.profiler.trace(trace_dir, create_perfetto_trace=True):
        for _ in range(args.reps):
            jax.block_until_ready(call())
    total = collections.Counter()
    count = collections.Counter()
    for e in _events(trace_dir):
        if e.get("ph") != "X":
            continue
        name = e["name"]
        if name.startswith("$") or "Pjit" in name or "PjRt" in name or name.startswith("ThunkExecutor"):
            continue
        total[name] += e.get("dur", 0.0) / 1000.0 / args.reps
        count[name] += 1
    roots = _hlo_roots(compiled.as_text()) if compiled is not None else {}
    kinds = collections.Counter()
    for name, ms in total.items():
        kinds[re.sub(r"[.\d]+$", "", name)] += ms
    summed = sum(total.values())
    print(f"{args.what} {args.preset} {B}x{P}x512: median {1000 * np.median(ts):.1f} ms per call; "
          f"{summed:.1f} ms in {len(total)} traced operations")
    print("by kind:", ", ".join(f"{k} {v:.1f}" for k, v in kinds.most_common(12)))
    for name, ms in total.most_common(args.top):
        print(f"{ms:8.2f} ms  {100 * ms / summed:5.1f} %  x{count[name] // args.reps:<3d} {name}  {roots.get(name, '')}")
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"median_ms": 1000 * float(np.median(ts)), "ops_ms": dict(total.most_common()),
                       "hlo": compiled.as_text() if compiled is not None else None}, f)


if __name__ == "__main__":
    main()
