#!/usr/bin/env python3
"""Pieces assembled without point matches: every pair registered on its contact points alone
(``jax_assembly.solve.register.contact_hypotheses``: seeded trimmed ICP between the two pieces'
top-K contact points, the best distinct motions kept), then the same global solve as the matching
oracle (``solve.global_solve``: cycle support, spanning tree, joint refinement). The contact
weights are the true contact points (``--contact true``: the points of a piece within ``--eps`` of
another piece in the assembled frame, all of a piece's interfaces together, the information the
greedy assembly's oracle had) or a shipped contact head's probabilities (``--contact
mating_contact``) or a head trained by ``scripts/shapes/geometry_contact.py --save`` (a ``.npz``;
with ``--cross`` its stride is ``--head-stride``). Rows report what ``matching_oracle.py``'s do (pairwise success, non-touching
pairs accepted, PA* of the solve and of its tree, PA with the anchor given, seconds per sample
after compilation):

    python -u scripts/matching/register_oracle.py --limit 24 --out docs/results/matching/register.val24.json

``--piece drop`` removes one piece of every sample of 3 or more, ``--piece extra`` adds one piece of
another sample (the solve sees it, the scores do not): the missing- and extra-piece rows.
``python scripts/matching/register_oracle.py --table FILE...`` prints results files as one table.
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
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from common import write_json  # noqa: E402  (scripts/common.py)
from matching_oracle import Tally, _true, add_split_args, open_samples  # noqa: E402
from jax_assembly import metrics, solve
from jax_assembly.solve import register



@functools.lru_cache(maxsize=None)
def _pipeline(opts, min_score, solve_iters, cycles):
    kw = dict(opts)
    exclusive = kw.pop("exclusive")

    def one(p, m, c, k):
        hyps = register.contact_hypotheses(p, m, c, k, **kw)
        return solve.global_solve(p, m, hyps, min_score=min_score, iters=solve_iters, cycles=cycles, contact_PxN=c,
                                  exclusive=exclusive), hyps

    return jax.jit(lambda p, m, c, k: jax.vmap(one)(p, m, c, jax.random.split(k, p.shape[0])))


@functools.lru_cache(maxsize=None)
def _head(name):
    from jax_assembly.model import forward
    from jax_assembly.train import load_checkpoint
    params, cfg = load_checkpoint(name)
    if not cfg.model.contact_head:
        raise SystemExit(f"{name}: the model has no contact head (model.contact_head=False)")
    return jax.jit(lambda p, m: jax.nn.sigmoid(forward(params, p, m, cfg.model, refine=False)["contact_logits"]))


@functools.lru_cache(maxsize=None)
def _geometry_head(path, stride):
    import importlib.util

    from jax_assembly.model import matcher as mm
    spec = importlib.util.spec_from_file_location(
        "geometry_contact", os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "shapes",
                                         "geometry_contact.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    params, cfg = mm.load_params(path)
    return jax.jit(lambda p, m: jax.nn.sigmoid(mod._logits(params, p, m, cfg, stride)))


def contact_weights(kind, pts, mask, truth, stride=4):
    if kind == "true":
        return (jnp.sum(truth.weight, 2) > 0).astype(pts.dtype)                          # B x P x N
    if kind.endswith(".npz"):
        return _geometry_head(kind, stride)(pts, mask)
    return _head(kind)(pts, mask)


def change_pieces(b, mode, rng):
    """``--piece``: the batch ``b`` as the solve gets it and the pieces that are scored.
    ``drop``: in every sample of 3 or more pieces one piece, drawn uniformly among all but the
    largest (the anchor of PA*), is removed (its slot masked). ``extra``: every sample with a free
    slot gets one piece of the next sample in the batch (drawn uniformly among its pieces) in that
    slot; the solve sees it, the scores do not (it touches nothing: no true contact points).
    Returns ``(points, mask, rot, trans, scored_mask, extra_slot)`` (``extra_slot`` -1: none)."""
    pts, mask, R, t = (np.array(b[k]) for k in ("points", "mask", "rot", "trans"))
    B, P = mask.shape
    scored, extra = mask.copy(), np.full(B, -1)
    largest = np.asarray(metrics.anchor_index(pts, mask))
    for s in range(B):
        real = np.flatnonzero(mask[s])
        if mode == "drop" and len(real) >= 3:
            others = real[real != largest[s]]
            k = rng.choice(others)
            mask[s, k] = scored[s, k] = False
        elif mode == "extra" and len(real) < P and B > 1:
            src = (s + 1) % B
            k = rng.choice(np.flatnonzero(b["mask"][src]))
            j = len(real)
            pts[s, j], R[s, j], t[s, j], mask[s, j] = b["points"][src, k], b["rot"][src, k], b["trans"][src, k], True
            extra[s] = j
    return pts, mask, R, t, scored, extra


def run_row(ds, n, args, opts):
    tally = Tally(args.min_touch)
    seconds, compile_s = 0.0, 0.0
    fn = _pipeline(tuple(sorted(opts.items())), args.min_score, args.solve_iters, not args.no_cycles)
    key = jax.random.PRNGKey(args.seed)
    rng = np.random.default_rng(args.seed)
    extra_placed, best_real, best_extra = [], [], []
    for bi, lo in enumerate(range(0, n, args.batch)):
        idx = args.start + np.arange(lo, min(n, lo + args.batch)) * args.every
        b = ds.batch(idx)
        pts, mask, R, t, scored, extra = (jnp.asarray(x) for x in change_pieces(b, args.piece, rng))
        kb = jax.random.fold_in(key, bi)
        truth = _true(args.eps, 0)(pts, scored, R, t, jax.random.split(kb, len(idx)))
        touch = np.asarray(jnp.sum(truth.weight, -1) + jnp.swapaxes(jnp.sum(truth.weight, -1), 1, 2))
        c = contact_weights(args.contact, pts, mask, truth, args.head_stride)
        t0 = time.perf_counter()
        sol, hyps = fn(pts, mask, c, jax.random.fold_in(kb, 7))
        jax.block_until_ready(sol.rot)
        dt = time.perf_counter() - t0
        if bi == 0:   # the first call compiles: time it again
            compile_s = dt
            t0 = time.perf_counter()
            sol, hyps = fn(pts, mask, c, jax.random.fold_in(kb, 7))
            jax.block_until_ready(sol.rot)
            dt = time.perf_counter() - t0
        seconds += dt
        tally.add(pts, scored, R, t, sol, hyps, touch, b["num_parts"])
        extra_placed += [bool(np.asarray(sol.placed)[s, j]) for s, j in enumerate(np.asarray(extra)) if j >= 0]
        best = np.max(np.asarray(hyps.score), axis=(2, 3))          # a piece's best hypothesis with any other
        for s, j in enumerate(np.asarray(extra)):
            real = np.flatnonzero(np.asarray(scored[s]))
            best_real += list(best[s, real])
            if j >= 0:
                best_extra.append(float(best[s, j]))
        print(f"  {lo + len(idx)} samples: {tally.line()}, {dt / len(idx):.2f} s/sample", flush=True)
    out = {**opts, "contact": args.contact, "piece": args.piece, **tally.summary(),
           "seconds_per_sample": seconds / tally.samples, "compile_seconds": compile_s}
    if args.piece == "extra":   # how often the solve joined the foreign piece to the anchor's tree
        out.update(extra_pieces=len(extra_placed), extra_placed=float(np.mean(extra_placed)) if extra_placed else 0.0)
        # can a piece's best pair score tell the foreign piece from the object's own? (the AUC: the
        # chance that a foreign piece scores below a piece of the object; 0.5 is no signal)
        r, e = np.asarray(best_real), np.asarray(best_extra)
        if len(e):
            out.update(best_score_real=np.quantile(r, [0.1, 0.5, 0.9]).tolist(),
                       best_score_extra=np.quantile(e, [0.1, 0.5, 0.9]).tolist(),
                       extra_below_real_auc=float(np.mean(e[:, None] < r[None]) + 0.5 * np.mean(e[:, None] == r[None])))
    return out


def _pieces(r):
    piece = r.get("piece", "all")
    if piece == "extra":
        return f"one added (placed in {r['extra_placed'] * 100:.0f} % of {r['extra_pieces']})"
    return {"all": "all", "drop": "one removed"}[piece]


def table(paths):
    head = ("| contact points | pieces | candidates | seeds (anchors x 2 x turns) | ICP rounds | dense finish | overlap | exclusive walls | pairs right (best / any kept) % "
            "| non-touching pairs accepted | PA* % | PA* of the tree alone % | PA, anchor given % | s / sample |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for path in paths:
        with open(path) as f:
            doc = json.load(f)
        for r in doc["rows"]:
            lines.append(
                f"| {r['contact']} | {_pieces(r)} | {r['candidates']} | {r['anchors']} x 2 x {r['turns']} = {2 * r['anchors'] * r['turns']} "
                f"| {r['iters']} | {r.get('finish', 0) or '-'} | {r['overlap']} | {r.get('exclusive', 0) or '-'} | {100 * r['pair_success']:.1f} / {100 * r['pair_success_any']:.1f} "
                f"| {r['non_touching_accepted']} of {r['non_touching_pairs']} | **{100 * r['pa_star']:.1f}** "
                f"| {100 * r['pa_star_tree']:.1f} | {100 * r['pa_anchor_given']:.1f} | {r['seconds_per_sample']:.2f} |")
    return "\n".join(lines)


def main():
    if sys.argv[1:2] == ["--table"]:
        print(table(sys.argv[2:]))
        return
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_split_args(p)
    p.add_argument("--eps", type=float, default=solve.EPS, help="radius of a true contact")
    p.add_argument("--contact", default="true", help="'true' (the ground truth), a checkpoint with a contact head, or a "
                                                    "geometry_contact.py head (.npz)")
    p.add_argument("--head-stride", type=int, default=4, help="the --cross-stride a .npz head was trained with")
    p.add_argument("--candidates", type=int, nargs="+", default=[64])
    p.add_argument("--anchors", type=int, nargs="+", default=[16])
    p.add_argument("--turns", type=int, default=8)
    p.add_argument("--iters", type=int, nargs="+", default=[8])
    p.add_argument("--radius", type=float, default=0.15)
    p.add_argument("--tol", type=float, default=solve.TOL)
    p.add_argument("--keep", type=int, default=4)
    p.add_argument("--overlap", type=float, nargs="+", default=[0.0])
    p.add_argument("--finish", type=int, nargs="+", default=[0], help="dense finishing rounds (0: none)")
    p.add_argument("--fine", type=float, default=register.FINE)
    p.add_argument("--exclusive", type=float, nargs="+", default=[0.0],
                   help="the global solve's tree avoids laying two pieces on one wall (0: the plain tree)")
    p.add_argument("--min-score", type=float, default=solve.MIN_SCORE)
    p.add_argument("--solve-iters", type=int, default=8)
    p.add_argument("--no-cycles", action="store_true")
    p.add_argument("--min-touch", type=int, default=6)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--piece", choices=("all", "drop", "extra"), default="all",
                   help="every piece (default); one piece of each sample of 3 or more removed; or one piece of "
                        "another sample added (scored without it)")
    p.add_argument("--out")
    args = p.parse_args()
    ds, n = open_samples(args)
    rows = []
    for K in args.candidates:
        for A in args.anchors:
            for it in args.iters:
                for ov, fin, ex in ((o, f, e) for o in args.overlap for f in args.finish for e in args.exclusive):
                    opts = dict(candidates=K, anchors=A, turns=args.turns, iters=it, radius=args.radius,
                                tol=args.tol, keep=args.keep, overlap=ov, finish=fin, fine=args.fine, exclusive=ex)
                    print(f"row {opts}", flush=True)
                    rows.append(run_row(ds, n, args, opts))
                    r = rows[-1]
                    print(f"  -> PA* {100 * r['pa_star']:.1f} %, pairs {100 * r['pair_success']:.1f} / "
                          f"{100 * r['pair_success_any']:.1f} %, non-touching accepted {r['non_touching_accepted']} "
                          f"of {r['non_touching_pairs']}, {r['seconds_per_sample']:.2f} s/sample "
                          f"(compile {r['compile_seconds']:.0f} s)", flush=True)
                    if args.out:
                        write_json(args.out, {"command": " ".join(sys.argv), "split": args.split,
                                              "eps": args.eps, "min_touch": args.min_touch, "rows": rows})


if __name__ == "__main__":
    main()
