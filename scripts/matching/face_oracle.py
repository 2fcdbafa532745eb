#!/usr/bin/env python3
"""Would matching whole fracture faces (planes) instead of points assemble the pieces? A study of
the premise on the fracture benchmark's split, in numpy, then through ``jax_assembly.solve``.

The benchmark's fracture walls are Voronoi walls with a small curved heightfield (generator
option ``wall_noise`` 0.02), so every interface between two pieces lies near one plane. If so, a
piece's contact points could be segmented into planar faces, the faces of two pieces matched
(plane on plane, normals opposed, then the turn about the normal and the in-plane shift that lay
one face's points on the other's), and the matched faces' point pairs handed to the same RANSAC
and global solve as ``matching_oracle.py`` hands the true matches.

Two measurements:

* ``--geometry``: every interface (the points of piece i within ``--eps`` of piece j in the
  assembled frame, at least 6): its plane-fit RMS residual, and the ratio of its second to its
  first principal extent (1: a round face; small: a thin ribbon, the cut edge of a thin wall),
  per category.
* the assembly: faces either told (``--faces labels``: a piece's contact points grouped by the
  piece they touch, the segmentation a perfect segmenter would give; which faces of two pieces
  belong together is *not* told) or segmented (``--faces planes``: sequential RANSAC planes
  through three points of the piece's true contact points, each face the largest connected
  part of its plane's inliers). Every face pair of every pair of pieces is aligned (24 turns
  about the normal, then 8 rounds of symmetric ICP between the two faces' points) and scored by
  how much of each face the other covers, times the share of either piece that does not lie
  behind the other's face plane; the best face pair of each pair of pieces above ``--min-score``
  gives up to ``--k`` point matches per direction, weighted by its score.

Reported: the faces per piece and their purity (the share of a face's points that touch the
same neighbour), the neighbour pairs whose best face pair is right (piece j within 0.05 RMS of its
true place relative to i) and whose four best hold a right one, the pairs that do not touch but
pass ``--min-score``, PA* of the solve, and seconds per sample (numpy faces + solve; one thread
of the 2-core machine). Uses the true poses only to label (contacts, faces for ``labels``) and
to score; the input poses are the loader's random ones.

    python -u scripts/matching/face_oracle.py --geometry --every 5 --limit 45 --out docs/results/matching/faces_geometry.val45.json
    python -u scripts/matching/face_oracle.py --faces labels --limit 24 --out docs/results/matching/faces_labels.val24.json
    python -u scripts/matching/face_oracle.py --faces planes --limit 24 --out docs/results/matching/faces_planes.val24.json
"""
import argparse
import collections
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from common import open_benchmark_split, write_json  # noqa: E402  (scripts/common.py)
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from jax_assembly import metrics, solve  # noqa: E402

RIGHT_RMS = 0.05
"""A pair's pose is right when it puts piece j within this RMS of its true place relative to i."""


def _sq_dists(a_Nx3, b_Mx3):
    return np.maximum(np.sum(a_Nx3 ** 2, 1)[:, None] + np.sum(b_Mx3 ** 2, 1)[None] - 2 * a_Nx3 @ b_Mx3.T, 0.0)


def contact_labels(G_PxNx3, eps):
    """``(label [P, N], touch [P, P])``: the nearest other piece within ``eps`` of every point in
    the assembled frame (-1: none), and the count of such points of i near j."""
    P, N, _ = G_PxNx3.shape
    best, lab, touch = np.full((P, N), np.inf), -np.ones((P, N), int), np.zeros((P, P), int)
    for i in range(P):
        for j in range(P):
            if i == j:
                continue
            d = np.sqrt(_sq_dists(G_PxNx3[i], G_PxNx3[j]).min(1))
            touch[i, j] = int((d < eps).sum())
            closer = (d < eps) & (d < best[i])
            lab[i][closer], best[i] = j, np.minimum(best[i], d)
    return lab, touch


def _plane(X_Nx3, centre_3):
    """Centroid, unit normal (pointing away from ``centre``), singular values of a point set."""
    c = X_Nx3.mean(0)
    _, sv, vt = np.linalg.svd(X_Nx3 - c)
    n = vt[2] if vt[2] @ (c - centre_3) >= 0 else -vt[2]
    return c, n, sv


