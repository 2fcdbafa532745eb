"""Assemble pieces from point-to-point matches between them: the geometric stages of the matching
pipeline (no learning). Three stages, each a pure function of one sample (``[P, N, 3]`` points,
``[P]`` mask), jit-compiled by the caller and batched with ``jax.vmap`` (:func:`assemble_batch`):

1. **Matches.** :class:`Matches` holds, for every ordered pair of pieces ``(i, j)``, ``K`` index
   pairs (a point of i, a point of j) and their weights: ``[P, P, K]`` arrays, never a ``P x P x N
   x N`` one. :func:`true_matches` reads them off the ground truth for free (the points of i within
   ``eps`` of a point of j in the assembled frame, each with its nearest point of j); a learned
   matcher is to produce the same structure.
2. **Pairwise poses** (:func:`pair_hypotheses`): for every pair, RANSAC over triplets of its
   matches (``hypotheses`` draws from ``jax.random``, weighted Kabsch :func:`~.icp.rigid_fit` on
   each), every draw re-fitted on its inliers, scored by its matches' truncated-quadratic inlier
   weight (MSAC), and the ``keep`` best distinct ones kept (non-maximum suppression), optionally
   scored down by the share of outer surface that ends on the other piece (``overlap``, the
   penalty of :mod:`.icp`'s greedy assembly) and the best one finished by :mod:`.icp`'s ICP
   (``icp_iters``).
3. **Global solve** (:func:`global_solve`): every hypothesis is first weighted by the triangles
   that confirm it (:func:`cycle_support`: through how many third pieces k the motions of (i, k)
   and (k, j) compose to it), so that a pair whose motion its cycles contradict counts less than
   the pairs that outvote it; a maximum spanning tree on those weighted scores, grown from the
   anchor (the largest piece, the PA* convention), gives first poses, and the non-tree edges are
   checked against them; then all pairs are refined jointly by iteratively reweighted least
   squares: chordal rotation averaging (a linear solve, then the nearest rotations), then
   least-squares translations, each pair weighted by its score times a robust kernel
   (Geman-McClure) of its disagreement with the current poses, the kernel's scale shrinking from
   :data:`SIGMA_START` to :data:`CYCLE_TOL`, and each pair using whichever of its kept hypotheses
   weighs most. So one wrong pair, even the best-scored one, does not misplace every piece grown
   from it where the triangles through it outnumber it (without the triangle weighting the
   refinement alone does not leave the wrong tree's basin: ``tests/test_matching.py``).

Poses map a piece's input points into the anchor's input frame (the anchor gets the identity):
``x -> R x + t``. A relative motion ``M_ij`` maps piece i's input frame into piece j's (``G_i = G_j
M_ij`` for the global poses ``G``).

Discontinuities, all fixed by the ``key`` argument or by the inputs: which matches are kept
(:func:`true_matches` with ``count``), the RANSAC draws (one key per pair, ``fold_in(fold_in(key,
i), j)``, so padding a sample with more slots draws the same triplets), the inlier threshold
``tol``, the non-maximum suppression, the tree and every argmax over hypotheses. Matches are
indices, so rotating or shifting a piece's input changes no draw: its solved pose changes by
exactly that motion (``tests/test_matching.py``).
"""
from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import geometry as g
from .._jit import jit
from .icp import BODY, OVERLAP_SCALE, refine_poses, rigid_fit

__all__ = ["EPS", "TOL", "CYCLE_TOL", "SIGMA_START", "MIN_SCORE", "Matches", "Hypotheses", "Assembly",
           "true_matches", "corrupt_matches", "spurious_matches", "ransac_pose", "pair_hypotheses",
           "symmetric_hypotheses",
           "global_solve", "cycle_support", "moments", "assemble", "assemble_batch", "relative_from_global",
           "pose_discrepancy"]

EPS = 0.04
"""Radius of a ground-truth match (the project's contact radius, ``losses.contact_labels``)."""
TOL = 0.05
"""RANSAC's inlier distance: a match whose posed point of i lies within ``TOL`` of its point of j."""
CYCLE_TOL = 0.05
"""Two motions of a piece agree when they move its points by at most this much (RMS); the last
scale of the global solve's robust kernel, and what makes a pair accepted."""
SIGMA_START = 0.3
"""The robust kernel's first scale (a third of the object's size: every pair that is roughly right
counts by its score)."""
MIN_SCORE = 6.0
"""A pair whose best hypothesis scores below this (in matches' inlier weight, both directions counted:
three matched points each way) is no edge: fewer leave a rotation about their line free."""
PROBE = 32
"""Points of a piece (every ``N // PROBE``-th) on which two of its motions are compared."""


class Matches(NamedTuple):
    """For every ordered pair ``(i, j)``, ``K`` matches: point ``src[i, j, k]`` of piece i meets
    point ``dst[i, j, k]`` of piece j with weight ``weight[i, j, k]`` (0: no match). ``[P, P, K]``."""
    src: jax.Array
    dst: jax.Array
    weight: jax.Array


class Hypotheses(NamedTuple):
    """Per ordered pair, ``T`` motions of piece i into piece j's frame, best first: ``rot [P, P, T,
    3, 3]``, ``trans [P, P, T, 3]``, ``score [P, P, T]`` (MSAC inlier weight, after the overlap
    factor), ``inliers [P, P, T]`` (the weight of matches within ``tol``). Symmetric: ``(j, i)``
    holds the inverses of ``(i, j)``'s motions with the same scores (:func:`symmetric_hypotheses`)."""
    rot: jax.Array
    trans: jax.Array
    score: jax.Array
    inliers: jax.Array


