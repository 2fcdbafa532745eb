"""What the study scripts share: the repository's folders and a run's training record.

The scripts live one folder a study below ``scripts/`` (scripts/README.md); one that needs this
module puts ``scripts/`` on its path first::

    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    from common import RESULTS, add_ab_arguments, interleaved_medians, train_record, write_json
"""
import json
import os
import sys
import time

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RESULTS = os.path.join(REPO, "docs", "results")
if REPO not in sys.path:
    sys.path.insert(0, REPO)  # the package, also where it is not installed


def train_record(name, folder):
    """(steps trained, wall minutes of training) from ``<folder>/<name>.metrics.jsonl``: the train
    records' times only (validation records carry their own evaluation time)."""
    path = os.path.join(folder, f"{name}.metrics.jsonl")
    if not os.path.exists(path):
        return None, None
    recs = [json.loads(l) for l in open(path) if l.strip()]
    train = [r for r in recs if r["split"] == "train"]
    return (train[-1]["step"] if train else None), sum(r.get("time", 0.0) for r in train) / 60.0


def write_json(path, doc):
    """Write ``doc`` to ``path`` (indented), making its folder first."""
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    with open(path, "w") as f:
        json.dump(doc, f, indent=1)


def interleaved_medians(calls, reps):
    """Time every callable of ``calls`` (name -> function returning jax arrays) ``reps`` times,
    alternating between them after one warm-up call each, so that a shared machine's load falls
    on all of them alike -> ``{name: {"wall_ms", "cpu_ms"}}`` (medians; cpu: this process's)."""
    import jax
    import numpy as np
    for c in calls.values():
        jax.block_until_ready(c())
    wall = {n: [] for n in calls}
    cpu = {n: [] for n in calls}
    for _ in range(reps):
        for n, c in calls.items():
            t, p = time.perf_counter(), time.process_time()
            jax.block_until_ready(c())
            wall[n].append(time.perf_counter() - t)
            cpu[n].append(time.process_time() - p)
    return {n: {"wall_ms": 1000 * float(np.median(wall[n])), "cpu_ms": 1000 * float(np.median(cpu[n]))} for n in calls}


def add_ab_arguments(ap):
    """The options of the interleaved A/B timings (scripts/performance/ab_*.py): the preset, the
    batch (objects x parts, 512 points), repetitions, what to time (train step, assemble), JSON out."""
    ap.add_argument("--preset", default="mating_paper")
    ap.add_argument("--objects", type=int, default=4)
    ap.add_argument("--parts", type=int, default=8)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--what", nargs="+", default=["train", "assemble"])
    ap.add_argument("--out", default=None)


def open_benchmark_split(preset, root, split):
    """The dataset split ``split`` of ``preset``'s benchmark (``root``: another folder than the
    preset's), generating the benchmark first when its split file is missing."""
    import dataclasses
    from jax_assembly import presets
    from jax_assembly.train.data import ensure_benchmark, open_split
    cfg = presets.get(preset)
    if root:
        cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, root=root))
    if not os.path.isfile(os.path.join(cfg.data.root, f"{cfg.data.subset_name}.{split}.txt")):
        ensure_benchmark(cfg.data)
    return open_split(cfg.data, split)
