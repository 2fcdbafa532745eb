"""Stage 3 of the matching pipeline (:mod:`.pipeline`): the global solve, one pose per piece from
the pairwise hypotheses: cycle support (:func:`cycle_support`), a maximum spanning tree from the
anchor, then iteratively reweighted least squares over all pairs (chordal rotation averaging,
least-squares translations; :func:`global_solve`)."""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from .. import geometry as g
from .matches import valid_pairs
from .pairwise import Hypotheses

__all__ = ["CYCLE_TOL", "SIGMA_START", "MIN_SCORE", "Assembly", "global_solve", "cycle_support", "moments",
           "relative_from_global", "pose_discrepancy"]

CYCLE_TOL = 0.05
"""Two motions of a piece agree when they move its points by at most this much (RMS); the last
scale of the global solve's robust kernel, and what makes a pair accepted."""
SIGMA_START = 0.3
"""The robust kernel's first scale (a third of the object's size: every pair that is roughly right
counts by its score)."""
MIN_SCORE = 6.0
"""A pair whose best hypothesis scores below this (in matches' inlier weight, both directions counted:
three matched points each way) is no edge: fewer leave a rotation about their line free."""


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


def _exclusive_tree(anchor, edge_PxP, cs_PxPxT, ok_c, cR, ct, points_PxNx3, on_PxN, exclusive, radius, top):
    """Prim's tree from the anchor, each step choosing among the ``top`` best (pair, hypothesis)
    candidates by score times ``max(0, 1 - exclusive * conflict)``: ``conflict`` is the share of
    the new piece's probe points that land within ``radius`` of a *taken* point of a placed piece
    (an outer point, ``on`` false, or a contact point that another placed piece already covers).
    A wall is met by one piece only: a piece laid on a wall that a placed neighbour covers, or
    into a placed piece's outer surface, counts as little as it collides. Returns the tree's
    poses, parents and reached pieces."""
    P, N, _ = points_PxNx3.shape
    T = cs_PxPxT.shape[-1]
    eye = jnp.eye(3, dtype=cR.dtype)
    probe = _probe_idx(N)
    reached0 = jnp.arange(P) == anchor
    taken0 = reached0[:, None] & ~on_PxN
    score = jnp.where(edge_PxP[..., None] & ok_c, cs_PxPxT, -jnp.inf)
    r2 = radius * radius
    top = min(top, P * P * T)

    def grow(_, state):
        R, t, parent, reached, taken = state
        cand = jnp.where((~reached[:, None] & reached[None, :])[..., None], score, -jnp.inf).reshape(-1)
        vals, flat = jax.lax.top_k(cand, top)
        i, j, c = flat // (P * T), (flat // T) % P, flat % T
        Ri, ti = g.compose_poses(R[j], t[j], cR[i, j, c], ct[i, j, c])                     # top x ...: G_i = G_j M_ij
        world = g.apply_pose(R, t, points_PxNx3).reshape(P * N, 3)
        live = (reached[:, None] & taken).reshape(-1)
        x = jnp.einsum("kab,kmb->kma", Ri, points_PxNx3[i][:, probe]) + ti[:, None]        # top x M x 3
        d2 = jax.vmap(g.pairwise_sq_dists, (0, None))(x, world)                             # top x M x PN
        conflict = jnp.mean(jnp.any((d2 < r2) & live[None, None], -1), -1)
        adj = jnp.where(jnp.isfinite(vals), vals * jnp.maximum(0.0, 1.0 - exclusive * conflict), -jnp.inf)
        b = jnp.argmax(adj)
        ok = jnp.isfinite(adj[b])
        k, Rk, tk = i[b], Ri[b], ti[b]
        one = ok & (jnp.arange(P) == k)
        xk = g.apply_pose(Rk, tk, points_PxNx3[k])                                          # N x 3
        dk = g.pairwise_sq_dists(world, xk)                                                  # PN x N
        covered = (jnp.min(dk, 1) < r2).reshape(P, N) & reached[:, None] & on_PxN            # placed walls k covers
        mine = ~on_PxN[k] | (jnp.min(jnp.where(reached.repeat(N)[:, None], dk, jnp.inf), 0) < r2)
        taken = jnp.where(ok, taken | covered | (one[:, None] & mine[None]), taken)
        return (jnp.where(one[:, None, None], Rk, R), jnp.where(one[:, None], tk, t),
                jnp.where(one, j[b], parent), reached | one, taken)

    state = (jnp.broadcast_to(eye, (P, 3, 3)), jnp.zeros((P, 3), cR.dtype), jnp.full((P,), -1), reached0, taken0)
    R, t, parent, reached, _ = jax.lax.fori_loop(0, P - 1, grow, state)
    return R, t, parent, reached


def _probe_idx(N, M=32):
    stride = max(1, N // M)
    return jnp.arange(0, stride * min(M, N), stride)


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
                 cycles: bool = True, contact_PxN=None, exclusive: float = 0.0, exclusive_radius: float = 0.03,
                 exclusive_top: int = 32) -> Assembly:
    """One pose per piece from the pairwise hypotheses (module docstring, stage 3; ``hyps``
    symmetric, as :func:`~.pairwise.pair_hypotheses` and :func:`~.pairwise.symmetric_hypotheses` give them).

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
    reach keep the identity and are not ``placed``.

    With ``exclusive > 0`` and the pieces' contact weights ``contact [P, N]``, the tree is grown
    by :func:`_exclusive_tree` instead: among the ``exclusive_top`` best candidate edges (any kept
    hypothesis, not only each pair's best), each step prefers the one whose new piece collides
    least (within ``exclusive_radius``) with the outer surfaces of the placed pieces and with
    walls that a placed piece already covers."""
    P = points_PxNx3.shape[0]
    mask = mask_P.astype(bool)
    anchor = g.largest_part(points_PxNx3[None], mask[None])[0]
    mom = moments(points_PxNx3)
    cR, ct, cs = hyps.rot, hyps.trans, hyps.score                                        # P x P x T ...
    ok_c = cs >= min_score
    edge = valid_pairs(mask) & jnp.any(ok_c, -1)
    support, tri = cycle_support(mom, hyps, edge, min_score, cycle_tol)
    cs = jnp.where(cycles, cs * (1.0 + support) / (1.0 + tri[..., None]), cs)     # cycles may be traced
    best_c = jnp.argmax(jnp.where(ok_c, cs, -1.0), -1)
    best_s = jnp.max(jnp.where(ok_c, cs, 0.0), -1)
    if exclusive > 0 and contact_PxN is not None:
        R, t, parent, reached = _exclusive_tree(anchor, edge, cs, ok_c, cR, ct, points_PxNx3,
                                                (contact_PxN >= 0.5) & mask[:, None], exclusive, exclusive_radius,
                                                exclusive_top)
    else:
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

