#!/usr/bin/env python3
"""What assembling from point matches can do, given the matches (jax_assembly.solve):
every sample of the fracture benchmark's split gets its ground-truth matches
(``matching.true_matches``: the points of a piece within ``--eps`` of another piece in the
assembled frame, each with its nearest point there), optionally only ``count`` of them per ordered
pair (``--counts``, 0: all), a fraction of them pointing at random points instead (``--outliers``),
and random matches between pieces that do not touch (``--spurious``; ``--consistent``: a patch of
one laid rigidly on the other instead); then RANSAC per pair and the
global solve. Every row reports pairwise success (the neighbour pairs whose best hypothesis puts
piece i within the PA threshold of its place next to piece j at its true pose; "any": one of the
kept hypotheses does), the pairs the solve accepted that do not touch, PA* of the solve and of its
spanning tree alone, PA with the anchor given its true pose (what PA would be with a perfect pose
of the whole object: matching alone gives no absolute pose), and seconds per sample (after
compilation; the compile is reported apart). The input poses know nothing: the matching reads
only the input points and the matches (indices), whatever the input rotations.

    python -u scripts/matching/matching_oracle.py --limit 24 --counts 0 40 20 10 --outliers 0 --out docs/results/matching/oracle_counts.val24.json

``--matcher PARAMS`` takes the matches from a trained learned matcher instead
(``jax_assembly.model.matcher``, parameters from ``scripts/matching/train_matcher.py``): its top
``count`` partners per ordered pair (``--counts``; ``--touch-threshold``, ``--min-prob``), and every
row then also reports the matches' precision (a match is right when its two points lie within
``--eps`` of each other in the assembled frame), the right matches per neighbour pair (both
directions), the matches given to pairs that do not touch, the touch score's precision and recall
on the pairs of pieces, the share of the candidates that are contact points, and the matcher's
seconds per sample (after its compilation) beside the assembly's:

    python -u scripts/matching/matching_oracle.py --limit 24 --matcher runs/matcher/matcher.npz --counts 20 10 --out docs/results/matching/matcher.val24.json

The split is built as the ``fracture`` preset builds it (``ensure_benchmark``) unless its split
file is already there. ``python scripts/matching/matching_oracle.py --table FILE...`` prints the results
files as one markdown table (``--matcher-table FILE...``: the learned matcher's).
"""
import argparse
import functools
import json
import os
import sys
import time


import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from common import open_benchmark_split, write_json  # noqa: E402  (scripts/common.py)
from jax_assembly import geometry as g
from jax_assembly import metrics
from jax_assembly import solve
from jax_assembly.model import matcher as mm


@functools.lru_cache(maxsize=None)
def _true(eps, count):
    return jax.jit(jax.vmap(lambda p, m, r, t, k: solve.true_matches(p, m, r, t, eps=eps, count=count, key=k)))


@functools.lru_cache(maxsize=None)
def _spurious(count, consistent):
    return jax.jit(jax.vmap(lambda mm, pp, mk, k: solve.spurious_matches(mm, pp, mk, count, k, consistent)))


def make_matches(points, mask, rot, trans, key, eps, count, outliers, spurious, consistent=False):
    """The corrupted ground-truth matches of a batch (see the module doc)."""
    B, P, N, _ = points.shape
    k1, k2, k3 = jax.random.split(key, 3)
    m = _true(eps, count)(points, mask, rot, trans, jax.random.split(k1, B))
    if outliers > 0:
        m = jax.vmap(lambda mm, k: solve.corrupt_matches(mm, outliers, N, k))(m, jax.random.split(k2, B))
    if spurious > 0:
        m = _spurious(spurious, consistent)(m, points, mask, jax.random.split(k3, B))
    return m


