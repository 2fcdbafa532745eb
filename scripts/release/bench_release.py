#!/usr/bin/env python3
"""Time the public release's training step on CPU torch, for comparison with ``bin/bench``.

Usage (in the torch environment of ``make_fixture.py``)::

    python scripts/release/bench_release.py RELEASE_DIR [--parts 8 32] [--reps 3] \\
        [--bench bench.json [bench_recipe.json ...]] [--out bench_release.json]

The release's own ``VN_DGCNN(512)`` and ``Ori_Regressor(512)`` (imported from ``RELEASE_DIR``
as ``make_fixture.py`` imports them, files unedited), torch with 2 threads, random parts of
512 points, k = 20, its loss (geodesic rotation of the Gram-Schmidt of the 6D output, squared
translation error, each averaged per object) and Adam (lr 1e-3). The median of ``--reps``
steps after one warm-up step, per batch size. Encoder and regressor only, as the release
trains by default (no reconstruction, embedding or discriminator).

``--bench`` reads ``bin/bench --out`` JSONs of this machine, measured in the same sitting,
and adds the ratios of the release's time per part to each of its train-step timings.
The release takes about 0.9 s per part: keep ``--reps`` small.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time

try:
    import torch
except ModuleNotFoundError:   # --help works without it; a run needs torch (CPU) in its own venv
    torch = None

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from make_fixture import _quat_to_rmat, load_release  # noqa: E402


def _step_fn(rel, feat, k, parts, points, seed=0):
    md, ut, loss_mod = rel["modules"], rel["utils"], rel["loss"]
    torch.manual_seed(seed)
    encoder, regressor = md.VN_DGCNN(feat), md.Ori_Regressor(feat)
    encoder.n_knn = k
    params = list(encoder.parameters()) + list(regressor.parameters())
    opt = torch.optim.Adam(params, lr=1e-3)
    g = torch.Generator().manual_seed(seed + 1)
    pts = torch.randn(parts, 3, points, generator=g)
    pts = pts - pts.mean(-1, keepdim=True)
    rot_gt = _quat_to_rmat(torch.nn.functional.normalize(torch.randn(1, parts, 4, generator=g), dim=-1))
    trans_gt = torch.randn(1, parts, 3, generator=g)
    valids = torch.ones(1, parts)

    def forward_loss():
        F, _ = encoder(pts)
        r6, t = regressor(F)
        R = ut.bgs(r6.reshape(-1, 2, 3).permute(0, 2, 1)).permute(0, 2, 1).reshape(1, parts, 3, 3)
        rot = loss_mod._valid_mean(ut.new_get_6d_rot_loss(rot_gt, R, "geo"), valids)
        trans = loss_mod._valid_mean((trans_gt - t.reshape(1, parts, 3)).pow(2).sum(-1), valids)
        return (rot + trans).mean()

    def step():
        opt.zero_grad()
        loss = forward_loss()
        loss.backward()
        opt.step()
        return float(loss)

    def forward():
        with torch.no_grad():
            return float(forward_loss())

    encoder.train(), regressor.train()
    return step, forward


def _median(fn, reps):
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _bench_ratios(path, per_part_s):
    """``release per part / bin/bench per part`` for every train-step timing in a bench JSON."""
    with open(path) as f:
        bench = json.load(f)
    out = {}

    def walk(node, name):
        if isinstance(node, dict):
            if "step_per_part_s" in node:
                out[node.get("batch", name)] = {"step_per_part_s": node["step_per_part_s"],
                                                "release_over_this": per_part_s / node["step_per_part_s"]}
            for key, value in node.items():
                walk(value, f"{name}.{key}" if name else key)

    walk(bench, "")
    return {"file": path, "preset": bench.get("preset") if isinstance(bench, dict) else None, "train_steps": out}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("release", help="checkout of the public release (the folder holding BreakingBad/)")
    ap.add_argument("--parts", type=int, nargs="+", default=[8, 32], help="parts per step (one object)")
    ap.add_argument("--points", type=int, default=512)
    ap.add_argument("--k", type=int, default=20)
    ap.add_argument("--feat-dim", type=int, default=512)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--bench", nargs="+", default=None,
                    help="bin/bench --out JSONs from the same sitting (e.g. the paper default and --preset mating)")
    ap.add_argument("--out", default="bench_release.json")
    args = ap.parse_args(argv)
    if torch is None:
        sys.exit("this script needs torch (CPU) in its own virtual environment: see docs/research/release-parity.md")
    torch.set_num_threads(args.threads)
    rel = load_release(os.path.abspath(args.release))
    runs = []
    for parts in args.parts:
        step, forward = _step_fn(rel, args.feat_dim, args.k, parts, args.points)
        step()                                   # warm-up
        t_step = _median(step, args.reps)
        t_fwd = _median(forward, args.reps)
        runs.append({"parts": parts, "points": args.points, "step_s": t_step, "step_per_part_s": t_step / parts,
                     "forward_s": t_fwd})
        print(f"release, {parts} parts x {args.points} points: step {t_step:.2f} s ({1e3 * t_step / parts:.0f} ms "
              f"/ part), forward {t_fwd:.2f} s", flush=True)
    res = {"what": "release VN_DGCNN + Ori_Regressor train step (Adam), torch CPU", "torch": torch.__version__,
           "threads": args.threads, "k": args.k, "feat_dim": args.feat_dim, "reps": args.reps,
           "machine": platform.machine(), "cpus": os.cpu_count(), "runs": runs}
    if args.bench:
        res["bin_bench"] = [dict(_bench_ratios(path, runs[-1]["step_per_part_s"]), release_parts=runs[-1]["parts"])
                            for path in args.bench]
    with open(args.out, "w") as f:
        json.dump(res, f, indent=2)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
