"""``bin/bench``: speed and memory of training and inference, as JSON plus a table.

Every timing is the median of ``reps`` runs after a warm-up call; the first
call's compile time is reported separately. FLOPs come from XLA's cost
analysis of the compiled step; the matmul peak is measured in the same run.
The matching pipeline's geometric stages (:mod:`jax_assembly.solve`: pairwise hypotheses and the
global solve, given matches) are timed per object at several numbers of pieces
(``--matching-only`` runs those rows alone).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time

import numpy as np

__all__ = ["main", "run_benchmarks", "run_matching", "cut_cloud", "synthetic_batch", "peak_rss_gb", "own_peak_rss_kib",
           "MATCHING_PARTS"]


def _median_time(fn, reps):
    import jax
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t)
    return float(np.median(ts))


def _flops(compiled):
    ca = compiled.cost_analysis()
    if isinstance(ca, (list, tuple)):
        ca = ca[0] if ca else {}
    return float(ca.get("flops", float("nan"))) if ca else float("nan")


def synthetic_batch(B, P, N, seed=0):
    """Random parts in the batch contract (speed does not depend on the shapes)."""
    rng = np.random.default_rng(seed)
    from scipy.spatial.transform import Rotation
    pts = (rng.normal(size=(B, P, N, 3)) * [0.15, 0.1, 0.05]).astype(np.float32)
    rot = Rotation.random(B * P, random_state=seed).as_matrix().reshape(B, P, 3, 3).astype(np.float32)
    trans = (rng.normal(size=(B, P, 3)) * 0.2).astype(np.float32)
    return {"points": pts, "mask": np.ones((B, P), bool), "rot": rot, "trans": trans}


def matmul_peak(n=2048, reps=5):
    import jax
    import jax.numpy as jnp
    a = jax.random.normal(jax.random.PRNGKey(0), (n, n), jnp.float32)
    f = jax.jit(lambda a: a @ a)
    f(a).block_until_ready()
    return 2 * n**3 / _median_time(lambda: f(a), reps) / 1e9


def _bench_train(config, B, P, reps):
    import jax
    from ._jit import jit
    from .train.objective import generator_loss
    from .train import create_state
    from .train.step import train_step

    batch = jax.device_put(synthetic_batch(B, P, config.data.num_points))
    state = create_state(jax.random.PRNGKey(0), config)
    step = jit(lambda s, b: train_step(s, b, config), donate_argnums=0)
    t0 = time.perf_counter()
    compiled = step.lower(state, batch).compile()
    compile_s = time.perf_counter() - t0
    flops = _flops(compiled)
    holder = {"s": state}

    def one():
        holder["s"], m = compiled(holder["s"], batch)
        return m

    one()
    t_step = _median_time(one, reps)
    key = jax.random.PRNGKey(1)
    params = holder["s"].params
    fwd = jit(lambda p, b: generator_loss(p, b, key, config)[0])
    grad = jit(jax.grad(lambda g, d, b: generator_loss({**params, "gen": g, "disc": d}, b, key, config)[0]))
    jax.block_until_ready(fwd(params, batch))
    jax.block_until_ready(grad(params["gen"], params["disc"], batch))
    t_fwd = _median_time(lambda: fwd(params, batch), reps)
    t_grad = _median_time(lambda: grad(params["gen"], params["disc"], batch), reps)
    parts = B * P
    return {
        "batch": f"{B} objects x {P} parts x {config.data.num_points} points",
        "step_s": t_step, "step_per_part_s": t_step / parts, "step_per_object_s": t_step / B,
        "forward_s": t_fwd, "forward_backward_s": t_grad,
        "backward_over_forward": (t_grad - t_fwd) / t_fwd,
        "compile_s": compile_s, "step_gflop": flops / 1e9, "step_gflops_per_s": flops / t_step / 1e9,
    }


def _bench_assemble(config, B_thru, P, reps):
    import jax
    import jax_assembly as ja

    params = ja.init_params(jax.random.PRNGKey(0), config)
    one = synthetic_batch(1, P, config.data.num_points)
    t0 = time.perf_counter()
    jax.block_until_ready(ja.assemble(params, one["points"], one["mask"], config))
    compile_s = time.perf_counter() - t0
    lat = _median_time(lambda: ja.assemble(params, one["points"], one["mask"], config), reps)
    many = synthetic_batch(B_thru, P, config.data.num_points)
    jax.block_until_ready(ja.assemble(params, many["points"], many["mask"], config))
    t = _median_time(lambda: ja.assemble(params, many["points"], many["mask"], config), reps)
    return {"assemble_latency_s": lat, "assemble_compile_s": compile_s,
            "throughput_objects_per_s": B_thru / t, "throughput_batch": f"{B_thru} objects x {P} parts"}


def _bench_loading(B, P, N, reps, workdir, quick=False):
    """Sampling + batching time of the real loader on a small generated fracture benchmark."""
    from .data import generate_benchmark, open_dataset

    root = os.path.join(workdir, "bench_data")
    cats = {"categories": ["Box", "Bowl"], "num_shapes": 2} if quick else {"num_shapes": 14}
    generate_benchmark("fracture", root, seed=0, cuts_per_shape=1, min_parts=P, max_parts=P, workers=1 if quick else None,
                       val_fraction=0.5 if quick else 0.15, test_fraction=0.0, subset="bench", progress=False, **cats)
    ds = open_dataset(root, subset="bench", split="train", num_points=N, min_parts=2, max_parts=P, seed=0)
    idx = [i % len(ds) for i in range(B)]
    ds.batch(idx, 0)
    ts = []
    for e in range(reps):
        t = time.perf_counter()
        ds.batch(idx, e + 1)
        ts.append(time.perf_counter() - t)
    return float(np.median(ts))


MATCHING_PARTS = (2, 4, 8, 16, 20)
"""Numbers of pieces at which the matching rows are measured (the Breaking Bad benchmark takes
up to 20)."""


def cut_cloud(P, N, seed=0, wall=0.02):
    """``[P, N, 3]``: the unit cube cut into ``P`` pieces (the Voronoi cells of ``P`` random
    seeds), in the assembled frame. Half of a piece's ``N`` points lie within ``wall`` of one of
    its walls (its fracture surface: the walls it shares with a neighbour, where the matches are),
    the rest anywhere in the cell; drawn from a uniform cloud of ``16 P N`` points, with
    replacement where a cell holds too few."""
    rng = np.random.default_rng(seed)
    cloud = rng.uniform(-0.5, 0.5, size=(16 * P * N, 3))
    seeds = rng.uniform(-0.4, 0.4, size=(P, 3))
    d2 = np.sum((cloud[:, None] - seeds[None]) ** 2, -1)                                   # M x P
    cell = np.argmin(d2, -1)
    # distance to the wall with cell j: (|x - s_j|^2 - |x - s_i|^2) / (2 |s_i - s_j|)
    gap = np.linalg.norm(seeds[:, None] - seeds[None], axis=-1) + np.eye(P)
    to_wall = (d2 - d2[np.arange(len(cloud)), cell][:, None]) / (2 * gap[cell])
    to_wall[np.arange(len(cloud)), cell] = np.inf
    near = np.min(to_wall, -1) < wall if P > 1 else np.zeros(len(cloud), bool)
    out = np.empty((P, N, 3))
    for i in range(P):
        halves = []
        for pool, n in ((cloud[(cell == i) & near], N // 2), (cloud[(cell == i) & ~near], N - N // 2)):
            pool = pool if len(pool) else cloud[cell == i] if np.any(cell == i) else seeds[i][None]
            halves.append(pool[rng.choice(len(pool), n, replace=len(pool) < n)])
        out[i] = np.concatenate(halves)
    return out.astype(np.float32)


def _bench_matching_one(P, N, count, reps, opts, seed=0):
    import jax
    import jax.numpy as jnp
    from scipy.spatial.transform import Rotation

    from . import solve
    from ._jit import jit

    posed = cut_cloud(P, N, seed)
    rng = np.random.default_rng(seed + 1)
    rot = Rotation.random(P, random_state=seed + 2).as_matrix().astype(np.float32)      # input -> assembled
    trans = rng.normal(size=(P, 3)).astype(np.float32)
    pts = np.einsum("pji,pnj->pni", rot, posed - trans[:, None])                          # R^T (y - t)
    mask = np.ones(P, bool)
    key = jax.random.PRNGKey(seed)
    matches = jax.jit(solve.true_matches, static_argnames=("count",))(pts, mask, rot, trans, count=count, key=key)
    pair_opts = {k: opts[k] for k in ("hypotheses", "keep")}
    t0 = time.perf_counter()
    pairs = jit(lambda p, m, mt, k: solve.pair_hypotheses(p, m, mt, k, **pair_opts)).lower(pts, mask, matches, key).compile()
    hyps = jax.block_until_ready(pairs(pts, mask, matches, key))
    glob = jit(solve.global_solve).lower(pts, mask, hyps).compile()
    compile_s = time.perf_counter() - t0
    gflop_pairs, gflop_glob = _flops(pairs) / 1e9, _flops(glob) / 1e9
    sol = jax.block_until_ready(glob(pts, mask, hyps))
    # the pipeline as solve.assemble runs it (no final ICP): the two stages, one after the other
    t_all = _median_time(lambda: glob(pts, mask, pairs(pts, mask, matches, key)), reps)
    t_pairs = _median_time(lambda: pairs(pts, mask, matches, key), reps)
    t_glob = _median_time(lambda: glob(pts, mask, hyps), reps)
    # how right it is (a sanity figure, not the benchmark's subject): every piece's RMS distance
    # from where the anchor's true pose puts it, over its points
    a = int(sol.anchor)
    R_rel = np.einsum("ji,pjk->pik", rot[a], rot)                                          # G_a^-1 G_i
    t_rel = np.einsum("ji,pj->pi", rot[a], trans - trans[a])
    err = np.sqrt(np.mean(np.sum((np.einsum("pij,pnj->pni", np.asarray(sol.rot) - R_rel, pts)
                                  + (np.asarray(sol.trans) - t_rel)[:, None]) ** 2, -1), -1))
    real = np.asarray(jnp.sum(matches.weight > 0, -1))
    # the registration without matches (model.refine_register's stage, as the shipped
    # fracture_register runs it) on the same pieces, from their true contact points
    every = jax.jit(solve.true_matches)(pts, mask, rot, trans)                             # all of them
    contact = solve.contact_points(every, P, N).astype(jnp.float32)                        # [P, N]
    t0 = time.perf_counter()
    reg = jit(lambda p, m, c, k: solve.assemble_contacts(p, m, c, k, exclusive=2.0, solve_iters=0)[0].rot
              ).lower(pts, mask, contact, key).compile()
    register_compile_s = time.perf_counter() - t0
    t_reg = _median_time(lambda: reg(pts, mask, contact, key), reps)
    return {"pieces": P, "points": N, "matches_per_pair": count, "pairs": P * (P - 1) // 2,
            "register_s": t_reg, "register_compile_s": register_compile_s,
            "touching_pairs": int(np.sum(np.triu(real + real.T, 1) > 0)),
            "s_per_object": t_all, "pair_hypotheses_s": t_pairs, "global_solve_s": t_glob, "compile_s": compile_s,
            "gflop": gflop_pairs + gflop_glob, "pair_hypotheses_gflop": gflop_pairs, "global_solve_gflop": gflop_glob,
            "placed": int(np.sum(np.asarray(sol.placed))), "within_0.05": int(np.sum(err < 0.05))}


def growth_exponent(rows) -> float:
    """The exponent ``a`` of ``seconds ~ P^a`` between the two largest numbers of pieces measured."""
    (p0, t0), (p1, t1) = [(r["pieces"], r["s_per_object"]) for r in rows[-2:]]
    return float(np.log(t1 / t0) / np.log(p1 / p0))


def run_matching(parts=MATCHING_PARTS, num_points=512, count=20, reps=5, hypotheses=128, keep=4):
    """The matching rows: for each number of pieces, :func:`cut_cloud` with uniformly random input
    poses, the true matches (``count`` per pair and direction, :func:`jax_assembly.solve.true_matches`),
    then the seconds per object of :func:`jax_assembly.solve.assemble` (pairwise hypotheses plus the
    global solve, jitted, after compile) and of each stage alone, and XLA's count of the compiled
    pipeline's floating-point operations (``gflop``: what the load of a shared machine does not
    change); ``placed`` and ``within_0.05``
    (pieces whose solved pose is within 0.05 RMS of the truth, relative to the anchor) say the solve
    did its work. ``growth_exponent``: :func:`growth_exponent`. ``register_s``: the seconds per
    object of the registration without matches on the same pieces from their true contact points
    (:func:`jax_assembly.solve.assemble_contacts`, as ``model.refine_register`` runs it)."""
    opts = {"hypotheses": hypotheses, "keep": keep}
    rows = [_bench_matching_one(P, num_points, count, reps, opts) for P in parts]
    return {"rows": rows, "hypotheses": hypotheses, "keep": keep,
            "growth_exponent": growth_exponent(rows) if len(rows) > 1 else float("nan")}


_RSS_SCRIPT = r"""
import json, sys
sys.path.insert(0, {root!r})
import jax
from jax_assembly.bench import synthetic_batch
from jax_assembly.config import from_dict
from jax_assembly.train import create_state
from jax_assembly.train.step import train_step
config = from_dict(json.loads({cfg!r}))
batch = jax.device_put(synthetic_batch({B}, {P}, config.data.num_points))
state = create_state(jax.random.PRNGKey(0), config)
from jax_assembly._jit import jit
step = jit(lambda s, b: train_step(s, b, config), donate_argnums=0)
for _ in range(2):
    state, m = step(state, batch)