@jax.jit
def _pair_correct(points, R_gt, t_gt, rot, trans):
    """``[P, P, T]``: piece i posed by ``G_j^gt M_ij`` within the PA threshold of its true pose."""
    P, _, T = rot.shape[:3]
    Rp, tp = g.compose_poses(R_gt[None, :, None], t_gt[None, :, None], rot, trans)      # [i, j, T]
    gt = g.apply_pose(R_gt, t_gt, points)                                                # P x N x 3

    def one(i):
        pred = g.apply_pose(Rp[i], tp[i], points[i][None, None])                         # P x T x N x 3
        return g.chamfer_distance(pred, gt[i][None, None]) < metrics.PA_THRESHOLD
    return jax.lax.map(one, jnp.arange(P))


@functools.lru_cache(maxsize=None)
def _learned(path, count, touch_threshold, min_prob):
    params, cfg = mm.load_params(path)
    count = count if 0 < count <= cfg.candidates else cfg.candidates   # 0: every candidate
    fn = jax.jit(lambda p, m: mm.match_batch(params, p, m, cfg, count, touch_threshold, min_prob))
    return fn, cfg


def matcher_stats(pts, mask, R, t, m, out, touch, eps, min_touch, touch_threshold):
    """Sums over a batch of the learned matches' quality (see the module doc): a dict of counts."""
    posed = np.asarray(g.apply_pose(R, t, pts))                                           # B x P x N x 3
    src, dst, w = (np.asarray(x) for x in m)
    B, P = w.shape[:2]
    bi = np.arange(B)[:, None, None, None]
    ii, jj = np.arange(P)[None, :, None, None], np.arange(P)[None, None, :, None]
    d = np.linalg.norm(posed[bi, ii, src] - posed[bi, jj, dst], axis=-1)                  # B x P x P x K
    right = (d < eps) & (w > 0)
    maskn = np.asarray(mask)
    valid = maskn[:, :, None] & maskn[:, None, :] & ~np.eye(P, dtype=bool)[None]
    neigh = valid & (touch >= min_touch)
    non = valid & (touch == 0)
    upper = np.triu(np.ones((P, P), bool), 1)[None]
    pred = (1 / (1 + np.exp(-np.asarray(out.touch)))) >= touch_threshold
    sal = np.asarray(out.saliency)
    tm = _true(eps, 0)(pts, mask, R, t, jax.random.split(jax.random.PRNGKey(0), B))
    contact = np.asarray(jnp.sum(tm.weight, 2) > 0)                                       # B x P x N
    cand_contact = np.take_along_axis(contact, np.asarray(out.cand), -1)                  # B x P x K
    per_pair = (right.sum(-1) + np.swapaxes(right.sum(-1), 1, 2))                         # both directions
    cp = np.take_along_axis(posed, np.asarray(out.cand)[..., None], 2)                    # B x P x K x 3
    dc = np.linalg.norm(cp[:, :, None, :, None] - cp[:, None, :, None, :], axis=-1)       # B x P x P x K x K
    has = np.any(dc < eps, -1)                                                             # a partner among j's candidates
    return {
        "delivered": int((w > 0).sum()), "right": int(right.sum()),
        "delivered_neighbour": int(((w > 0) & neigh[..., None]).sum()), "right_neighbour": int((right & neigh[..., None]).sum()),
        "delivered_non_touching": int(((w > 0) & non[..., None]).sum()),
        "right_per_neighbour_pair": list(per_pair[neigh & upper].astype(int)),
        "pairs_neighbour": int((neigh & upper).sum()), "pairs_non_touching": int((non & upper).sum()),
        "touch_tp": int((pred & neigh & upper).sum()), "touch_fp": int((pred & ~neigh & valid & upper).sum()),
        "touch_fp_non_touching": int((pred & non & upper).sum()),
        "rows_with_partner": int((has & neigh[..., None]).sum()), "rows_neighbour": int(neigh.sum()) * has.shape[-1],
        "cand_contact": int(cand_contact[maskn].sum()), "cand": int(cand_contact[maskn].size),
        "contact_points": int(contact[maskn].sum()), "points": int(contact[maskn].size),
        "saliency_valid": bool(np.all(np.isfinite(sal))),
    }


