"""The greedy pairwise assembly (``model.refine_greedy``, called by :func:`.icp.refine_poses`):
every ordered pair of parts registered by its contact points alone, from many starts, and the
assembly grown from the anchor along the best-meeting pairs."""
from __future__ import annotations

import jax
import jax.numpy as jnp

from .. import geometry as g
from .rigid import MATCH, SIGMA, TAU, rigid_fit, start_rotations

__all__ = ["ANCHORS", "BODY", "OVERLAP_SCALE", "greedy_assembly"]


ANCHORS = 3
"""The greedy assembly's places to start a pair's registration from, on each part of the pair:
its contact centroid and ``ANCHORS - 1`` contact points spread over its contact set (so every
start rotation is tried from ``ANCHORS ** 2`` offsets)."""

BODY = 32
"""Points of a part (every ``N // BODY``-th) whose contact with another part the overlap term counts."""
OVERLAP_SCALE = 0.02
"""Distance scale of the overlap term (``exp(-d^2 / (2 OVERLAP_SCALE^2))``)."""


def _spread_points(x_BxPxkx3, w_BxPxk, mu_BxPx3, count):
    """``[B, P, count, 3]``: the contact centroid, then ``count - 1`` contact points spread over the
    set (farthest-point order from the centroid, points of contact weight below 0.5 skipped
    where others are left): where a part's contact set spans several interfaces, the places a
    registration may start from."""
    heavy = w_BxPxk >= 0.5
    heavy = heavy | ~jnp.any(heavy, -1, keepdims=True)
    picked = [mu_BxPx3]
    d = jnp.sum((x_BxPxkx3 - mu_BxPx3[..., None, :]) ** 2, -1)
    for _ in range(count - 1):
        n = jnp.argmax(jnp.where(heavy, d, -1.0), -1)
        p = jnp.take_along_axis(x_BxPxkx3, n[..., None, None], axis=-2)[..., 0, :]
        picked.append(p)
        d = jnp.minimum(d, jnp.sum((x_BxPxkx3 - p[..., None, :]) ** 2, -1))
    return jnp.stack(picked, axis=-2)