jax.block_until_ready(m)
from jax_assembly.bench import own_peak_rss_kib
print(own_peak_rss_kib())
"""


def own_peak_rss_kib() -> int:
    """This process's peak resident memory in KiB: Linux's ``VmHWM``, which starts afresh at
    ``exec``; elsewhere ``ru_maxrss`` (on Linux that one keeps the forking parent's peak across
    ``exec``, so a measuring subprocess would report its parent's memory)."""
    try:
        with open("/proc/self/status") as f:
            return next(int(line.split()[1]) for line in f if line.startswith("VmHWM:"))
    except (OSError, StopIteration):
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss


def peak_rss_gb(config, B, P) -> float:
    """Peak resident memory (GB) of a fresh process that runs two training steps of ``config`` on a
    random batch of ``B`` objects x ``P`` parts (compilation included)."""
    from .config import to_json
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    code = _RSS_SCRIPT.format(root=root, cfg=to_json(config), B=B, P=P)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=1800)
    if out.returncode != 0:
        raise RuntimeError(out.stderr[-2000:])
    return int(out.stdout.strip().splitlines()[-1]) / 1024**2  # KiB (VmHWM, ru_maxrss on Linux)


_QUICK_MATCHING = {"parts": (2, 3), "num_points": 32, "count": 4, "hypotheses": 8, "keep": 2}