class Tally:
    """The solve's scores, summed over batches (see the module doc): PA* of the solve and of its
    spanning tree, PA with the anchor given, pairwise success (best / any kept hypothesis), the
    accepted pairs that do not touch, the pieces placed, PA* by piece count. ``add`` takes a
    batch; ``summary`` gives the row's figures; ``line`` the progress line."""

    def __init__(self, min_touch):
        self.min_touch = min_touch
        self.acc = {k: [] for k in ("pa_star", "pa_star_tree", "pa_anchor_given", "parts")}
        self.pair_ok, self.pair_any, self.sizes, self.placed = [], [], [], []
        self.false_acc = self.nonneigh = 0

    @property
    def samples(self):
        return len(self.acc["parts"])

    def add(self, pts, mask, R, t, sol, hyps, touch, num_parts):
        acc = self.acc
        met = metrics.object_metrics(pts, mask, sol.rot, sol.trans, R, t)
        tree = metrics.object_metrics(pts, mask, sol.tree_rot, sol.tree_trans, R, t)
        Ra, ta = metrics.anchored_poses(sol.rot, sol.trans, R, t, sol.anchor)
        given = metrics.object_metrics(pts, mask, Ra, ta, R, t)
        acc["pa_star"] += list(np.asarray(met["pa_anchored"]))
        acc["pa_star_tree"] += list(np.asarray(tree["pa_anchored"]))
        acc["pa_anchor_given"] += list(np.asarray(given["pa"]))
        acc["parts"] += list(np.asarray(num_parts).astype(int))
        maskn = np.asarray(mask)
        accepted = np.asarray(sol.accepted)
        P = maskn.shape[1]
        for s in range(maskn.shape[0]):
            ok = np.asarray(_pair_correct(pts[s], R[s], t[s], hyps.rot[s], hyps.trans[s]))   # P x P x T
            upper = np.triu(np.ones((P, P), bool), 1) & maskn[s][:, None] & maskn[s][None, :]
            neigh = upper & (touch[s] >= self.min_touch)
            good = np.asarray(hyps.score[s]) > 0
            self.pair_ok += list(ok[..., 0][neigh] & good[..., 0][neigh])
            self.pair_any += list(np.any(ok & good, -1)[neigh])
            self.sizes += list(touch[s][neigh])
            non = upper & (touch[s] == 0)
            self.nonneigh += int(non.sum())
            self.false_acc += int((accepted[s] & non).sum())
            self.placed.append(float(np.asarray(sol.placed[s])[maskn[s]].mean()))

    def line(self):
        return (f"PA* {100 * np.mean(self.acc['pa_star']):.1f} % (tree {100 * np.mean(self.acc['pa_star_tree']):.1f} %), "
                f"pairs {100 * np.mean(self.pair_ok):.1f} / {100 * np.mean(self.pair_any):.1f} %")

    def summary(self):
        acc = self.acc
        parts = np.asarray(acc["parts"])
        by = {}
        for name, sel in (("2-3", parts <= 3), ("4-5", (parts >= 4) & (parts <= 5)), ("6-8", parts >= 6)):
            if sel.any():
                by[name] = {"samples": int(sel.sum()), "pa_star": float(np.mean(np.asarray(acc["pa_star"])[sel]))}
        return {
            "samples": int(len(parts)),
            "pa_star": float(np.mean(acc["pa_star"])), "pa_star_tree": float(np.mean(acc["pa_star_tree"])),
            "pa_anchor_given": float(np.mean(acc["pa_anchor_given"])),
            "pair_success": float(np.mean(self.pair_ok)), "pair_success_any": float(np.mean(self.pair_any)),
            "neighbour_pairs": int(len(self.pair_ok)), "median_interface": float(np.median(self.sizes)),
            "non_touching_pairs": self.nonneigh, "non_touching_accepted": self.false_acc,
            "placed": float(np.mean(self.placed)), "by_pieces": by,
        }