class Assembly(NamedTuple):
    """:func:`global_solve`'s result. ``rot [P, 3, 3]``, ``trans [P, 3]``: the solved poses (anchor
    identity); ``tree_rot``, ``tree_trans``: the spanning tree's poses before the joint refinement;
    ``parent [P]``: each piece's tree parent (-1: the anchor, or not reached); ``accepted [P, P]``:
    the pairs whose chosen hypothesis agrees with the solved poses within :data:`CYCLE_TOL`;
    ``tree_consistent [P, P]``: the non-tree edges that agreed with the tree's poses; ``placed
    [P]``: the pieces joined to the anchor by accepted pairs; ``score [P]``: the score of each
    piece's accepted pairs, summed; ``anchor``: the anchor's index."""
    rot: jax.Array
    trans: jax.Array
    tree_rot: jax.Array
    tree_trans: jax.Array
    parent: jax.Array
    accepted: jax.Array
    tree_consistent: jax.Array
    placed: jax.Array
    score: jax.Array
    anchor: jax.Array


def _pair_key(key, i, j):
    return jax.random.fold_in(jax.random.fold_in(key, i), j)


def _pairs(P):
    ii, jj = jnp.meshgrid(jnp.arange(P), jnp.arange(P), indexing="ij")
    return ii, jj


def _valid_pairs(mask_P):
    m = mask_P.astype(bool)
    return m[:, None] & m[None, :] & ~jnp.eye(m.shape[0], dtype=bool)


# ----------------------------------------------------------------------------------------------
# 1. matches


def true_matches(points_PxNx3, mask_P, rot_Px3x3, trans_Px3, eps: float = EPS, count: int = 0, key=None):
    """The ground-truth matches: for every valid ordered pair ``(i, j)``, each point of i whose
    nearest point of j in the assembled frame (``x -> rot x + trans``) lies within ``eps``, matched
    to that point (weight 1). Pieces are compared one at a time (``lax.map``: memory ``P x N x N``).

    ``count = 0`` returns all ``N`` points of i per pair (``K = N``, weight 0 where there is no
    partner). ``count > 0`` keeps ``K = count`` of them, drawn uniformly among the matched points
    with ``key`` (every one where there are fewer): the interface as a matcher with a budget of
    ``count`` points per neighbour would see it. Symmetric (``i``'s point matched to ``j``'s means
    that point of ``j`` has a partner in ``i``) and a function of the assembled points only, so of
    no input pose. Padded pieces have no matches."""
    P, N, _ = points_PxNx3.shape
    posed = g.apply_pose(rot_Px3x3, trans_Px3, points_PxNx3)

    def against(j):                                                  # every piece against piece j
        d2 = g.pairwise_sq_dists(posed, posed[j][None])              # P x N x N
        return jnp.argmin(d2, -1).astype(jnp.int32), jnp.min(d2, -1)

    nn, d2 = jax.lax.map(against, jnp.arange(P))                     # P(j) x P(i) x N
    nn, d2 = jnp.swapaxes(nn, 0, 1), jnp.swapaxes(d2, 0, 1)          # P(i) x P(j) x N
    valid = (d2 < eps * eps) & _valid_pairs(mask_P)[..., None]
    src = jnp.broadcast_to(jnp.arange(N, dtype=jnp.int32), (P, P, N))
    if count <= 0 or count >= N:
        return Matches(src, nn, valid.astype(points_PxNx3.dtype))
    noise = jax.random.uniform(key, (P, P, N))
    _, pick = jax.lax.top_k(jnp.where(valid, 1.0 + noise, noise - 1.0), count)   # matched points first
    take = lambda x: jnp.take_along_axis(x, pick, axis=-1)
    return Matches(take(src), take(nn), take(valid).astype(points_PxNx3.dtype))


def corrupt_matches(matches: Matches, fraction: float, num_points: int, key):
    """The matches with a ``fraction`` of every pair's real matches (weight > 0) pointing at a
    uniformly random point of the other piece instead (each match independently, with ``key``):
    a matcher of precision ``1 - fraction``."""
    k1, k2 = jax.random.split(key)
    bad = jax.random.uniform(k1, matches.dst.shape) < fraction
    rand = jax.random.randint(k2, matches.dst.shape, 0, num_points, dtype=matches.dst.dtype)
    return matches._replace(dst=jnp.where(bad & (matches.weight > 0), rand, matches.dst))