def _largest_component(idx, D2, radius):
    """The largest connected part of the points ``idx`` under the graph of distances < radius."""
    adj = D2[np.ix_(idx, idx)] < radius ** 2
    seen, best = np.zeros(len(idx), bool), np.zeros(0, int)
    for s in range(len(idx)):
        if seen[s]:
            continue
        stack, comp, seen[s] = [s], [], True
        while stack:
            u = stack.pop()
            comp.append(u)
            nb = np.nonzero(adj[u] & ~seen)[0]
            seen[nb] = True
            stack.extend(nb.tolist())
        if len(comp) > len(best):
            best = np.asarray(comp)
    return idx[best]


def segment_planes(X_Nx3, cand_N, rng, tol=0.012, min_points=8, max_faces=12, draws=200, span=0.12, radius=0.08):
    """Sequential RANSAC planes through three candidate points within ``span`` of each other; a
    face is the largest connected part (``radius``) of a plane's inliers (distance < ``tol``),
    refitted twice. Returns index arrays."""
    D2 = _sq_dists(X_Nx3, X_Nx3)
    left, faces = np.nonzero(cand_N)[0], []
    while len(left) >= min_points and len(faces) < max_faces:
        best = None
        for _ in range(draws):
            s0 = rng.choice(left)
            near = left[D2[s0, left] < span ** 2]
            if len(near) < 3:
                continue
            s1, s2 = rng.choice(near, 2, replace=False)
            n = np.cross(X_Nx3[s1] - X_Nx3[s0], X_Nx3[s2] - X_Nx3[s0])
            if np.linalg.norm(n) < 1e-4:
                continue
            n = n / np.linalg.norm(n)
            inl = left[np.abs((X_Nx3[left] - X_Nx3[s0]) @ n) < tol]
            if best is None or len(inl) > len(best):
                best = inl
        if best is None or len(best) < min_points:
            break
        inl = best
        for _ in range(2):
            c, n, _ = _plane(X_Nx3[inl], X_Nx3.mean(0))
            again = left[np.abs((X_Nx3[left] - c) @ n) < tol]
            if len(again) < min_points:
                break
            inl = again
        face = _largest_component(inl, D2, radius)
        if len(face) >= min_points:
            faces.append(face)
            left = np.setdiff1d(left, face)
        else:
            left = np.setdiff1d(left, best)
    return faces


def _turn(a_3, b_3):
    """A rotation taking unit vector a to unit vector b."""
    v, c = np.cross(a_3, b_3), float(a_3 @ b_3)
    if c < -1 + 1e-9:
        u = np.cross(a_3, np.eye(3)[np.argmin(np.abs(a_3))])
        u /= np.linalg.norm(u)
        return 2 * np.outer(u, u) - np.eye(3)
    K = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + K + K @ K / (1 + c)


def _about(axis_3, angle):
    K = np.array([[0, -axis_3[2], axis_3[1]], [axis_3[2], 0, -axis_3[0]], [-axis_3[1], axis_3[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def _kabsch(src_Nx3, dst_Nx3):
    cs, cd = src_Nx3.mean(0), dst_Nx3.mean(0)
    U, _, Vt = np.linalg.svd((src_Nx3 - cs).T @ (dst_Nx3 - cd))
    R = Vt.T @ np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))]) @ U.T
    return R, cd - R @ cs


def align_faces(Xi, fi, Xj, fj, turns=24, icp=8, cover_tol=0.03, behind=0.04):
    """``(R, t, score)``: the motion of piece j onto piece i laying face ``fj`` on face ``fi``
    (normals opposed, then the best of ``turns`` turns about the normal by symmetric chamfer, then
    symmetric ICP), scored by the smaller share of either face within ``cover_tol`` of the other
    times the shares of the two pieces not more than ``behind`` behind the other's face plane."""
    A, B = Xi[fi], Xj[fj]
    ca, na, _ = _plane(A, Xi.mean(0))
    cb, nb, _ = _plane(B, Xj.mean(0))
    R0 = _turn(nb, -na)
    best = None
    for angle in np.linspace(0.0, 2 * np.pi, turns, endpoint=False):
        R = _about(na, angle) @ R0
        t = ca - R @ cb
        d2 = _sq_dists(B @ R.T + t, A)
        cost = d2.min(1).mean() + d2.min(0).mean()
        if best is None or cost < best[0]:
            best = (cost, R, t)
    _, R, t = best
    for _ in range(icp):
        d2 = _sq_dists(B @ R.T + t, A)
        R, t = _kabsch(np.concatenate([B, B[d2.argmin(0)]]), np.concatenate([A[d2.argmin(1)], A]))
    d = np.sqrt(_sq_dists(B @ R.T + t, A))
    cover = min(np.mean(d.min(1) < cover_tol), np.mean(d.min(0) < cover_tol))
    j_behind = np.mean((Xj @ R.T + t - ca) @ na < -behind)
    i_behind = np.mean((Xi - (R @ cb + t)) @ (R @ nb) < -behind)
    return R, t, float(cover * (1 - j_behind) * (1 - i_behind))


