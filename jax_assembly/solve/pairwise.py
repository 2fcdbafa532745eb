"""Stage 2 of the matching pipeline (:mod:`.pipeline`): pairwise consensus. For every pair of
pieces, RANSAC over triplets of its matches (:func:`ransac_pose`: weighted Kabsch on each draw,
MSAC scores, non-maximum suppression, re-fits on the inliers), ``keep`` motions of piece i into
piece j's frame per pair (:class:`Hypotheses`), optionally scored down by overlapping outer
surfaces and the best finished by the ICP (:func:`pair_hypotheses`). The draws are fixed by the
``key`` argument (one key per pair, ``fold_in(fold_in(key, i), j)``)."""
from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import geometry as g
from .greedy import BODY, OVERLAP_SCALE
from .icp import refine_poses
from .matches import Matches, contact_points, valid_pairs
from .rigid import rigid_fit

__all__ = ["TOL", "PROBE", "Hypotheses", "ransac_pose", "pair_hypotheses", "symmetric_hypotheses"]

TOL = 0.05
"""RANSAC's inlier distance: a match whose posed point of i lies within ``TOL`` of its point of j."""
PROBE = 32
"""Points of a piece (every ``N // PROBE``-th) on which two of its motions are compared."""


class Hypotheses(NamedTuple):
    """Per ordered pair, ``T`` motions of piece i into piece j's frame, best first: ``rot [P, P, T,
    3, 3]``, ``trans [P, P, T, 3]``, ``score [P, P, T]`` (MSAC inlier weight, after the overlap
    factor), ``inliers [P, P, T]`` (the weight of matches within ``tol``). Symmetric: ``(j, i)``
    holds the inverses of ``(i, j)``'s motions with the same scores (:func:`symmetric_hypotheses`)."""
    rot: jax.Array
    trans: jax.Array
    score: jax.Array
    inliers: jax.Array



def _pair_key(key, i, j):
    return jax.random.fold_in(jax.random.fold_in(key, i), j)



def _apply(R, t, x):
    return jnp.einsum("...ij,...kj->...ki", R, x) + t[..., None, :]


def _msac(res2, w, tol):
    return jnp.sum(w * jnp.maximum(0.0, 1.0 - res2 / (tol * tol)), -1)


def ransac_pose(src_Kx3, dst_Kx3, w_K, key, probe_Mx3=None, hypotheses: int = 128, tol: float = TOL,
                keep: int = 4, refit: int = 3):
    """Robust rigid motion from ``K`` weighted matches ``src -> dst``: ``hypotheses`` triplets drawn
    with ``key`` in proportion to the weights (without repetition within a triplet), each fitted by
    Kabsch (:func:`~.rigid.rigid_fit`) and scored by the MSAC weight ``sum w max(0, 1 - r^2 /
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
    scores 0. :func:`~.synchronize.global_solve` reads both directions."""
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
    outer points (those in no match) that end on the other piece (the greedy assembly's penalty,
    :data:`~.greedy.OVERLAP_SCALE`), and re-sorts. ``icp_iters > 0`` finishes each pair's best
    hypothesis with ``icp_iters`` rounds of :func:`~.icp.refine_poses`' soft ICP between the two
    pieces' matched points (those of the pair's matches as contact points, ``icp_fraction`` of the
    points as its contact sets); the finished motion replaces the best where it scores at least as
    well. Pairs with a padded piece score 0."""
    P, N, _ = points_PxNx3.shape
    iu, ju = (jnp.asarray(a) for a in np.triu_indices(P, 1))                           # U pairs
    probe = _probe_points(points_PxNx3)                                                  # P x M x 3
    w = matches.weight * valid_pairs(mask_P)[..., None]
    src, dst, wu = _pair_points(points_PxNx3, matches, w, iu, ju)
    keys = jax.vmap(_pair_key, (None, 0, 0))(key, iu, ju)
    fn = functools.partial(ransac_pose, hypotheses=hypotheses, tol=tol, keep=keep, refit=refit)
    R, t, score, inl = jax.vmap(fn)(src, dst, wu, keys, probe[iu])                       # U x T ...
    if icp_iters > 0:
        R, t, score, inl = _finish_best(points_PxNx3, matches, w, iu, ju, R, t, score, inl, src, dst, wu, tol,
                                        icp_iters, icp_fraction)
    if overlap > 0:
        outer = ~contact_points(matches._replace(weight=w), P, N)
        R, t, score, inl = with_overlap(points_PxNx3, outer, iu, ju, R, t, score, inl, overlap)
    return pair_table(P, iu, ju, R, t, score, inl)


def with_overlap(points_PxNx3, outer_PxN, iu, ju, R, t, score, inl, overlap):
    """The pairs' ``[U, T]`` hypotheses with every score multiplied by ``max(0, 1 - overlap *
    share)`` (:func:`_overlap_share` of the ``outer`` points) and re-sorted, best first."""
    score = score * jnp.maximum(0.0, 1.0 - overlap * _overlap_share(points_PxNx3, outer_PxN, iu, ju, R, t))
    order = jnp.argsort(-score, axis=-1)
    take = lambda x: jnp.take_along_axis(x, order.reshape(order.shape + (1,) * (x.ndim - 2)), axis=1)
    return take(R), take(t), take(score), take(inl)


def pair_table(P, iu, ju, R, t, score, inl) -> Hypotheses:
    """:class:`Hypotheses` from the hypotheses of the pairs ``(iu, ju)`` (``i < j``; ``[U, T, ...]``),
    their inverses for ``(j, i)`` (:func:`symmetric_hypotheses`); pairs not listed score 0."""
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