def spurious_matches(matches: Matches, points_PxNx3, mask_P, count: int, key, consistent: bool = False):
    """The matches with every valid pair that has none (pieces that do not touch) given ``count``
    matches (weight 1, in the first ``count`` slots): a matcher that names partners also between
    pieces that never meet. Random points of both pieces, or with ``consistent`` a wrong placement
    that a rigid motion explains: the ``count`` points of i nearest to a random point ``a`` of i,
    turned by a Haar-random ``Q`` about ``a`` and put on a random point ``b`` of j, each matched to the
    point of j nearest to where it lands (a patch of i laid on a wall of j it does not meet)."""
    P, N, _ = points_PxNx3.shape
    K = matches.weight.shape[-1]
    count = min(count, K, N)
    empty = (jnp.sum(matches.weight, -1) == 0) & _valid_pairs(mask_P)              # P x P
    k1, k2, k3 = jax.random.split(key, 3)
    slot = (jnp.arange(K) < count)[None, None] & empty[..., None]
    if not consistent:
        rs = jax.random.randint(k1, (P, P, K), 0, N, dtype=matches.src.dtype)
        rd = jax.random.randint(k2, (P, P, K), 0, N, dtype=matches.dst.dtype)
    else:
        ii, jj = _pairs(P)
        a = points_PxNx3[ii, jax.random.randint(k1, (P, P), 0, N)]                   # P x P x 3
        b = points_PxNx3[jj, jax.random.randint(k2, (P, P), 0, N)]
        Q = g.random_rotation(k3, (P, P))
        d2 = jnp.sum((points_PxNx3[:, None] - a[:, :, None]) ** 2, -1)                 # [i, j, n]: n of i to a
        _, near = jax.lax.top_k(-d2, count)                                            # P x P x count
        x = points_PxNx3[ii[..., None], near]                                          # P x P x count x 3
        y = jnp.einsum("ijab,ijkb->ijka", Q, x - a[:, :, None]) + b[:, :, None]
        nn = jnp.argmin(jax.vmap(jax.vmap(g.pairwise_sq_dists))(y, points_PxNx3[jj]), -1)
        pad = lambda v: jnp.concatenate([v, jnp.zeros((P, P, K - count), v.dtype)], -1)
        rs, rd = pad(near.astype(matches.src.dtype)), pad(nn.astype(matches.dst.dtype))
    return Matches(jnp.where(slot, rs, matches.src), jnp.where(slot, rd, matches.dst),
                   jnp.where(slot, 1.0, matches.weight).astype(matches.weight.dtype))


# ----------------------------------------------------------------------------------------------
# 2. pairwise poses


def _apply(R, t, x):
    return jnp.einsum("...ij,...kj->...ki", R, x) + t[..., None, :]


def _msac(res2, w, tol):
    return jnp.sum(w * jnp.maximum(0.0, 1.0 - res2 / (tol * tol)), -1)


def ransac_pose(src_Kx3, dst_Kx3, w_K, key, probe_Mx3=None, hypotheses: int = 128, tol: float = TOL,
                keep: int = 4, refit: int = 3):
    """Robust rigid motion from ``K`` weighted matches ``src -> dst``: ``hypotheses`` triplets drawn
    with ``key`` in proportion to the weights (without repetition within a triplet), each fitted by
    Kabsch (:func:`~.icp.rigid_fit`) and scored by the MSAC weight ``sum w max(0, 1 - r^2 /
    tol^2)`` of the residuals ``r``; the ``keep`` best that move ``probe`` (default: ``src``) by more
    than ``tol`` (RMS) from every better one are kept (non-maximum suppression; a slot left empty
    when fewer exist scores 0), each re-fitted ``refit`` times by weighted Kabsch on its matches
    within ``tol`` (weights ``w (1 - r^2 / tol^2)``; a re-fit that scores worse is dropped), and
    sorted again. Returns ``(R [keep, 3, 3], t [keep, 3], score [keep], inliers [keep])``, best
    first; ``inliers`` is the weight of the matches within ``tol``. Equivariant: posing ``src`` and
    ``dst`` by rigid motions changes no draw and moves the results by those motions."""
    K = w_K.shape[0]
    probe = src_Kx3 if probe_Mx3 is None else probe_Mx3
    logw = jnp.where(w_K > 0, jnp.log(jnp.maximum(w_K, 1e-30)), -1e30)
    gumbel = jax.random.gumbel(key, (hypotheses, K), dtype=src_Kx3.dtype)
    _, tri = jax.lax.top_k(logw[None] + gumbel, min(3, K))                         # H x 3
    R, t = rigid_fit(src_Kx3[tri], dst_Kx3[tri], jnp.ones(tri.shape, src_Kx3.dtype))

    def res2(R, t):
        return jnp.sum((_apply(R, t, src_Kx3) - dst_Kx3) ** 2, -1)                    # ... x K

    score = _msac(res2(R, t), w_K, tol)
    moved = _apply(R, t, probe)                                                       # H x M x 3

    def nms(alive, _):
        best = jnp.argmax(jnp.where(alive, score, -1.0))
        ok = alive[best]
        d2 = jnp.mean(jnp.sum((moved - moved[best]) ** 2, -1), -1)
        return alive & (d2 > tol * tol), (best, ok)

    _, (idx, ok) = jax.lax.scan(nms, jnp.ones(score.shape, bool), None, length=keep)
    R, t, score = R[idx], t[idx], jnp.where(ok, score[idx], 0.0)

    def lo(_, pose):
        R, t, s = pose
        wr = w_K * jnp.maximum(0.0, 1.0 - res2(R, t) / (tol * tol))                    # keep x K
        R1, t1 = rigid_fit(jnp.broadcast_to(src_Kx3, wr.shape + (3,)), jnp.broadcast_to(dst_Kx3, wr.shape + (3,)), wr)
        s1 = _msac(res2(R1, t1), w_K, tol)
        up = ok & (s1 >= s) & (jnp.sum(wr, -1) > 0)
        return (jnp.where(up[:, None, None], R1, R), jnp.where(up[:, None], t1, t), jnp.where(up, s1, s))

    R, t, score = jax.lax.fori_loop(0, refit, lo, (R, t, score))
    order = jnp.argsort(-score)
    R, t, score, ok = R[order], t[order], score[order], ok[order]
    inl = jnp.sum(w_K * (res2(R, t) < tol * tol), -1)
    eye = jnp.broadcast_to(jnp.eye(3, dtype=R.dtype), (keep, 3, 3))
    return (jnp.where(ok[:, None, None], R, eye), jnp.where(ok[:, None], t, 0.0),
            jnp.where(ok, score, 0.0), jnp.where(ok, inl, 0.0))