def _matching_section(quick, reps, parts):
    if quick:
        kw = dict(_QUICK_MATCHING, parts=tuple(parts) if parts else _QUICK_MATCHING["parts"])
        return run_matching(reps=2, **kw)
    return run_matching(parts=tuple(parts) if parts else MATCHING_PARTS, reps=reps)


def _machine():
    import jax
    return {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
            "cpu_count": os.cpu_count(), "jax": jax.__version__, "backend": jax.default_backend(),
            "devices": [str(d) for d in jax.devices()]}


def run_benchmarks(quick=False, reps=5, workdir=None, preset=None, assignments=(), matching_parts=None,
                   matching_only=False):
    """All measurements as a dict. ``preset`` (a name of :mod:`jax_assembly.presets`) measures
    that configuration's model and point count at its recipes' batch shapes (4 objects x 8
    parts, as the fracture presets train, and 8 x 2, as the mating presets train) instead of
    the default architecture at 512 points (4 x 8 and 16 x 2). ``assignments`` (``key=value``
    strings, as ``bin/train --set``) change the measured configuration, e.g.
    ``("model.fa_width=64",)``; the batch shapes stay. The matching rows (:func:`run_matching`)
    are measured at ``matching_parts`` pieces (default :data:`MATCHING_PARTS`; ``quick``: 2 and 3
    pieces of 32 points); ``matching_only`` measures nothing else."""
    from .config import Config, DataConfig, override
    from .presets import get

    if matching_only:
        return {"machine": _machine(), "config": {"quick": quick, "matching_only": True},
                "matching": _matching_section(quick, reps, matching_parts)}

    if quick:  # the recipe's architecture at the smoke config's sizes: the machinery, compiled fast
        from .presets import RECIPE_MODEL
        base = get("smoke")
        base = dataclasses.replace(base, name="quick", model=dataclasses.replace(
            RECIPE_MODEL, k=6, feat_dim=8, fa_channels=4, fa_width=16, vn_head_channels=(8, 4), head_hidden=16))
        sizes = {"train_8": (2, 4), "train_2": (4, 2), "assemble_P": 4, "thru_B": 4, "rss": (2, 4)}
        reps = 2
    elif preset:
        base = get(preset)
        sizes = {"train_8": (4, 8), "train_2": (8, 2), "assemble_P": 8, "thru_B": 16, "rss": (8, 8)}
    else:
        base = Config(name="bench", data=DataConfig(num_points=512, max_parts=8))
        sizes = {"train_8": (4, 8), "train_2": (16, 2), "assemble_P": 8, "thru_B": 16, "rss": (8, 8)}
    base = override(base, assignments)
    cfg = lambda P: dataclasses.replace(base, data=dataclasses.replace(base.data, max_parts=P))
    workdir = workdir or tempfile.mkdtemp(prefix="jax_assembly_bench_")
    res = {
        "machine": _machine(),
        "config": {"name": base.name, "encoder": base.model.encoder, "rot_head": base.model.rot_head,
                   "num_points": base.data.num_points, "k": base.model.k,
                   "feat_dim": base.model.feat_dim, "edge_channels": base.model.edge_channels,
                   "fa_channels": base.model.fa_channels, "fa_width": base.model.fa_width, "quick": quick,
                   "overrides": list(assignments)},
        "matmul_peak_gflops_per_s": matmul_peak(512 if quick else 2048),
    }
    B, P = sizes["train_8"]
    res["train_8_parts"] = _bench_train(cfg(P), B, P, reps)
    B, P = sizes["train_2"]
    res["train_2_parts"] = _bench_train(cfg(P), B, P, reps)
    res["assemble"] = _bench_assemble(cfg(sizes["assemble_P"]), sizes["thru_B"], sizes["assemble_P"], reps)
    B, P = sizes["train_8"]
    res["loading_s_per_batch"] = _bench_loading(B, P, base.data.num_points, reps, workdir, quick)
    res["loading_fraction_of_step"] = res["loading_s_per_batch"] / res["train_8_parts"]["step_s"]
    B, P = sizes["rss"]
    if quick:  # this process's peak (no separate process to compile again)
        rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2
    else:
        rss = peak_rss_gb(cfg(P), B, P)
    res["peak_rss_gb"] = {"batch": f"{B} objects x {P} parts", "train_step": rss, "separate_process": not quick}
    for k in ("train_8_parts", "train_2_parts"):
        res[k]["fraction_of_matmul_peak"] = res[k]["step_gflops_per_s"] / res["matmul_peak_gflops_per_s"]
    res["matching"] = _matching_section(quick, reps, matching_parts)
    return res


