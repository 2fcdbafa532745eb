"""Generation cost: samples per second of every shape family (and of the categories) per task.

``python -m jax_assembly.data.cost --out docs/results/shapes/generation_cost.json`` generates,
for each family and for the 14 categories together, a small benchmark per task into a
temporary folder with :func:`~.generate.generate_benchmark` (one worker process: the rate of
one core; the generator scales over ``--workers``), and writes samples per second, the time
to draw one shape, and the samples that failed the acceptance rules. Files are written as a
real benchmark writes them, so the rates include writing the OBJ files (the cache on disk).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time

import numpy as np

from . import families as famlib
from . import generate as gen
from . import shapes

__all__ = ["measure"]


def _shape_seconds(name: str, count: int, seed: int) -> float:
    """Mean seconds to draw one shape (after one untimed draw: imports and caches warm)."""
    draw = famlib.make_family_shape if famlib.is_family(name) else shapes.make_shape
    draw(name, np.random.default_rng([seed, gen._tag(name), 10**6]))
    start = time.perf_counter()
    for i in range(count):
        rng = np.random.default_rng([seed, gen._tag(name), i])
        draw(name, rng)
    return (time.perf_counter() - start) / count


def measure(shapes_per_family: int = 6, cuts_per_shape: int = 4, seed: int = 0, max_parts: int = 8,
            names=None, wall_shapes: int = 1, log=print) -> dict:
    """Rates of every family (and ``"categories"``: one shape of each of the 14) per task, and
    of fracture samples of all six families (``wall_shapes`` shapes each) per wall style."""
    load_at_start = [round(v, 2) for v in os.getloadavg()]
    rows = []
    names = list(names or (*famlib.FAMILIES, "categories"))
    for name in names:
        cats = name == "categories"
        draw = (np.mean([_shape_seconds(c, 1, seed) for c in shapes.CATEGORIES]) if cats
                else _shape_seconds(name, shapes_per_family, seed))
        for task in gen.TASKS:
            with tempfile.TemporaryDirectory() as tmp:
                kw = dict(categories=None, num_shapes=len(shapes.CATEGORIES)) if cats else dict(
                    num_shapes=0, families=(name,), family_shapes=shapes_per_family)
                report = gen.generate_benchmark(task, tmp, seed=seed, cuts_per_shape=cuts_per_shape,
                                                max_parts=max_parts, val_fraction=0.0, test_fraction=0.0,
                                                workers=1, progress=False, **kw)
            row = {"name": name, "task": task, "shapes": report.planned // cuts_per_shape,
                   "samples_written": report.written, "samples_failed": len(report.failed),
                   "seconds": round(report.seconds, 2),
                   "samples_per_second": round(report.samples_per_second, 3),
                   "seconds_per_shape_draw": round(float(draw), 4)}
            rows.append(row)
            log(f"{name:<11} {task:<8} {row['samples_written']:>3} written {row['samples_failed']:>2} failed "
                f"{row['seconds']:>7.1f} s  {row['samples_per_second']:.2f} samples/s")
    walls = []
    for style in gen.FAMILY_WALLS if wall_shapes > 0 else ():  # each fracture wall style, over all six families
        with tempfile.TemporaryDirectory() as tmp:
            report = gen.generate_benchmark("fracture", tmp, 0, seed=seed, families=famlib.FAMILIES,
                                            family_shapes=wall_shapes, cuts_per_shape=cuts_per_shape,
                                            max_parts=max_parts, family_walls=(style,), val_fraction=0.0,
                                            test_fraction=0.0, workers=1, progress=False)
        walls.append({"walls": style, "samples_written": report.written, "samples_failed": len(report.failed),
                      "seconds": round(report.seconds, 2), "samples_per_second": round(report.samples_per_second, 3)})
        log(f"walls {style:<7} fracture {report.written:>3} written {len(report.failed):>2} failed "
            f"{report.seconds:>7.1f} s  {report.samples_per_second:.2f} samples/s")
    return {
        "what": "generation cost per family and task: one worker process (one core), files written to disk",
        "fracture_walls": walls, "wall_shapes_per_family": wall_shapes,
        "command": "python -m jax_assembly.data.cost --out docs/results/shapes/generation_cost.json",
        "shapes_per_family": shapes_per_family, "cuts_per_shape": cuts_per_shape, "seed": seed,
        "fracture_parts": [2, max_parts], "mating_cut_types_of_families": list(gen.cuts.CUT_TYPES),
        "fracture_walls_of_families": list(gen.FAMILY_WALLS),
        "generator_version": gen.GENERATOR_VERSION, "manifold3d": gen._manifold3d_version(),
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                    "load_average_at_start": load_at_start, "load_average_at_end": [round(v, 2) for v in os.getloadavg()]},
        "rows": rows,
    }


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m jax_assembly.data.cost", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", help="JSON file to write (default: print only)")
    p.add_argument("--shapes", type=int, default=6, help="shapes per family (default 6)")
    p.add_argument("--cuts-per-shape", type=int, default=4, help="samples per shape (default 4)")
    p.add_argument("--names", nargs="+", default=None, help="families (and/or 'categories') to measure")
    p.add_argument("--wall-shapes", type=int, default=1, help="shapes per family of the wall-style rows (default 1)")
    a = p.parse_args(argv)
    result = measure(a.shapes, a.cuts_per_shape, names=a.names, wall_shapes=a.wall_shapes)
    if a.out:
        os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
        with open(a.out, "w", encoding="utf-8") as fh:
            json.dump(result, fh, indent=1, sort_keys=True)
            fh.write("\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