def face_matches(X, faces, P_max, k, min_score, rng):
    """Matches (``solve.Matches`` arrays, ``[P_max, P_max, k]``) from the best face pair of every
    pair of pieces, and per pair its ranked ``(score, R, t)`` list."""
    P = len(X)
    src, dst = np.zeros((P_max, P_max, k), np.int32), np.zeros((P_max, P_max, k), np.int32)
    w = np.zeros((P_max, P_max, k), np.float32)
    ranked = {}
    for i in range(P):
        for j in range(i + 1, P):
            cands = []
            for fi in faces[i]:
                for fj in faces[j]:
                    R, t, s = align_faces(X[i], fi, X[j], fj)
                    cands.append((s, R, t, fi, fj))
            cands.sort(key=lambda c: -c[0])
            ranked[i, j] = cands
            if not cands or cands[0][0] <= min_score:
                continue
            s, R, t, fi, fj = cands[0]
            d = np.sqrt(_sq_dists(X[i][fi], X[j][fj] @ R.T + t))
            near = d.argmin(1)
            ok = d[np.arange(len(fi)), near] < 0.03
            a, b = fi[ok], fj[near[ok]]
            if len(a) > k:
                pick = rng.choice(len(a), k, replace=False)
                a, b = a[pick], b[pick]
            m = len(a)
            src[i, j, :m], dst[i, j, :m], w[i, j, :m] = a, b, s
            src[j, i, :m], dst[j, i, :m], w[j, i, :m] = b, a, s
    return solve.Matches(jnp.asarray(src), jnp.asarray(dst), jnp.asarray(w)), ranked


def run_geometry(ds, idx, eps):
    by_cat, rms, sizes = collections.defaultdict(list), [], []
    for s in idx:
        b = ds.batch(np.array([s]))
        P = int(b["mask"][0].sum())
        X = b["points"][0, :P].astype(np.float64)
        G = np.einsum("pij,pnj->pni", b["rot"][0, :P], X) + b["trans"][0, :P, None]
        lab, touch = contact_labels(G, eps)
        for i in range(P):
            for j in range(P):
                if i != j and touch[i, j] >= 6:
                    Y = G[i][np.sqrt(_sq_dists(G[i], G[j]).min(1)) < eps]
                    c, n, sv = _plane(Y, G[i].mean(0))
                    rms.append(float(np.sqrt(np.mean(((Y - c) @ n) ** 2))))
                    sizes.append(len(Y))
                    by_cat[str(b["category"][0])].append(float(sv[1] / sv[0]))
    return {"interfaces": len(rms), "points_per_side_median": float(np.median(sizes)),
            "plane_rms_median": float(np.median(rms)), "plane_rms_p90": float(np.percentile(rms, 90)),
            "extent_ratio_median": float(np.median(sum(by_cat.values(), []))),
            "by_category": {c: {"interfaces": len(v), "extent_ratio_median": float(np.median(v))}
                            for c, v in sorted(by_cat.items())}}