def run_row(ds, n, args, count, outliers, spurious):
    kw = dict(hypotheses=args.hypotheses, tol=args.tol, keep=args.keep, overlap=args.overlap, icp_iters=args.icp,
              min_score=args.min_score, solve_iters=args.solve_iters, final_icp=args.final_icp,
              cycles=not args.no_cycles)
    tally = Tally(args.min_touch)
    seconds, compile_s = 0.0, 0.0
    learned, match_s, match_compile_s = {}, 0.0, 0.0
    key = jax.random.PRNGKey(args.seed)
    for bi, lo in enumerate(range(0, n, args.batch)):
        idx = args.start + np.arange(lo, min(n, lo + args.batch)) * args.every
        b = ds.batch(idx)
        pts, mask, R, t = (jnp.asarray(b[k]) for k in ("points", "mask", "rot", "trans"))
        kb = jax.random.fold_in(key, bi)
        truth = _true(args.eps, 0)(pts, mask, R, t, jax.random.split(kb, len(idx)))
        touch = np.asarray(jnp.sum(truth.weight, -1) + jnp.swapaxes(jnp.sum(truth.weight, -1), 1, 2))  # B x P x P
        if args.matcher:
            fn, mcfg = _learned(args.matcher, count, args.touch_threshold, args.min_prob)
            t0 = time.perf_counter()
            m, out = fn(pts, mask)
            jax.block_until_ready(m.weight)
            dt = time.perf_counter() - t0
            if bi == 0:   # the first call compiles: time it again
                match_compile_s = dt
                t0 = time.perf_counter()
                m, out = fn(pts, mask)
                jax.block_until_ready(m.weight)
                dt = time.perf_counter() - t0
            match_s += dt
            st = matcher_stats(pts, mask, R, t, m, out, touch, args.eps, args.min_touch, args.touch_threshold)
            for k, v in st.items():
                learned[k] = learned.get(k, [] if isinstance(v, list) else 0) + v
        else:
            m = make_matches(pts, mask, R, t, kb, args.eps, count, outliers, spurious, args.consistent)
        t0 = time.perf_counter()
        sol, hyps = solve.assemble_batch(pts, mask, m, jax.random.fold_in(kb, 7), **kw)
        jax.block_until_ready(sol.rot)
        dt = time.perf_counter() - t0
        if bi == 0:   # the first call compiles: time it again
            compile_s = dt
            t0 = time.perf_counter()
            sol, hyps = solve.assemble_batch(pts, mask, m, jax.random.fold_in(kb, 7), **kw)
            jax.block_until_ready(sol.rot)
            dt = time.perf_counter() - t0
        seconds += dt
        tally.add(pts, mask, R, t, sol, hyps, touch, b["num_parts"])
        print(f"  {lo + len(idx)} samples: {tally.line()}", flush=True)
    extra = {}
    if args.matcher:
        parts = tally.samples
        L = learned
        rpp = np.asarray(L["right_per_neighbour_pair"])
        extra = {"matcher": {
            "params": args.matcher, "candidates": mcfg.candidates, "touch_threshold": args.touch_threshold,
            "min_prob": args.min_prob,
            "precision": L["right"] / max(L["delivered"], 1),
            "precision_neighbour": L["right_neighbour"] / max(L["delivered_neighbour"], 1),
            "delivered_per_neighbour_pair": L["delivered_neighbour"] / max(L["pairs_neighbour"], 1),
            "right_per_neighbour_pair_mean": float(rpp.mean()) if rpp.size else 0.0,
            "right_per_neighbour_pair_median": float(np.median(rpp)) if rpp.size else 0.0,
            "neighbour_pairs_with_10_right": float(np.mean(rpp >= 10)) if rpp.size else 0.0,
            "delivered_per_non_touching_pair": L["delivered_non_touching"] / max(L["pairs_non_touching"], 1),
            "touch_precision": L["touch_tp"] / max(L["touch_tp"] + L["touch_fp"], 1),
            "touch_recall": L["touch_tp"] / max(L["pairs_neighbour"], 1),
            "non_touching_pairs_kept": L["touch_fp_non_touching"],
            "candidate_contact_share": L["cand_contact"] / max(L["cand"], 1),
            "candidates_with_partner_neighbour": L["rows_with_partner"] / max(L["rows_neighbour"], 1),
            "contact_share": L["contact_points"] / max(L["points"], 1),
            "seconds_per_sample": match_s / parts, "compile_seconds": match_compile_s}}
    return {**extra, "count": count, "outliers": outliers, "spurious": spurious, **tally.summary(),
            "seconds_per_sample": seconds / tally.samples, "compile_seconds": compile_s}