def _matching_rows(m):
    ms = lambda s: f"{1000 * s:.1f} ms"
    rows = [(f"matching solve, {r['pieces']} pieces ({r['matches_per_pair']} matches / pair)", ms(r["s_per_object"]),
             f"pairs {ms(r['pair_hypotheses_s'])} + global {ms(r['global_solve_s'])}; {1000 * r['gflop']:.1f} MFLOP; "
             f"compile {r['compile_s']:.1f} s; placed {r['placed']}/{r['pieces']}") for r in m["rows"]]
    rows += [(f"registration on contact points, {r['pieces']} pieces", ms(r["register_s"]),
              f"compile {r['register_compile_s']:.1f} s") for r in m["rows"] if "register_s" in r]
    if len(m["rows"]) > 1:
        rows.append(("matching solve, growth in pieces", f"P^{m['growth_exponent']:.2f}",
                     f"between {m['rows'][-2]['pieces']} and {m['rows'][-1]['pieces']} pieces"))
    return rows


def format_report(res) -> str:
    if "train_8_parts" not in res:
        return _table(_matching_rows(res["matching"]))
    t8, t2, a = res["train_8_parts"], res["train_2_parts"], res["assemble"]
    ms = lambda s: f"{1000 * s:.1f} ms"
    rows = [
        ("train step, " + t8["batch"], ms(t8["step_s"]), f"{ms(t8['step_per_part_s'])} / part, {ms(t8['step_per_object_s'])} / object"),
        ("train step, " + t2["batch"], ms(t2["step_s"]), f"{ms(t2['step_per_part_s'])} / part, {ms(t2['step_per_object_s'])} / object"),
        ("forward (generator loss), 8-part batch", ms(t8["forward_s"]), f"backward/forward {t8['backward_over_forward']:.2f}"),
        ("forward (generator loss), 2-part batch", ms(t2["forward_s"]), f"backward/forward {t2['backward_over_forward']:.2f}"),
        ("first-call compile, train step", f"{t8['compile_s']:.1f} s", f"2-part batch: {t2['compile_s']:.1f} s"),
        ("assemble, one object", ms(a["assemble_latency_s"]), f"compile {a['assemble_compile_s']:.1f} s"),
        ("assemble throughput, " + a["throughput_batch"], f"{a['throughput_objects_per_s']:.1f} obj/s", ""),
        ("data loading per batch", ms(res["loading_s_per_batch"]), f"{100 * res['loading_fraction_of_step']:.1f}% of a train step"),
        ("peak RSS, train step " + res["peak_rss_gb"]["batch"], f"{res['peak_rss_gb']['train_step']:.2f} GB", ""),
        ("achieved in train step", f"{t8['step_gflops_per_s']:.1f} GFLOP/s",
         f"{100 * t8['fraction_of_matmul_peak']:.1f}% of matmul peak {res['matmul_peak_gflops_per_s']:.0f} GFLOP/s"),
    ]
    return _table(rows + _matching_rows(res["matching"]))


