#!/usr/bin/env python3
"""A/B of ``model.encoder_chunk`` on bin/bench's training step of the paper architecture: every
chunk size compiled in one process, calls interleaved (so all see the same machine load), medians
of the wall time and of this process's CPU time; per variant also the compiled step's temporary
buffers (``memory_analysis``, a property of the program, not of the load) and, with ``--rss``, the
peak RSS of a separate process running the step at 8 objects x 8 parts (what bin/bench reports).

    python scripts/performance/ab_encoder_chunk.py [--chunks 0 4 8] [--objects 4] [--parts 8] [--reps 5]
        [--rss] [--out ab.json]

Chunk 0 is the default (every part in one vmapped call); ``c > 0`` encodes the parts ``c`` at a
time, each chunk rematerialised in the backward pass (jax_assembly.model.core.encode_parts).
"""
import argparse
import dataclasses
import json
import os
import sys

import jax

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from common import interleaved_medians  # noqa: E402  (scripts/common.py)

from jax_assembly.bench import peak_rss_gb, synthetic_batch  # noqa: E402
from jax_assembly.config import Config, DataConfig  # noqa: E402
from jax_assembly.train import create_state  # noqa: E402
from jax_assembly.train.step import train_step  # noqa: E402


def _config(chunk, parts):
    base = Config(name="bench", data=DataConfig(num_points=512, max_parts=parts))  # bin/bench's default
    return dataclasses.replace(base, model=dataclasses.replace(base.model, encoder_chunk=chunk))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--chunks", type=int, nargs="+", default=[0, 4, 8])
    ap.add_argument("--objects", type=int, default=4)
    ap.add_argument("--parts", type=int, default=8)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--rss", action="store_true", help="also the peak RSS at 8 x 8 parts (one process each)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    B, P = args.objects, args.parts
    batch = jax.device_put(synthetic_batch(B, P, 512))
    calls, temp = {}, {}
    for c in args.chunks:
        config = _config(c, P)
        state = create_state(jax.random.PRNGKey(0), config)
        step = jax.jit(lambda s, b, config=config: train_step(s, b, config)).lower(state, batch).compile()
        temp[c] = step.memory_analysis().temp_size_in_bytes / 1e9
        calls[f"chunk {c}"] = lambda step=step, state=state: step(state, batch)[1]
    res = interleaved_medians(calls, args.reps)
    base = res[f"chunk {args.chunks[0]}"]
    for c in args.chunks:
        r = res[f"chunk {c}"]
        r["temp_gb"] = temp[c]
        r["wall_ratio"], r["cpu_ratio"] = r["wall_ms"] / base["wall_ms"], r["cpu_ms"] / base["cpu_ms"]
        if args.rss:
            r["peak_rss_gb_8x8"] = peak_rss_gb(_config(c, 8), 8, 8)
        print(f"chunk {c:3d}: wall {r['wall_ms']:8.1f} ms ({r['wall_ratio']:.2f}x)  cpu {r['cpu_ms']:8.1f} ms "
              f"({r['cpu_ratio']:.2f}x)  temp {temp[c]:.2f} GB" +
              (f"  peak RSS 8x8 {r['peak_rss_gb_8x8']:.2f} GB" if args.rss else ""), flush=True)
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"args": vars(args), "results": res}, f, indent=1)


if __name__ == "__main__":
    main()