def run_assembly(ds, idx, args):
    rng = np.random.default_rng(args.seed)
    out = collections.defaultdict(list)
    non_touching, non_touching_kept = 0, 0
    for s in idx:
        b = ds.batch(np.array([s]))
        pts, mask, Rg, tg = b["points"][0], b["mask"][0], b["rot"][0], b["trans"][0]
        P = int(mask.sum())
        X = pts[:P].astype(np.float64)
        G = np.einsum("pij,pnj->pni", Rg[:P], X) + tg[:P, None]
        lab, touch = contact_labels(G, args.eps)
        t0 = time.perf_counter()
        if args.faces == "labels":
            faces = [[np.nonzero(lab[i] == j)[0] for j in range(P) if (lab[i] == j).sum() >= 6] for i in range(P)]
        else:
            faces = [segment_planes(X[i], lab[i] >= 0, rng) for i in range(P)]
        m, ranked = face_matches(X, faces, pts.shape[0], args.k, args.min_score, rng)
        sol, _ = solve.assemble_batch(jnp.asarray(pts)[None], jnp.asarray(mask)[None],
                                      jax.tree_util.tree_map(lambda x: x[None], m), jax.random.PRNGKey(args.seed + s))
        jax.block_until_ready(sol.rot)
        out["seconds"].append(time.perf_counter() - t0)
        met = metrics.object_metrics(jnp.asarray(pts)[None], jnp.asarray(mask)[None], sol.rot, sol.trans,
                                     jnp.asarray(Rg)[None], jnp.asarray(tg)[None])
        out["pa_star"].append(float(met["pa_anchored"][0]))
        out["parts"].append(P)
        out["faces_per_piece"].append(float(np.mean([len(f) for f in faces])))
        out["purity"] += [float(np.max(np.unique(lab[i][f], return_counts=True)[1]) / len(f))
                          for i in range(P) for f in faces[i]]
        for (i, j), cands in ranked.items():
            R_true = Rg[i].T @ Rg[j]
            t_true = Rg[i].T @ (tg[j] - tg[i])

            def right(c):
                return np.sqrt(np.mean(np.sum((X[j] @ c[1].T + c[2] - (X[j] @ R_true.T + t_true)) ** 2, -1))) < RIGHT_RMS
            if touch[i, j] + touch[j, i] >= 6:
                out["pair_best_right"].append(bool(cands and cands[0][0] > args.min_score and right(cands[0])))
                out["pair_any4_right"].append(any(right(c) for c in cands[:4]))
            else:
                non_touching += 1
                non_touching_kept += int(bool(cands) and cands[0][0] > args.min_score)
        print(f"  sample {s}: {P} pieces, PA* {100 * out['pa_star'][-1]:.0f} %, running PA* "
              f"{100 * np.mean(out['pa_star']):.1f} %, pairs right {100 * np.mean(out['pair_best_right']):.1f} % "
              f"({out['seconds'][-1]:.1f} s)", flush=True)
    return {"samples": len(idx), "pa_star": float(np.mean(out["pa_star"])),
            "pair_best_right": float(np.mean(out["pair_best_right"])),
            "pair_any4_right": float(np.mean(out["pair_any4_right"])),
            "neighbour_pairs": len(out["pair_best_right"]),
            "non_touching_pairs": non_touching, "non_touching_kept": non_touching_kept,
            "faces_per_piece": float(np.mean(out["faces_per_piece"])), "face_purity": float(np.mean(out["purity"])),
            "seconds_per_sample": float(np.mean(out["seconds"])),
            "per_sample": {"pa_star": out["pa_star"], "parts": out["parts"]}}


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", default="fracture")
    p.add_argument("--root", default="", help="the benchmark's folder (default: the preset's)")
    p.add_argument("--split", default="val")
    p.add_argument("--limit", type=int, default=24)
    p.add_argument("--every", type=int, default=1)
    p.add_argument("--eps", type=float, default=solve.EPS)
    p.add_argument("--geometry", action="store_true", help="measure the interfaces' planarity and shape only")
    p.add_argument("--faces", choices=("labels", "planes"), default="labels")
    p.add_argument("--k", type=int, default=64, help="matches per direction from a matched face pair")
    p.add_argument("--min-score", type=float, default=0.3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out")
    args = p.parse_args()
    ds = open_benchmark_split(args.preset, args.root, args.split)
    idx = list(range(0, len(ds), args.every))[:args.limit] if args.limit else list(range(0, len(ds), args.every))
    result = run_geometry(ds, idx, args.eps) if args.geometry else run_assembly(ds, idx, args)
    doc = {"command": "python scripts/matching/face_oracle.py " + " ".join(sys.argv[1:]), "preset": args.preset,
           "split": args.split, "samples": len(idx), "every": args.every, "eps": args.eps,
           "faces": None if args.geometry else args.faces, "k": args.k, "min_score": args.min_score,
           "seed": args.seed, **result}
    print({k: v for k, v in doc.items() if k != "per_sample"}, flush=True)
    if args.out:
        write_json(args.out, doc)


if __name__ == "__main__":
    main()