def _table(rows) -> str:
    w0 = max(len(r[0]) for r in rows)
    w1 = max(len(r[1]) for r in rows)
    return "\n".join(f"{r[0].ljust(w0)}  {r[1].rjust(w1)}  {r[2]}" for r in rows)


def main(argv=None):
    p = argparse.ArgumentParser(prog="bin/bench", description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="tiny sizes (seconds; for tests)")
    p.add_argument("--reps", type=int, default=5, help="timed repetitions per measurement (median)")
    p.add_argument("--out", default="bench.json", help="JSON output path")
    p.add_argument("--preset", default=None,
                   help="measure a named configuration (e.g. mating: the CPU recipe) at its batch shapes")
    p.add_argument("--set", dest="assignments", action="append", default=[], metavar="KEY=VALUE",
                   help="change the measured configuration as bin/train --set does, e.g. --set model.fa_width=64")
    p.add_argument("--matching-parts", type=int, nargs="+", default=None, metavar="P",
                   help="numbers of pieces of the matching rows (default: %s)" % " ".join(map(str, MATCHING_PARTS)))
    p.add_argument("--matching-only", action="store_true",
                   help="only the matching rows: pairwise hypotheses + global solve per object, given matches")
    args = p.parse_args(argv)
    if args.matching_parts and min(args.matching_parts) < 2:
        p.error("--matching-parts: at least 2 pieces")
    try:
        res = run_benchmarks(quick=args.quick, reps=args.reps, preset=args.preset, assignments=args.assignments,
                             matching_parts=args.matching_parts, matching_only=args.matching_only)
    except (KeyError, ValueError) as e:
        p.error(str(e).strip('"'))
    res["command"] = "bin/bench " + " ".join(argv if argv is not None else sys.argv[1:])
    with open(args.out, "w") as f:
        json.dump(res, f, indent=2)
    print(format_report(res))
    print(f"wrote {args.out}")