def _probe_points(points_PxNx3):
    N = points_PxNx3.shape[1]
    stride = max(1, N // PROBE)
    return points_PxNx3[:, jnp.arange(0, stride * min(PROBE, N), stride)]


def _contact(matches: Matches, P, N):
    """``[P, N]`` bool: the points of every piece that take part in a match (either side)."""
    on = (matches.weight > 0).astype(jnp.int32)
    src = jnp.zeros((P, N), jnp.int32).at[jnp.arange(P)[:, None, None], matches.src].max(on)
    dst = jnp.zeros((P, N), jnp.int32).at[jnp.arange(P)[None, :, None], matches.dst].max(on)
    return (src + dst) > 0


def _overlap_share(points_PxNx3, outer_PxN, iu, ju, R, t):
    """``[U, T]``: for each motion of piece i into j (pairs ``iu, ju``), the mean over both pieces of
    the share of its outer points (``outer``, every ``N // BODY``-th point) that end within about
    ``OVERLAP_SCALE`` of the other piece's points (``exp(-d^2 / (2 OVERLAP_SCALE^2))``): outer
    surfaces do not touch in an assembly."""
    P, N, _ = points_PxNx3.shape
    stride = max(1, N // BODY)
    bidx = jnp.arange(0, stride * min(BODY, N), stride)
    body, bw = points_PxNx3[:, bidx], outer_PxN[:, bidx].astype(points_PxNx3.dtype)       # P x M x 3, P x M
    Ri, ti = g.invert_pose(R, t)

    def share(x_UxTxMx3, w_UxM, other_UxNx3):
        d2 = jax.vmap(jax.vmap(g.nearest_sq_dists, (0, None)))(x_UxTxMx3, other_UxNx3)    # U x T x M
        touch = jnp.exp(-d2 / (2 * OVERLAP_SCALE ** 2))
        return jnp.sum(w_UxM[:, None] * touch, -1) / jnp.maximum(jnp.sum(w_UxM, -1), 1e-12)[:, None]

    mi = jnp.einsum("utab,umb->utma", R, body[iu]) + t[:, :, None]                      # i's outer points in j
    mj = jnp.einsum("utab,umb->utma", Ri, body[ju]) + ti[:, :, None]                    # j's outer points in i
    return 0.5 * (share(mi, bw[iu], points_PxNx3[ju]) + share(mj, bw[ju], points_PxNx3[iu]))


def symmetric_hypotheses(rot_PxPxTx3x3, trans_PxPxTx3, score_PxPxT, inliers_PxPxT=None) -> Hypotheses:
    """:class:`Hypotheses` from the motions of the pairs ``i < j`` (the entries above the diagonal;
    the others are ignored): pair ``(j, i)`` gets their inverses and the same scores, the diagonal
    scores 0. :func:`global_solve` reads both directions."""
    P = score_PxPxT.shape[0]
    upper = jnp.triu(jnp.ones((P, P), bool), 1)
    Ri, ti = g.invert_pose(jnp.swapaxes(rot_PxPxTx3x3, 0, 1), jnp.swapaxes(trans_PxPxTx3, 0, 1))
    inl = score_PxPxT if inliers_PxPxT is None else inliers_PxPxT
    sym = lambda x, xt: jnp.where(upper.reshape((P, P) + (1,) * (x.ndim - 2)), x, xt)
    low = upper.T[..., None]
    return Hypotheses(sym(rot_PxPxTx3x3, Ri), sym(trans_PxPxTx3, ti),
                      jnp.where(upper[..., None], score_PxPxT, jnp.where(low, jnp.swapaxes(score_PxPxT, 0, 1), 0.0)),
                      jnp.where(upper[..., None], inl, jnp.where(low, jnp.swapaxes(inl, 0, 1), 0.0)))


def _pair_points(points_PxNx3, matches: Matches, w, iu, ju):
    """Every unordered pair's matches in both directions, as points of i (its input frame) against
    points of j: ``matches[i, j]`` and ``matches[j, i]`` reversed (``[U, 2K, 3]``, weights ``[U, 2K]``)."""
    src = jnp.concatenate([points_PxNx3[iu[:, None], matches.src[iu, ju]],
                           points_PxNx3[iu[:, None], matches.dst[ju, iu]]], 1)
    dst = jnp.concatenate([points_PxNx3[ju[:, None], matches.dst[iu, ju]],
                           points_PxNx3[ju[:, None], matches.src[ju, iu]]], 1)
    return src, dst, jnp.concatenate([w[iu, ju], w[ju, iu]], 1)


def pair_hypotheses(points_PxNx3, mask_P, matches: Matches, key, hypotheses: int = 128, tol: float = TOL,
                    keep: int = 4, refit: int = 3, overlap: float = 0.0, icp_iters: int = 0,
                    icp_fraction: float = 0.1) -> Hypotheses:
    """:func:`ransac_pose` once per valid unordered pair ``i < j`` (vmapped), on the matches of both
    directions together (``matches[i, j]`` and ``matches[j, i]`` reversed; the pair draws with
    ``fold_in(fold_in(key, i), j)``): ``keep`` motions of piece i into piece j's input frame, their
    inverses for ``(j, i)`` (:func:`symmetric_hypotheses`). ``overlap > 0`` multiplies every kept
    hypothesis's score by ``1 - overlap * share``, with ``share`` the mean share of both pieces'
    outer points (those in no match) that end on the other piece (refine's penalty,
    :data:`~.icp.OVERLAP_SCALE`), and re-sorts. ``icp_iters > 0`` finishes each pair's best
    hypothesis with ``icp_iters`` rounds of :func:`~.icp.refine_poses`' soft ICP between the two
    pieces' matched points (those of the pair's matches as contact points, ``icp_fraction`` of the
    points as its contact sets); the finished motion replaces the best where it scores at least as
    well. Pairs with a padded piece score 0."""
    P, N, _ = points_PxNx3.shape
    iu, ju = (jnp.asarray(a) for a in np.triu_indices(P, 1))                           # U pairs
    probe = _probe_points(points_PxNx3)                                                  # P x M x 3
    w = matches.weight * _valid_pairs(mask_P)[..., None]
    src, dst, wu = _pair_points(points_PxNx3, matches, w, iu, ju)
    keys = jax.vmap(_pair_key, (None, 0, 0))(key, iu, ju)
    fn = functools.partial(ransac_pose, hypotheses=hypotheses, tol=tol, keep=keep, refit=refit)
    R, t, score, inl = jax.vmap(fn)(src, dst, wu, keys, probe[iu])                       # U x T ...
    if icp_iters > 0:
        R, t, score, inl = _finish_best(points_PxNx3, matches, w, iu, ju, R, t, score, inl, src, dst, wu, tol,
                                        icp_iters, icp_fraction)
    if overlap > 0:
        outer = ~_contact(matches._replace(weight=w), P, N)
        score = score * jnp.maximum(0.0, 1.0 - overlap * _overlap_share(points_PxNx3, outer, iu, ju, R, t))
        order = jnp.argsort(-score, axis=-1)
        take = lambda x: jnp.take_along_axis(x, order.reshape(order.shape + (1,) * (x.ndim - 2)), axis=1)
        R, t, score, inl = take(R), take(t), take(score), take(inl)
    full = lambda x: jnp.zeros((P, P) + x.shape[1:], x.dtype).at[iu, ju].set(x)
    return symmetric_hypotheses(full(R), full(t), full(score), full(inl))


def _finish_best(points_PxNx3, matches, w, iu, ju, R, t, score, inl, src, dst, wu, tol, iters, fraction):
    """Every pair's best hypothesis after :func:`~.icp.refine_poses`' ICP between the pair (i
    moved by it, j at the identity; contact logits +4 on the pair's matched points, -4 elsewhere)."""
    P, N, _ = points_PxNx3.shape
    U = iu.shape[0]
    hit = (w > 0).astype(jnp.int32)
    on = jnp.zeros((P, P, N), jnp.int32).at[jnp.arange(P)[:, None, None], jnp.arange(P)[None, :, None],
                                            matches.src].max(hit)                       # [i, j, n]: n of i meets j
    on_i = (on[iu, ju] + jnp.zeros((U, N), jnp.int32).at[jnp.arange(U)[:, None], matches.dst[ju, iu]].max(hit[ju, iu])) > 0
    on_j = (on[ju, iu] + jnp.zeros((U, N), jnp.int32).at[jnp.arange(U)[:, None], matches.dst[iu, ju]].max(hit[iu, ju])) > 0
    logits = jnp.stack([jnp.where(on_i, 4.0, -4.0), jnp.where(on_j, 4.0, -4.0)], 1)      # U x 2 x N
    pts = jnp.stack([points_PxNx3[iu], points_PxNx3[ju]], 1)
    eye = jnp.broadcast_to(jnp.eye(3, dtype=R.dtype), (U, 3, 3))
    rot0 = jnp.stack([R[:, 0], eye], 1)
    trans0 = jnp.stack([t[:, 0], jnp.zeros_like(t[:, 0])], 1)
    Rr, tr = refine_poses(pts, jnp.ones((U, 2), bool), rot0, trans0, logits, iters=iters, fraction=fraction)
    Rj_inv, tj_inv = g.invert_pose(Rr[:, 1], tr[:, 1])
    R1, t1 = g.compose_poses(Rj_inv, tj_inv, Rr[:, 0], tr[:, 0])                          # i into j's frame
    r2 = jnp.sum((_apply(R1, t1, src) - dst) ** 2, -1)
    s1 = _msac(r2, wu, tol)
    i1 = jnp.sum(wu * (r2 < tol * tol), -1)
    use = (s1 >= score[:, 0]) & (score[:, 0] > 0)
    return (R.at[:, 0].set(jnp.where(use[:, None, None], R1, R[:, 0])),
            t.at[:, 0].set(jnp.where(use[:, None], t1, t[:, 0])),
            score.at[:, 0].set(jnp.where(use, s1, score[:, 0])), inl.at[:, 0].set(jnp.where(use, i1, inl[:, 0])))


# ----------------------------------------------------------------------------------------------
# 3. the global solve


def relative_from_global(R_Px3x3, t_Px3):
    """``(R [P, P, 3, 3], t [P, P, 3])``: the motions ``M_ij = G_j^-1 G_i`` of piece i into piece j's
    input frame that the global poses ``G`` imply."""
    Rj_inv, tj_inv = g.invert_pose(R_Px3x3, t_Px3)
    return g.compose_poses(Rj_inv[None], tj_inv[None], R_Px3x3[:, None], t_Px3[:, None])


def moments(points_PxNx3):
    """Every piece's point mean ``[P, 3]`` and second moment ``[P, 3, 3]`` (its input frame): what
    :func:`pose_discrepancy` needs to compare two motions of it on all its points."""
    return jnp.mean(points_PxNx3, 1), jnp.einsum("pna,pnb->pab", points_PxNx3, points_PxNx3) / points_PxNx3.shape[1]


def pose_discrepancy(moments_i, R1, t1, R2, t2):
    """RMS distance between piece i's points moved by two motions of it: ``sqrt(mean_n |(R1 - R2)
    x_n + t1 - t2|^2)`` in closed form from the points' ``(mean [3], second moment [3, 3])``
    (:func:`moments`, broadcast against the motions' leading axes)."""
    mu, C = moments_i
    dR, dt = R1 - R2, t1 - t2
    d2 = (jnp.einsum("...ab,...bc,...ac->...", dR, C, dR) + 2 * jnp.einsum("...a,...ab,...b->...", dt, dR, mu)
          + jnp.sum(dt * dt, -1))
    return jnp.sqrt(jnp.maximum(d2, 0.0) + 1e-12)


def cycle_support(mom, hyps: Hypotheses, edge_PxP, min_score: float = MIN_SCORE, cycle_tol: float = CYCLE_TOL):
    """``(support [P, P, T], triangles [P, P])``: for every hypothesis ``c`` of pair ``(i, j)``, the
    number of third pieces ``k`` through which some hypotheses of ``(i, k)`` and ``(k, j)`` compose to
    a motion of i that agrees with it within ``cycle_tol`` (on i's points, and on j's for the inverse;
    the mean of both), and how many such ``k`` there are (both pairs edges). A wrong motion of a pair
    in ``n`` triangles finds no support; a right one loses one triangle per wrong pair beside it."""
    P, _, T = hyps.score.shape
    ok = hyps.score >= min_score
    R, t = hyps.rot, hyps.trans
    # i -> k (a), then k -> j (b): R_kj R_ik, R_kj t_ik + t_kj; axes [i, k, j, a, b]
    Rc = jnp.einsum("kjbxy,ikayz->ikjabxz", R, R)
    tc = jnp.einsum("kjbxy,ikay->ikjabx", R, t) + t[None, :, :, None]
    mu, C = mom
    d = pose_discrepancy((mu[:, None, None, None, None, None], C[:, None, None, None, None, None]),
                         Rc[..., None, :, :], tc[..., None, :], R[:, None, :, None, None], t[:, None, :, None, None])
    okc = ok[:, :, None, :, None, None] & ok[None, :, :, None, :, None] & ok[:, None, :, None, None, :]
    agree = jnp.any((d < cycle_tol) & okc, axis=(3, 4))                                 # i x k x j x c
    distinct = ~jnp.eye(P, dtype=bool)[:, :, None] & ~jnp.eye(P, dtype=bool)[None] & ~jnp.eye(P, dtype=bool)[:, None]
    tri = edge_PxP[:, :, None] & edge_PxP[None] & distinct                              # i x k x j
    support = jnp.sum(agree & tri[..., None], 1).astype(R.dtype)                         # i x j x c
    support = 0.5 * (support + jnp.swapaxes(support, 0, 1))
    return support, jnp.sum(tri, 1).astype(R.dtype)


def _spanning_tree(anchor, edge_PxP, W_PxP, cR, ct, best_c):
    """Prim's maximum spanning tree from the anchor on the edge scores; returns the tree's poses,
    the parents and which pieces it reached."""
    P = W_PxP.shape[0]
    eye = jnp.eye(3, dtype=cR.dtype)
    reached0 = jnp.arange(P) == anchor
    W = jnp.where(edge_PxP, W_PxP, -jnp.inf)
    bestR = jnp.take_along_axis(cR, best_c[..., None, None, None], axis=2)[:, :, 0]      # P x P x 3 x 3
    bestt = jnp.take_along_axis(ct, best_c[..., None, None], axis=2)[:, :, 0]

    def grow(_, state):
        R, t, parent, reached = state
        cand = jnp.where(~reached[:, None] & reached[None, :], W, -jnp.inf)              # i unreached, j in tree
        flat = jnp.argmax(cand.reshape(-1))
        i, j = flat // P, flat % P
        ok = jnp.isfinite(cand.reshape(-1)[flat])
        Ri, ti = g.compose_poses(R[j], t[j], bestR[i, j], bestt[i, j])                   # G_i = G_j M_ij
        one = ok & (jnp.arange(P) == i)
        return (jnp.where(one[:, None, None], Ri, R), jnp.where(one[:, None], ti, t),
                jnp.where(one, j, parent), reached | one)

    state = (jnp.broadcast_to(eye, (P, 3, 3)), jnp.zeros((P, 3), cR.dtype), jnp.full((P,), -1), reached0)
    return jax.lax.fori_loop(0, P - 1, grow, state)


def _rotation_lsq(W_PxP, A_PxPx3x3, R0_Px3x3, fixed_P, ridge):
    """Chordal rotation averaging: the ``R`` minimising ``sum_{i<j} W_ij |R_j A_ij - R_i|_F^2 + ridge
    sum_i |R_i - R0_i|_F^2`` with the ``fixed`` pieces held at ``R0`` (a linear solve in the entries,
    then the nearest rotations). ``W`` is used above its diagonal only."""
    P = W_PxP.shape[0]
    Wu = jnp.triu(W_PxP, 1)
    eye = jnp.eye(3, dtype=A_PxPx3x3.dtype)
    # unknowns X_i = R_i^T (3 x 3); the residual R_j A - R_i is X_i = A^T X_j, row by row
    diag = (jnp.sum(Wu, 1) + jnp.sum(Wu, 0) + ridge)[:, None, None] * eye                 # P x 3 x 3
    off = -(Wu[..., None, None] * jnp.swapaxes(A_PxPx3x3, -1, -2)) - (Wu.T[..., None, None] * jnp.swapaxes(A_PxPx3x3, 0, 1))
    H = off.at[jnp.arange(P), jnp.arange(P)].set(diag)                                   # P x P x 3 x 3 blocks
    X0 = jnp.swapaxes(R0_Px3x3, -1, -2)
    rhs = ridge * X0
    keep = fixed_P[:, None, None, None]
    H = jnp.where(keep, jnp.where((jnp.arange(P)[:, None] == jnp.arange(P)[None])[..., None, None], eye, 0.0), H)
    rhs = jnp.where(fixed_P[:, None, None], X0, rhs)
    X = jnp.linalg.solve(jnp.swapaxes(H, 1, 2).reshape(3 * P, 3 * P), rhs.reshape(3 * P, 3)).reshape(P, 3, 3)
    R = g.nearest_rotation(jnp.swapaxes(X, -1, -2))
    return jnp.where(fixed_P[:, None, None], R0_Px3x3, R)


def _translation_lsq(W_PxP, c_PxPx3, t0_Px3, fixed_P, ridge):
    """The ``t`` minimising ``sum_{i<j} W_ij |t_i - t_j - c_ij|^2 + ridge sum_i |t_i - t0_i|^2`` with the
    ``fixed`` pieces held at ``t0``."""
    P = W_PxP.shape[0]
    Wu = jnp.triu(W_PxP, 1)
    Ws = Wu + Wu.T
    L = jnp.diag(jnp.sum(Ws, 1) + ridge) - Ws
    rhs = ridge * t0_Px3 + jnp.sum(Wu[..., None] * c_PxPx3, 1) - jnp.sum(Wu[..., None] * c_PxPx3, 0)
    L = jnp.where(fixed_P[:, None], jnp.eye(P, dtype=L.dtype), L)
    rhs = jnp.where(fixed_P[:, None], t0_Px3, rhs)
    t = jnp.linalg.solve(L, rhs)
    return jnp.where(fixed_P[:, None], t0_Px3, t)


def global_solve(points_PxNx3, mask_P, hyps: Hypotheses, min_score: float = MIN_SCORE, iters: int = 8,
                 cycle_tol: float = CYCLE_TOL, sigma_start: float = SIGMA_START, ridge: float = 1e-4,
                 cycles: bool = True) -> Assembly:
    """One pose per piece from the pairwise hypotheses (module docstring, stage 3; ``hyps``
    symmetric, as :func:`pair_hypotheses` and :func:`symmetric_hypotheses` give them).

    An edge is a valid pair whose best hypothesis scores at least ``min_score``. With ``cycles``,
    every hypothesis's score is first multiplied by ``(1 + support) / (1 + triangles)``
    (:func:`cycle_support`): a pair whose motion no triangle through it confirms counts as little
    as its triangles outnumber it, one that no triangle can check keeps its score. The tree is grown
    from the anchor along the best (so weighted) edges; the non-tree edges are checked against its
    poses (``tree_consistent``); ``iters`` rounds of the joint refinement follow (rotations, then
    translations; weights: the hypothesis's weighted score times ``(s^2 / (s^2 + d^2))^2`` (Geman-McClure), ``d`` its
    disagreement with the current poses, ``s`` shrinking geometrically from ``sigma_start`` to
    ``cycle_tol``; per pair the hypothesis of the largest weight; weights normalised by the
    largest; ``ridge`` holds a piece with no edge where the tree left it). Pieces the tree does not
    reach keep the identity and are not ``placed``."""
    P = points_PxNx3.shape[0]
    mask = mask_P.astype(bool)
    anchor = g.largest_part(points_PxNx3[None], mask[None])[0]
    mom = moments(points_PxNx3)
    cR, ct, cs = hyps.rot, hyps.trans, hyps.score                                        # P x P x T ...
    ok_c = cs >= min_score
    edge = _valid_pairs(mask) & jnp.any(ok_c, -1)
    support, tri = cycle_support(mom, hyps, edge, min_score, cycle_tol)
    cs = jnp.where(cycles, cs * (1.0 + support) / (1.0 + tri[..., None]), cs)     # cycles may be traced
    best_c = jnp.argmax(jnp.where(ok_c, cs, -1.0), -1)
    best_s = jnp.max(jnp.where(ok_c, cs, 0.0), -1)
    R, t, parent, reached = _spanning_tree(anchor, edge, best_s, cR, ct, best_c)
    tree_R, tree_t = R, t
    fixed = (jnp.arange(P) == anchor) | ~mask
    mom_i = (mom[0][:, None, None], mom[1][:, None, None])

    def disagreement(R, t):
        Rr, tr = relative_from_global(R, t)
        return pose_discrepancy(mom_i, Rr[:, :, None], tr[:, :, None], cR, ct)           # P x P x T

    tree_edge = (parent[:, None] == jnp.arange(P)[None]) | (parent[None, :] == jnp.arange(P)[:, None])
    d_tree = disagreement(tree_R, tree_t)
    tree_consistent = edge & ~tree_edge & jnp.any(ok_c & (d_tree < cycle_tol), -1)
    sig = sigma_start * (cycle_tol / sigma_start) ** (jnp.arange(iters) / max(iters - 1, 1))

    def choose(R, t, s):
        d = disagreement(R, t)
        w = jnp.where(ok_c, cs * (s * s / (s * s + d * d)) ** 2, 0.0)                    # P x P x T
        c = jnp.argmax(w, -1)
        pick = lambda x: jnp.take_along_axis(x, c.reshape(c.shape + (1,) * (x.ndim - 2)), axis=2)[:, :, 0]
        W = jnp.where(edge, pick(w), 0.0)
        return W / jnp.maximum(jnp.max(W), 1e-12), pick(cR), pick(ct)

    def step(k, pose):
        R, t = pose
        W, A, b = choose(R, t, sig[k])
        R = _rotation_lsq(W, A, R, fixed, ridge)
        c = jnp.einsum("jab,ijb->ija", R, b)                                             # t_i - t_j = R_j b_ij
        t = _translation_lsq(W, c, t, fixed, ridge)
        return R, t

    if iters > 0:
        R, t = jax.lax.fori_loop(0, iters, step, (R, t))
    d = jnp.where(ok_c, disagreement(R, t), jnp.inf)
    c_best = jnp.take_along_axis(hyps.score, jnp.argmin(d, -1)[..., None], 2)[..., 0]
    d_min = jnp.min(d, -1)
    accepted = edge & (jnp.maximum(d_min, d_min.T) < cycle_tol)        # both pieces' points agree
    placed = jnp.arange(P) == anchor
    placed = jax.lax.fori_loop(0, P, lambda _, p: p | jnp.any(accepted & p[None, :], 1), placed) & mask
    eye = jnp.broadcast_to(jnp.eye(3, dtype=R.dtype), R.shape)
    R = jnp.where(reached[:, None, None], R, eye)
    t = jnp.where(reached[:, None], t, 0.0)
    score = jnp.sum(jnp.where(accepted, c_best, 0.0), 1)
    return Assembly(R, t, tree_R, tree_t, parent, accepted, tree_consistent, placed, score, anchor)


# ----------------------------------------------------------------------------------------------
# the pipeline


def assemble(points_PxNx3, mask_P, matches: Matches, key, hypotheses: int = 128, tol: float = TOL,
             keep: int = 4, refit: int = 3, overlap: float = 0.0, icp_iters: int = 0, min_score: float = MIN_SCORE,
             solve_iters: int = 8, cycle_tol: float = CYCLE_TOL, cycles: bool = True, final_icp: int = 0,
             final_fraction: float = 0.2):
    """Matches -> :func:`pair_hypotheses` -> :func:`global_solve`, for one sample; ``final_icp > 0``
    then runs that many rounds of :func:`~.icp.refine_poses`' joint ICP on the placed pieces (the
    anchor fixed; contact logits +4 on the points in a match, ``final_fraction`` of every piece's
    points as its contact set). Returns ``(Assembly, Hypotheses)``."""
    P, N, _ = points_PxNx3.shape
    hyps = pair_hypotheses(points_PxNx3, mask_P, matches, key, hypotheses=hypotheses, tol=tol, keep=keep,
                           refit=refit, overlap=overlap, icp_iters=icp_iters)
    sol = global_solve(points_PxNx3, mask_P, hyps, min_score=min_score, iters=solve_iters, cycle_tol=cycle_tol,
                       cycles=cycles)
    if final_icp > 0:
        w = matches.weight * _valid_pairs(mask_P)[..., None]
        logits = jnp.where(_contact(matches._replace(weight=w), P, N), 4.0, -4.0)
        use = mask_P.astype(bool) & sol.placed
        R, t = refine_poses(points_PxNx3[None], use[None], sol.rot[None], sol.trans[None], logits[None],
                            iters=final_icp, fraction=final_fraction)
        sol = sol._replace(rot=jnp.where(use[:, None, None], R[0], sol.rot), trans=jnp.where(use[:, None], t[0], sol.trans))
    return sol, hyps


_STATIC = ("hypotheses", "tol", "keep", "refit", "overlap", "icp_iters", "min_score", "solve_iters", "cycle_tol",
           "cycles", "final_icp", "final_fraction")


@functools.partial(jit, static_argnames=_STATIC)
def assemble_batch(points_BxPxNx3, mask_BxP, matches: Matches, key, hypotheses: int = 128, tol: float = TOL,
                   keep: int = 4, refit: int = 3, overlap: float = 0.0, icp_iters: int = 0,
                   min_score: float = MIN_SCORE, solve_iters: int = 8, cycle_tol: float = CYCLE_TOL,
                   cycles: bool = True, final_icp: int = 0, final_fraction: float = 0.2):
    """:func:`assemble` vmapped over a batch (``matches`` with a leading batch axis; sample ``b``
    draws with ``fold_in(key, b)``), jit-compiled with every option static."""
    kw = dict(hypotheses=hypotheses, tol=tol, keep=keep, refit=refit, overlap=overlap, icp_iters=icp_iters,
              min_score=min_score, solve_iters=solve_iters, cycle_tol=cycle_tol, cycles=cycles, final_icp=final_icp,
              final_fraction=final_fraction)
    keys = jax.vmap(lambda b: jax.random.fold_in(key, b))(jnp.arange(mask_BxP.shape[0]))
    return jax.vmap(lambda p, m, mt, k: assemble(p, m, mt, k, **kw))(points_BxPxNx3, mask_BxP, matches, keys)