def greedy_assembly(pair_src_BxPxPxkx3, pair_w_BxPxPxk, mask_BxP, anchor_B, R, t, iters, starts, prior,
                       anchors=ANCHORS, body=None, overlap=0.0):
    """The greedy assembly of :func:`.icp.refine_poses`. ``pair_src[b, i, j]`` are the points (input
    frame of part i) with which part i meets part j, ``pair_w[b, i, j]`` their weights: the part's
    whole contact set for every j in :func:`.icp.refine_poses`, or per neighbour where it is known
    which points meet which part. In the assembled frame of the poses ``(R, t)``:

    1. every ordered pair (i, j) of valid parts is registered by those points alone: i's set for
       j, posed, turned by each of :func:`.rigid.start_rotations` and shifted so that one of its
       :data:`ANCHORS` places (:func:`_spread_points`) lies on one of those of j's set for i, is
       moved by ``iters`` rounds of the soft-match ICP onto j's set (j fixed); the start whose
       result meets best is kept, as the motion ``M_ij`` and its score ``s_ij``: the weight of
       both sets that finds a partner within ``MATCH`` (both ways, per unit weight of a set),
       less ``prior`` per radian of ``M_ij``'s turn (the turn away from the poses' relative
       rotation), and with ``body = (points [B, P, M, 3], weights [B, P, M], all points [B, P, N,
       3])`` less ``overlap`` times the weighted share of i's ``M`` outer points that end within
       about :data:`OVERLAP_SCALE` of j's points;
    2. the assembly grows from the anchor (motion identity): in every round the unplaced part i
       and placed part j with the highest ``s_ij`` are joined, ``M_i = M_j M_ij``.

    Returns the poses moved by the ``M_i``. Everything acts on posed points, so rotating or
    shifting an input part changes nothing, and the choice goes by scores, not slots."""
    B, P, _, k, _ = pair_src_BxPxPxkx3.shape
    mov = jnp.einsum("bpij,bpqkj->bpqki", R, pair_src_BxPxPxkx3) + t[:, :, None, None]       # i's set for j, posed
    fix = jnp.swapaxes(mov, 1, 2)                                                            # j's set for i
    pm = pair_w_BxPxPxk
    pf = jnp.swapaxes(pm, 1, 2)
    log_pf = jnp.log(jnp.maximum(pf, 1e-12))
    eye = jnp.eye(3, dtype=mov.dtype)

    def apply(M, x):
        return jnp.einsum("...ij,...kj->...ki", M[0], x) + M[1][..., None, :]

    def centroid(x, w):
        return jnp.einsum("...k,...kd->...d", w, x) / jnp.maximum(jnp.sum(w, -1), 1e-12)[..., None]

    anc_mov = _spread_points(mov, pm, centroid(mov, pm), anchors)                             # B x P x P x T x 3
    anc_fix = jnp.swapaxes(anc_mov, 1, 2)

    if body is not None:                   # the moving part's outer points, the other part's points (posed)
        b_pts, b_w, full = body
        b_mov = jnp.einsum("bpij,bpmj->bpmi", R, b_pts) + t[:, :, None]
        b_mov = jnp.broadcast_to(b_mov[:, :, None], (B, P, P) + b_mov.shape[2:])           # B x P x P x M x 3
        b_w = jnp.broadcast_to(b_w[:, :, None], (B, P, P, b_w.shape[-1]))
        full = jnp.einsum("bpij,bpnj->bpni", R, full) + t[:, :, None]
        full = jnp.broadcast_to(full[:, None], (B, P, P) + full.shape[2:])                 # B x P x P x N x 3

    def one_start(start):
        Q, a, c = start
        R0 = jnp.broadcast_to(Q, (B, P, P, 3, 3))
        t0 = anc_fix[:, :, :, c] - jnp.einsum("ij,bpqj->bpqi", Q, anc_mov[:, :, :, a])        # B x P x P x 3

        def step(_, M):
            x = apply(M, mov)
            d2 = g.pairwise_sq_dists(x, fix)                                                # B x P x P x k x k
            soft = jax.nn.softmax(log_pf[..., None, :] - d2 / (2 * SIGMA ** 2), axis=-1)
            dst = jnp.einsum("...km,...md->...kd", soft, fix)
            e2 = jnp.sum((dst - x) ** 2, -1)
            dR, dt = rigid_fit(x, dst, pm * jnp.exp(-e2 / (2 * TAU ** 2)))
            return jnp.einsum("...ij,...jk->...ik", dR, M[0]), jnp.einsum("...ij,...j->...i", dR, M[1]) + dt

        M = jax.lax.fori_loop(0, iters, step, (R0, t0))
        d2 = g.pairwise_sq_dists(apply(M, mov), fix)
        near = lambda e2: jnp.exp(-e2 / (2 * MATCH ** 2))
        met = (jnp.sum(pm * near(jnp.min(d2, -1)), -1) / jnp.maximum(jnp.sum(pm, -1), 1e-12)
               + jnp.sum(pf * near(jnp.min(d2, -2)), -1) / jnp.maximum(jnp.sum(pf, -1), 1e-12))
        turn = g.geodesic_distance(M[0], jnp.broadcast_to(eye, M[0].shape))
        if body is not None:
            touch = jnp.exp(-jnp.min(g.pairwise_sq_dists(apply(M, b_mov), full), -1) / (2 * OVERLAP_SCALE ** 2))
            met = met - overlap * jnp.sum(b_w * touch, -1) / jnp.maximum(jnp.sum(b_w, -1), 1e-12)
        return M, met - prior * turn

    T = anc_mov.shape[3]
    Qs = jnp.asarray(start_rotations(starts), mov.dtype)
    combos = (jnp.repeat(Qs, T * T, axis=0), jnp.tile(jnp.repeat(jnp.arange(T), T), starts),
              jnp.tile(jnp.arange(T), starts * T))
    Ms, score = jax.lax.map(one_start, combos)                                               # S T T x B x P x P
    best = jnp.argmax(score, axis=0)                                                         # B x P x P
    M_R = jnp.take_along_axis(Ms[0], best[None, ..., None, None], axis=0)[0]                 # B x P x P x 3 x 3
    M_t = jnp.take_along_axis(Ms[1], best[None, ..., None], axis=0)[0]
    s_ij = jnp.max(score, axis=0)
    valid = mask_BxP[:, :, None] & mask_BxP[:, None, :] & ~jnp.eye(P, dtype=bool)[None]
    s_ij = jnp.where(valid, s_ij, -jnp.inf)

    placed0 = mask_BxP & (jnp.arange(P)[None] == anchor_B[:, None])
    G_R0 = jnp.broadcast_to(eye, (B, P, 3, 3))
    G_t0 = jnp.zeros((B, P, 3), mov.dtype)

    def grow(_, state):
        G_R, G_t, placed = state
        cand = jnp.where(~placed[:, :, None] & placed[:, None, :], s_ij, -jnp.inf)           # B x P(i) x P(j)
        flat = jnp.argmax(cand.reshape(B, P * P), -1)
        i, j = flat // P, flat % P
        ok = jnp.isfinite(jnp.max(cand.reshape(B, P * P), -1))                               # B: a pair is left
        take = lambda x, n: jnp.take_along_axis(x, n.reshape((B,) + (1,) * (x.ndim - 1)), axis=1)[:, 0]
        Rij = take(take(M_R, i), j)
        tij = take(take(M_t, i), j)
        Rj, tj = take(G_R, j), take(G_t, j)
        Ri_new = jnp.einsum("bij,bjk->bik", Rj, Rij)
        ti_new = jnp.einsum("bij,bj->bi", Rj, tij) + tj
        one = ok[:, None] & (jnp.arange(P)[None] == i[:, None])                              # B x P
        return (jnp.where(one[..., None, None], Ri_new[:, None], G_R),
                jnp.where(one[..., None], ti_new[:, None], G_t), placed | one)

    G_R, G_t, _ = jax.lax.fori_loop(0, P - 1, grow, (G_R0, G_t0, placed0))
    return jnp.einsum("bpij,bpjk->bpik", G_R, R), jnp.einsum("bpij,bpj->bpi", G_R, t) + G_t