def table(paths):
    """The markdown table of the results files ``paths`` (one row per configuration)."""
    head = ("| matches per pair and direction | outliers | matches per non-touching pair | cycle weighting "
            "| pairs right (best / any kept) % | non-touching pairs accepted | PA* % | PA* of the tree alone % "
            "| PA, anchor given % | s / sample |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for path in paths:
        with open(path) as f:
            doc = json.load(f)
        for r in doc["rows"]:
            lines.append(
                f"| {r['count'] or 'all'} | {100 * r['outliers']:.0f} % "
                f"| {(str(r['spurious']) + (' (a patch laid on)' if doc.get('consistent_spurious') else ' (random)')) if r['spurious'] else '-'} "
                f"| {'yes' if doc.get('cycles', True) else 'no'} "
                f"| {100 * r['pair_success']:.1f} / {100 * r['pair_success_any']:.1f} "
                f"| {r['non_touching_accepted']} of {r['non_touching_pairs']} | **{100 * r['pa_star']:.1f}** "
                f"| {100 * r['pa_star_tree']:.1f} | {100 * r['pa_anchor_given']:.1f} | {r['seconds_per_sample']:.2f} |")
    return "\n".join(lines)


def matcher_table(paths):
    """The markdown table of learned-matcher results files ``paths``."""
    head = ("| matches per pair and direction | touch threshold | candidates that are contact points % "
            "| precision (all / neighbour pairs) % | right matches per neighbour pair (mean / median) "
            "| matches per non-touching pair | touching pairs: precision / recall % | pairs right (best / any kept) % "
            "| non-touching pairs accepted | PA* % | PA* of the tree alone % | PA, anchor given % | s / sample (matcher + assembly) |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for path in paths:
        with open(path) as f:
            doc = json.load(f)
        for r in doc["rows"]:
            x = r["matcher"]
            lines.append(
                f"| {r['count']} | {x['touch_threshold']} | {100 * x['candidate_contact_share']:.1f} "
                f"| {100 * x['precision']:.1f} / {100 * x['precision_neighbour']:.1f} "
                f"| {x['right_per_neighbour_pair_mean']:.1f} / {x['right_per_neighbour_pair_median']:.0f} "
                f"| {x['delivered_per_non_touching_pair']:.1f} | {100 * x['touch_precision']:.1f} / {100 * x['touch_recall']:.1f} "
                f"| {100 * r['pair_success']:.1f} / {100 * r['pair_success_any']:.1f} "
                f"| {r['non_touching_accepted']} of {r['non_touching_pairs']} | **{100 * r['pa_star']:.1f}** "
                f"| {100 * r['pa_star_tree']:.1f} | {100 * r['pa_anchor_given']:.1f} "
                f"| {x['seconds_per_sample']:.2f} + {r['seconds_per_sample']:.2f} |")
    return "\n".join(lines)


def add_split_args(p):
    """The options that pick the samples (``--preset``, ``--root``, ``--split``, ``--limit``,
    ``--every``, ``--start``, ``--batch``); :func:`open_samples` reads them."""
    p.add_argument("--preset", default="fracture")
    p.add_argument("--root", default="", help="the benchmark's folder (default: the preset's)")
    p.add_argument("--split", default="val")
    p.add_argument("--limit", type=int, default=24, help="this many samples (0: the whole split)")
    p.add_argument("--every", type=int, default=1, help="take every k-th sample of the split")
    p.add_argument("--start", type=int, default=0, help="the first sample")
    p.add_argument("--batch", type=int, default=8)


def open_samples(args):
    """``(dataset, n)``: the split :func:`add_split_args` names and how many of its samples to take."""
    ds = open_benchmark_split(args.preset, args.root, args.split)
    n = (len(ds) - args.start) // args.every
    return ds, (min(args.limit, n) if args.limit else n)


def main():
    if sys.argv[1:2] == ["--table"]:
        print(table(sys.argv[2:]))
        return
    if sys.argv[1:2] == ["--matcher-table"]:
        print(matcher_table(sys.argv[2:]))
        return
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_split_args(p)
    p.add_argument("--eps", type=float, default=solve.EPS, help="radius of a true match")
    p.add_argument("--counts", type=int, nargs="+", default=[0], help="matches kept per ordered pair (0: all)")
    p.add_argument("--outliers", type=float, nargs="+", default=[0.0], help="fractions of matches made random")
    p.add_argument("--spurious", type=int, nargs="+", default=[0],
                   help="random matches given to every pair that does not touch")
    p.add_argument("--consistent", action="store_true",
                   help="the spurious matches lay a patch of one piece rigidly on the other (not random points)")
    p.add_argument("--hypotheses", type=int, default=128)
    p.add_argument("--tol", type=float, default=solve.TOL)
    p.add_argument("--keep", type=int, default=4)
    p.add_argument("--overlap", type=float, default=0.0)
    p.add_argument("--icp", type=int, default=0, help="ICP rounds finishing each pair's best hypothesis")
    p.add_argument("--final-icp", type=int, default=0, help="joint ICP rounds after the global solve")
    p.add_argument("--min-score", type=float, default=solve.MIN_SCORE)
    p.add_argument("--solve-iters", type=int, default=8)
    p.add_argument("--no-cycles", action="store_true", help="no triangle weighting in the global solve")
    p.add_argument("--min-touch", type=int, default=6,
                   help="a pair counts as neighbours with at least this many true matches (both directions)")
    p.add_argument("--matcher", default="", help="a learned matcher's parameters (.npz): its matches, not the true ones")
    p.add_argument("--touch-threshold", type=float, default=0.5, help="the learned matcher's touch probability that keeps a pair")
    p.add_argument("--min-prob", type=float, default=0.05, help="the learned matcher's least match probability kept")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out")
    args = p.parse_args()
    ds, n = open_samples(args)
    rows = []
    for count in args.counts:
        for outliers in args.outliers:
            for spurious in args.spurious:
                print(f"count {count or 'all'}, outliers {outliers}, spurious {spurious}", flush=True)
                rows.append(run_row(ds, n, args, count, outliers, spurious))
                print(json.dumps(rows[-1]), flush=True)
    doc = {"command": "python scripts/matching/matching_oracle.py " + " ".join(sys.argv[1:]), "preset": args.preset, "split": args.split, "samples": n, "start": args.start, "every": args.every, "eps": args.eps,
           "hypotheses": args.hypotheses, "tol": args.tol, "keep": args.keep, "overlap": args.overlap,
           "icp": args.icp, "final_icp": args.final_icp, "min_score": args.min_score,
           "solve_iters": args.solve_iters, "cycles": not args.no_cycles,
           "consistent_spurious": args.consistent, "min_touch": args.min_touch, "seed": args.seed,
           "matcher": args.matcher or None,
           "devices": str(jax.devices()), "rows": rows}
    if args.out:
        write_json(args.out, doc)


if __name__ == "__main__":
    main()
