#!/usr/bin/env python3
"""A/B of this checkout against an earlier commit, in one process: bin/bench's training step
(and the forward pass of ``ja.assemble``) of both, calls interleaved so that both see the same
machine load; medians of the wall time and of this process's CPU time (the latter is less
sensitive to other jobs on a shared machine).

    python scripts/performance/ab_revisions.py REV [--preset mating_paper] [--objects 4] [--parts 8]
        [--reps 5] [--what train assemble] [--out ab.json]

The package at ``REV`` (``git archive``) is imported under another name next to the checkout's,
which works because the package's training path imports itself only relatively.
"""
import argparse
import dataclasses
import importlib
import io
import json
import os
import subprocess
import sys
import tarfile
import tempfile

import jax

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from common import add_ab_arguments, interleaved_medians  # noqa: E402  (scripts/common.py)

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _import_revision(rev):
    tmp = tempfile.mkdtemp(prefix="ab_rev_")
    data = subprocess.run(["git", "-C", ROOT, "archive", rev, "jax_assembly"], capture_output=True, check=True).stdout
    tarfile.open(fileobj=io.BytesIO(data)).extractall(tmp, filter="data")
    name = "jax_assembly_" + "".join(ch for ch in rev if ch.isalnum())
    os.rename(os.path.join(tmp, "jax_assembly"), os.path.join(tmp, name))
    sys.path.insert(0, tmp)
    return name


def _batch_fn(bench):
    """The revision's random-batch helper (``synthetic_batch``; ``_synthetic_batch`` before it was public)."""
    return getattr(bench, "synthetic_batch", None) or bench._synthetic_batch


def _calls(pkg, preset, B, P, what):
    presets = importlib.import_module(pkg + ".presets")
    bench = importlib.import_module(pkg + ".bench")
    train = importlib.import_module(pkg + ".train")
    step_mod = importlib.import_module(pkg + ".train.step")
    core = importlib.import_module(pkg + ".model.core")
    jit = importlib.import_module(pkg + "._jit").jit
    base = presets.get(preset)
    config = dataclasses.replace(base, data=dataclasses.replace(base.data, max_parts=P, num_points=512))
    out = {}
    if "train" in what:
        batch = jax.device_put(_batch_fn(bench)(B, P, 512))
        state = train.create_state(jax.random.PRNGKey(0), config)
        step = jit(lambda s, b: step_mod.train_step(s, b, config), donate_argnums=0).lower(state, batch).compile()
        holder = {"s": state}

        def train_call():
            holder["s"], m = step(holder["s"], batch)
            return m
        out["train"] = train_call
    if "assemble" in what:
        one = jax.device_put(_batch_fn(bench)(1, P, 512))
        params = train.create_state(jax.random.PRNGKey(0), config).params
        cfg = core.model_config(config)
        fwd = jit(lambda p, x, m: (lambda o: (o["rot"], o["trans"]))(core.forward(p, x, m, cfg))).lower(
            params, one["points"], one["mask"]).compile()
        out["assemble"] = lambda: fwd(params, one["points"], one["mask"])
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("rev", help="the earlier commit (the 'base' side)")
    add_ab_arguments(ap)
    args = ap.parse_args(argv)
    sys.path.insert(0, ROOT)
    sides = {"base": _import_revision(args.rev), "head": "jax_assembly"}
    calls = {}
    for side, pkg in sides.items():
        for what, c in _calls(pkg, args.preset, args.objects, args.parts, args.what).items():
            calls[f"{what}/{side}"] = c
    res = interleaved_medians(calls, args.reps)
    for n, r in res.items():
        print(f"{n:16s} wall {r['wall_ms']:9.1f} ms   cpu {r['cpu_ms']:9.1f} ms")
    for what in args.what:
        b, h = res[f"{what}/base"], res[f"{what}/head"]
        print(f"{what}: base/head wall {b['wall_ms'] / h['wall_ms']:.2f}x, cpu {b['cpu_ms'] / h['cpu_ms']:.2f}x")
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"rev": args.rev, "head": subprocess.run(["git", "-C", ROOT, "rev-parse", "HEAD"], capture_output=True,
                                                                 text=True).stdout.strip(),
                       "args": vars(args), "results": res}, f, indent=1)


if __name__ == "__main__":
    main()
