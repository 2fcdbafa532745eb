"""Pairwise motions without point matches: every pair of pieces registered on their contact
points alone, from many seeded starts (the other stage 2 of the matching pipeline,
:mod:`.pipeline`; :mod:`.pairwise` is the one that reads matches).

For every unordered pair ``(i, j)``:

1. **Candidates.** Each piece's ``candidates`` points of largest contact weight (``lax.top_k``;
   ties broken by a fixed jitter drawn from ``key``, not from the coordinates), their weights, and
   at each its local surface normal (the least principal axis of its ``normal_k`` nearest points
   of the piece; sign arbitrary) and a reference direction in its tangent plane (towards the
   weighted mean of the piece's candidates).
2. **Seeds.** ``anchors`` pairs ``(a, b)`` of a candidate of i and one of j, at fixed ranks of
   the two candidate lists (:func:`anchor_pairs`; no draw, and the same pairs for ``(j, i)``); for each, ``turns`` turns about the normal and both
   normal orientations (a fracture face meets its partner with opposed normals, the two sides
   of a thin wall's cut with parallel ones): the rotation that takes ``a``'s frame (normal,
   reference direction) to ``b``'s turned frame, and the translation that puts ``a`` on ``b``.
   Because the frames are built from the points, the seeds move with the pieces: a rigid motion
   of either input moves every result by that motion (tested).
3. **Trimmed ICP** from every seed: ``iters`` rounds of weighted Kabsch (:func:`~.rigid.rigid_fit`)
   on the nearest candidates of both pieces in both directions, only those within a radius that
   shrinks from ``radius`` to ``tol`` (so a seed on one shared interface locks onto that interface,
   not onto the two whole contact sets).
4. **Score** of a motion: the contact weight of both pieces' candidates that end within ``tol``
   of the other's (``inliers``), times ``max(0, 1 - overlap * share)`` with ``share`` the mean share
   of both pieces' outer points (contact weight below one half) that end on the other piece
   (:func:`~.pairwise._overlap_share`, the greedy assembly's penalty); the ``keep`` best that
   differ by more than ``tol`` RMS on the piece's probe points (non-maximum suppression), best
   first, as :class:`~.pairwise.Hypotheses` that :func:`~.synchronize.global_solve` takes.

Discontinuities, fixed by ``key`` and the inputs: the top-K candidates and their order (a point
crossing another's weight swaps their ranks, and so the anchors; ties are broken by one jitter drawn
from ``key`` for every piece), the nearest-neighbour choices of the ICP, the radius cut, the
suppression and the ordering of near-equal scores. Nothing depends on the pieces' order: a pair
registered the other way round gives the inverse motions (tested), so permuting the pieces
permutes the hypotheses.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from .. import geometry as g
from .pairwise import TOL, Hypotheses, _apply, _probe_points, pair_table, with_overlap
from .rigid import rigid_fit

__all__ = ["FINE", "anchor_pairs", "candidate_frames", "register_pair", "contact_hypotheses"]

FINE = 0.02
"""The dense finish's last radius and its inlier distance: two sides of one fracture surface lie
closer than two different walls laid on each other (the walls' relief is about 0.02)."""


def candidate_frames(points_Nx3, weight_N, key, candidates: int = 64, normal_k: int = 16):
    """One piece's candidates: ``(idx [K], w [K], x [K, 3], normal [K, 3], ref [K, 3])`` (see the
    module doc, step 1). ``normal`` is a unit vector of arbitrary sign, ``ref`` a unit vector
    orthogonal to it (any such vector where the direction to the candidates' mean is along the
    normal)."""
    N = points_Nx3.shape[0]
    K = min(candidates, N)
    jitter = 1e-4 * jax.random.uniform(key, (N,), points_Nx3.dtype)
    _, idx = jax.lax.top_k(weight_N + jitter, K)
    w = weight_N[idx]
    x = points_Nx3[idx]
    d2 = g.pairwise_sq_dists(x, points_Nx3)                                                # K x N
    _, nb = jax.lax.top_k(-d2, min(normal_k, N))
    local = points_Nx3[nb] - jnp.mean(points_Nx3[nb], 1, keepdims=True)                     # K x k x 3
    _, vec = jnp.linalg.eigh(jnp.einsum("kna,knb->kab", local, local))
    normal = vec[..., 0]
    wn = w / jnp.maximum(jnp.sum(w), 1e-12)
    centre = jnp.sum(wn[:, None] * x, 0)
    r = centre[None] - x
    r = r - jnp.sum(r * normal, -1, keepdims=True) * normal
    # where the mean lies along the normal, any tangent direction will do: a fixed axis projected
    alt = jnp.where(jnp.abs(normal[:, :1]) < 0.9, jnp.array([1.0, 0.0, 0.0]), jnp.array([0.0, 1.0, 0.0]))
    alt = alt - jnp.sum(alt * normal, -1, keepdims=True) * normal
    ok = g.safe_norm(r, keepdims=True) > 1e-6
    ref = jnp.where(ok, r, alt)
    ref = ref / jnp.maximum(g.safe_norm(ref, keepdims=True), 1e-12)
    return idx, w, x, normal, ref


def _frame(n_x3, u_x3):
    return jnp.stack([n_x3, u_x3, jnp.cross(n_x3, u_x3)], -1)                              # columns


def anchor_pairs(K: int, anchors: int):
    """The seeds' anchor pairs: ``(ranks of a [A], ranks of b [A])`` among the two pieces'
    candidates (sorted by contact weight, best first): ``A`` ranks spread evenly over the ``K``,
    the s-th of a paired with the ``(c s mod A)``-th of b, where ``c^2 = 1 mod A`` (``c = A/2 - 1``
    where ``A`` is a multiple of 4 from 8 on, else ``A - 1``). The pairing is an involution, so
    registering b on a draws the same pairs as a on b: the pipeline does not depend on the
    pieces' order. Fixed numbers, no randomness."""
    A = max(1, min(anchors, K))
    ranks = (np.arange(A) * K) // A
    c = A // 2 - 1 if A % 4 == 0 and A >= 8 else A - 1
    return ranks, ranks[(np.arange(A) * c) % A]


def _seeds(ca, cb, anchors, turns):
    """``(R [S, 3, 3], t [S, 3])``: the seeds of one pair (module doc, step 2)."""
    _, wa, xa, na, ua = ca
    _, wb, xb, nb, ub = cb
    pa, pb = (jnp.asarray(r) for r in anchor_pairs(wa.shape[0], anchors))
    Fa = _frame(na[pa], ua[pa])                                                           # A x 3 x 3
    theta = 2 * jnp.pi * jnp.arange(turns) / turns
    c, s = jnp.cos(theta)[:, None], jnp.sin(theta)[:, None]

    def target(sign):
        n = sign * nb[pb]                                                                 # A x 3
        u = ub[pb]
        v = jnp.cross(n, u)
        u_t = c[None] * u[:, None] + s[None] * v[:, None]                                 # A x T x 3
        return _frame(jnp.broadcast_to(n[:, None], u_t.shape), u_t)                       # A x T x 3 x 3

    Fb = jnp.stack([target(-1.0), target(1.0)], 1)                                        # A x 2 x T x 3 x 3
    R = jnp.einsum("astij,akj->astik", Fb, Fa)                                            # Fb Fa^T
    t = xb[pb][:, None, None] - jnp.einsum("astij,aj->asti", R, xa[pa])
    return R.reshape(-1, 3, 3), t.reshape(-1, 3)


def _icp(R, t, xa, wa, xb, wb, iters, radius, tol):
    """Trimmed ICP of one seed (module doc, step 3): ``(R, t, inliers)``."""
    radii = radius * (tol / radius) ** (jnp.arange(iters) / max(iters - 1, 1))

    def nearest(R, t):
        d2 = g.pairwise_sq_dists(_apply(R, t, xa), xb)                                    # K x K
        return d2, jnp.argmin(d2, 1), jnp.argmin(d2, 0)

    def step(pose, r):
        R, t = pose
        d2, ab, ba = nearest(R, t)
        da = jnp.take_along_axis(d2, ab[:, None], 1)[:, 0]
        db = jnp.take_along_axis(d2, ba[None, :], 0)[0]
        src = jnp.concatenate([xa, xa[ba]], 0)
        dst = jnp.concatenate([xb[ab], xb], 0)
        w = jnp.concatenate([wa * wb[ab] * (da < r * r), wb * wa[ba] * (db < r * r)], 0)
        R1, t1 = rigid_fit(src, dst, w)
        ok = jnp.sum(w) > 0
        return (jnp.where(ok, R1, R), jnp.where(ok, t1, t)), None

    (R, t), _ = jax.lax.scan(step, (R, t), radii)
    d2, ab, ba = nearest(R, t)
    inl = jnp.sum(wa * (jnp.min(d2, 1) < tol * tol)) + jnp.sum(wb * (jnp.min(d2, 0) < tol * tol))
    return R, t, inl


def _finish(R, t, xa, wa, pa_Nx3, ona_N, xb, wb, pb_Nx3, onb_N, rounds, tol, fine):
    """The dense finish of one motion (module doc, step 3): ``rounds`` trimmed ICP rounds of each
    piece's candidates against every contact point of the other (``on``: contact weight at least
    one half), radii from ``tol`` down to ``fine``; then ``(R, t, inliers)``, inliers counted
    within ``fine`` of those dense points."""
    far_a = jnp.where(ona_N, 0.0, 1e3)[None]
    far_b = jnp.where(onb_N, 0.0, 1e3)[None]

    def dists(R, t):
        Ri, ti = g.invert_pose(R, t)
        da = g.pairwise_sq_dists(_apply(R, t, xa), pb_Nx3) + far_b                       # K x N: a's candidates in b
        db = g.pairwise_sq_dists(_apply(Ri, ti, xb), pa_Nx3) + far_a                      # b's candidates in a
        return da, db

    def step(pose, r):
        R, t = pose
        da, db = dists(R, t)
        src = jnp.concatenate([xa, pa_Nx3[jnp.argmin(db, 1)]], 0)
        dst = jnp.concatenate([pb_Nx3[jnp.argmin(da, 1)], xb], 0)
        w = jnp.concatenate([wa * (jnp.min(da, 1) < r * r), wb * (jnp.min(db, 1) < r * r)])
        R1, t1 = rigid_fit(src, dst, w)
        ok = jnp.sum(w) > 3
        return (jnp.where(ok, R1, R), jnp.where(ok, t1, t)), None

    radii = tol * (fine / tol) ** (jnp.arange(rounds) / max(rounds - 1, 1))
    (R, t), _ = jax.lax.scan(step, (R, t), radii)
    da, db = dists(R, t)
    inl = jnp.sum(wa * (jnp.min(da, 1) < fine * fine)) + jnp.sum(wb * (jnp.min(db, 1) < fine * fine))
    return R, t, inl


def register_pair(ca, cb, probe_a, probe_b, dense_a=None, dense_b=None, anchors: int = 16, turns: int = 8,
                  iters: int = 8, radius: float = 0.15, tol: float = TOL, keep: int = 4, finish: int = 0,
                  fine: float = FINE):
    """Motions of piece a into piece b's frame from their candidates ``ca``, ``cb``
    (:func:`candidate_frames`): every seed (module doc, step 2) refined by the trimmed ICP, the
    ``keep`` best by inlier weight that differ from every better one by more than ``tol`` RMS
    (a's probe points ``probe_a`` moved by the motions, b's ``probe_b`` by their inverses: the same
    test either way round). With ``finish > 0`` every motion is first finished against the other
    piece's dense contact points (``dense_a``, ``dense_b``: ``(points [N, 3], weight [N])``) and
    scored by its inliers within ``fine`` there (module doc, step 3). Returns ``(R [keep, 3, 3],
    t [keep, 3], inliers [keep])``, best first; an empty slot has the identity and inliers 0."""
    R0, t0 = _seeds(ca, cb, anchors, turns)
    _, wa, xa, _, _ = ca
    _, wb, xb, _, _ = cb
    R, t, inl = jax.vmap(lambda R, t: _icp(R, t, xa, wa, xb, wb, iters, radius, tol))(R0, t0)
    if finish > 0:
        (pa, qa), (pb, qb) = dense_a, dense_b
        R, t, inl = jax.vmap(lambda R, t: _finish(R, t, xa, wa, pa, qa >= 0.5, xb, wb, pb, qb >= 0.5, finish, tol,
                                                   fine))(R, t)
    Ri, ti = g.invert_pose(R, t)
    moved_a = _apply(R, t, probe_a)                                                        # S x M x 3
    moved_b = _apply(Ri, ti, probe_b)

    def nms(alive, _):
        best = jnp.argmax(jnp.where(alive, inl, -1.0))
        ok = alive[best]
        d2 = 0.5 * (jnp.mean(jnp.sum((moved_a - moved_a[best]) ** 2, -1), -1)
                    + jnp.mean(jnp.sum((moved_b - moved_b[best]) ** 2, -1), -1))
        return alive & (d2 > tol * tol), (best, ok)

    _, (idx, ok) = jax.lax.scan(nms, jnp.ones(inl.shape, bool), None, length=keep)
    eye = jnp.broadcast_to(jnp.eye(3, dtype=R.dtype), (keep, 3, 3))
    return (jnp.where(ok[:, None, None], R[idx], eye), jnp.where(ok[:, None], t[idx], 0.0),
            jnp.where(ok, inl[idx], 0.0))


def contact_hypotheses(points_PxNx3, mask_P, contact_PxN, key, candidates: int = 64, anchors: int = 16,
                       turns: int = 8, iters: int = 8, radius: float = 0.15, tol: float = TOL, keep: int = 4,
                       overlap: float = 0.0, finish: int = 0, fine: float = FINE, dense_k: int = 192,
                       normal_k: int = 16, pair_chunk: int = 4) -> Hypotheses:
    """:class:`~.pairwise.Hypotheses` for every valid pair of one sample from the pieces' contact
    weights ``contact [P, N]`` (in [0, 1]: a contact head's probabilities, or 0/1 labels) alone, no
    matches (module doc). Scores are inlier weights of both pieces' candidates (``2 candidates`` at
    most), after the overlap factor where ``overlap > 0``; pairs with a padded piece score 0.
    The dense finish (``finish > 0``) aligns against each piece's ``dense_k`` points of largest
    contact weight (those of weight at least one half among them). ``pair_chunk`` pairs are
    registered at a time (memory, not results)."""
    P, N, _ = points_PxNx3.shape
    w = contact_PxN * mask_P[:, None].astype(contact_PxN.dtype)
    # one jitter for every piece: the candidates do not depend on the pieces' order
    cand = jax.vmap(functools.partial(candidate_frames, candidates=candidates, normal_k=normal_k),
                    (0, 0, None))(points_PxNx3, w, key)
    iu, ju = (jnp.asarray(a) for a in np.triu_indices(P, 1))
    pick = lambda c, i: jax.tree_util.tree_map(lambda x: x[i], c)
    probe = _probe_points(points_PxNx3)
    fn = functools.partial(register_pair, anchors=anchors, turns=turns, iters=iters, radius=radius, tol=tol, keep=keep,
                           finish=finish, fine=fine)
    # the dense finish's targets: each piece's dense_k points of largest contact weight
    _, didx = jax.lax.top_k(w, min(dense_k, N))
    dense = (jnp.take_along_axis(points_PxNx3, didx[..., None], 1), jnp.take_along_axis(w, didx, 1))
    # pairs in chunks (lax.map), not all at once: the seeds' distance arrays are S x K x N per pair
    R, t, inl = jax.lax.map(lambda a: fn(*a), (pick(cand, iu), pick(cand, ju), probe[iu], probe[ju], pick(dense, iu),
                                               pick(dense, ju)), batch_size=pair_chunk)
    m = mask_P.astype(bool)
    valid = (m[iu] & m[ju]).astype(inl.dtype)
    inl = inl * valid[:, None]
    score = inl
    if overlap > 0:
        R, t, score, inl = with_overlap(points_PxNx3, w < 0.5, iu, ju, R, t, score, inl, overlap)
    return pair_table(P, iu, ju, R, t, score, inl)
