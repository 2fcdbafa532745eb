"""Let geometry finish: refine the predicted poses by aligning the parts' predicted fracture
surfaces with each other (ICP with soft matches on the contact points, no learning).

Every valid part's contact set is its ``K`` points with the highest contact logits
(``model.contact_head``), each weighted by its contact probability ``sigmoid(logit)``. The
anchor (the largest part, as the anchored metrics choose it) stays where the network put it;
every other part, in ``iters`` rounds of simultaneous updates,

1. poses its contact points with its current pose,
2. matches each to a soft nearest contact point of the *other* valid parts (current poses): the
   mean of their points weighted by ``p_m exp(-d^2 / (2 SIGMA^2))``,
3. weighs each match by its own contact probability and by ``exp(-e^2 / (2 TAU^2))`` of the
   match distance ``e`` (a robust kernel instead of a hard trimming: points with no partner,
   such as a patch's rim, count little),
4. moves by the rigid motion that best aligns the weighted matches (weighted Kabsch,
   :func:`rigid_fit`).

Everything happens in the assembled frame on posed points, so a rotation or shift of any input
part changes nothing (the network's poses absorb it): the refinement keeps the equivariance,
and, matches being soft, it is a continuous function of its inputs except where a point enters
or leaves a top-``K`` contact set (``fraction=1`` uses every point). The order of the parts does
not matter either (simultaneous updates; the anchor is the largest part, whatever its slot).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .. import geometry as g

__all__ = ["rigid_fit", "SIGMA", "TAU", "MATCH", "PRIOR", "ANCHORS", "start_rotations", "refine_poses"]


def rigid_fit(src_xNx3, dst_xNx3, w_xN):
    """``(R, t)`` minimising ``sum_n w_n |R s_n + t - d_n|^2`` (weighted Kabsch, proper
    rotations only). Weights need not be normalised; all-zero weights give the identity."""
    wsum = jnp.sum(w_xN, axis=-1, keepdims=True)
    wn = w_xN / jnp.maximum(wsum, 1e-12)
    cs = jnp.einsum("...n,...nd->...d", wn, src_xNx3)
    cd = jnp.einsum("...n,...nd->...d", wn, dst_xNx3)
    M = jnp.einsum("...n,...ni,...nj->...ij", wn, dst_xNx3 - cd[..., None, :], src_xNx3 - cs[..., None, :])
    eye = jnp.broadcast_to(jnp.eye(3, dtype=M.dtype), M.shape)
    ok = wsum[..., None] > 0
    # a tiny multiple of the identity keeps the SVD defined for degenerate matches
    R = jnp.where(ok, g.nearest_rotation(M + 1e-9 * eye), eye)
    t = jnp.where(ok[..., 0], cd - jnp.einsum("...ij,...j->...i", R, cs), 0.0)
    return R, t


SIGMA = 0.02
"""Soft-match scale (objects have unit size; 512 points per part lie ~0.04 apart)."""
TAU = 0.05
"""Robust-kernel scale of the match distances."""


def start_rotations(count: int):
    """``[count, 3, 3]``: the identity, then ``count - 1`` fixed rotations drawn uniformly on SO(3)
    (normalised Gaussian quaternions from a fixed seed): the restarts of :func:`refine_poses`'s
    search, the same on every call."""
    rng = np.random.default_rng(20231)
    q = rng.normal(size=(max(count - 1, 0), 4))
    q = np.concatenate([[[1.0, 0.0, 0.0, 0.0]], q / np.linalg.norm(q, axis=-1, keepdims=True)])[:count]
    with jax.ensure_compile_time_eval():   # a constant, also when called under jit
        return np.asarray(g.quaternion_to_matrix(jnp.asarray(q, jnp.float32)))


MATCH = 0.04
"""Scale of a contact point's "has a partner" score in the search (``exp(-d^2 / (2 MATCH^2))``)."""
PRIOR = 0.1
"""The search's penalty per radian of turn away from the network's relative rotations."""


ANCHORS = 3
"""The greedy assembly's places to start a pair's registration from, on each part of the pair:
its contact centroid and ``ANCHORS - 1`` contact points spread over its contact set (so every
start rotation is tried from ``ANCHORS ** 2`` offsets)."""


def refine_poses(points_BxPxNx3, mask_BxP, rot_BxPx3x3, trans_BxPx3, logits_BxPxN, *, iters: int,
                 fraction: float = 0.15, consensus: bool = False, starts: int = 0, greedy: bool = False,
                 prior: float = PRIOR, overlap: float = 0.0, pair_logits_BxPxPxN=None):
    """The poses after ``iters`` rounds of ICP between the parts' contact sets (see the module
    docstring); ``fraction`` of every part's points form its contact set. The settings are
    keyword-only and named as the ``model.refine_*`` section of the config (the geometric solve,
    :func:`jax_assembly.model.solve`). Returns
    ``(rot, trans)``; padded parts keep theirs, and so does the anchor unless ``consensus``:
    then the refined assembly is finally moved by the one rigid motion that best maps all its
    points onto the network's assembly (every part votes for where the object is, not only the
    largest).

    ``starts > 1`` searches first, one moving part at a time (largest first, the others where
    they are): the part's rotation is turned by each of :func:`start_rotations` (the first is
    the identity) about its posed contact centroid, the ICP moves that part alone from each
    start, and the run that scores best is kept (:func:`_fit_score`: how many of its contact
    points end with a partner, less a penalty for turning away from the network's relative
    rotations); then the ICP moves all parts together as without the search. The turns act in
    the assembled frame, so the search keeps the equivariance, and the order goes by the parts'
    sizes, not their slots.

    ``greedy`` (with ``starts > 1``) builds the assembly from pairs instead, for pieces whose
    network poses are far off (:func:`_pairwise_assembly`): every ordered pair of parts is
    registered by its contact points alone (from every start), and the assembly grows from the
    anchor along the best-meeting pairs; then the joint ICP. A part's pose then depends on its
    neighbour's, not on the network's translation for it.
    ``prior`` is the search's penalty per radian of turn from the network's relative rotations
    (0 trusts the contact points alone). ``pair_logits[b, i, j, n]`` (greedy only; no model
    predicts them now: the true ones are ``losses.pair_contact_labels``), where given,
    say how likely point n of part i meets part j: each pair is then registered by its own
    sets, the ``fraction`` of i's points with the highest logits for j against those of j for
    i, instead of the parts' whole contact sets (a piece with several neighbours meets each
    with a different part of its fracture surface). ``overlap > 0`` (greedy only) also penalises a pair's
    registration by that weight times the share of the moving part's outer surface (:data:`BODY`
    of its points, weighted by ``1 - sigmoid(logit)``) that ends within about
    :data:`OVERLAP_SCALE` of the other part's points: outer surfaces do not touch in an assembly."""
    mask = mask_BxP.astype(bool)
    B, P, N, _ = points_BxPxNx3.shape
    k = max(4, min(N, int(round(fraction * N))))
    top, idx = jax.lax.top_k(logits_BxPxN, k)                                        # B x P x k
    src = jnp.take_along_axis(points_BxPxNx3, idx[..., None], axis=-2)              # B x P x k x 3 (input frame)
    prob = jax.nn.sigmoid(top) * mask[..., None]
    anchor = g.largest_part(points_BxPxNx3, mask)
    moves = mask & (jnp.arange(P)[None] != anchor[:, None])                          # B x P
    other = mask[:, None, :] & ~jnp.eye(P, dtype=bool)[None]                         # B x P(i) x P(j)
    log_b = jnp.where(jnp.repeat(other, k, axis=-1), jnp.log(jnp.maximum(prob.reshape(B, 1, P * k), 1e-12)),
                      -jnp.inf)                                                      # B x P x P*k
    has_other = jnp.any(other, axis=-1)[..., None]                                   # B x P x 1

    def matches(R, t):
        posed = jnp.einsum("bpij,bpkj->bpki", R, src) + t[:, :, None]                # B x P x k x 3
        flat = jnp.broadcast_to(posed.reshape(B, 1, P * k, 3), (B, P, P * k, 3))
        d2 = g.pairwise_sq_dists(posed, flat)                                        # B x P x k x P*k
        a = jax.nn.softmax(log_b[:, :, None, :] - d2 / (2 * SIGMA ** 2), axis=-1)
        dst = jnp.einsum("bpkm,bpmd->bpkd", a, flat)
        return posed, dst, jnp.sum((dst - posed) ** 2, axis=-1)

    def icp(R0, t0, moving):
        def step(_, pose):
            R, t = pose
            posed, dst, e2 = matches(R, t)
            w = prob * jnp.exp(-e2 / (2 * TAU ** 2)) * has_other
            dR, dt = rigid_fit(posed, dst, w)
            R_new = jnp.einsum("bpij,bpjk->bpik", dR, R)
            t_new = jnp.einsum("bpij,bpj->bpi", dR, t) + dt
            go = moving[..., None]
            return jnp.where(go[..., None], R_new, R), jnp.where(go, t_new, t)
        return jax.lax.fori_loop(0, iters, step, (R0, t0))

    R, t = rot_BxPx3x3, trans_BxPx3
    if starts > 1 and greedy:
        if pair_logits_BxPxPxN is not None:                                              # a set for every partner
            top_ij, idx_ij = jax.lax.top_k(pair_logits_BxPxPxN, k)                      # B x P x P x k
            pair_src = jnp.take_along_axis(points_BxPxNx3[:, :, None], idx_ij[..., None], axis=-2)
            pair_w = jax.nn.sigmoid(top_ij) * (mask[:, :, None] & mask[:, None, :])[..., None]
        else:                                                                            # every pair: the whole set
            pair_src = jnp.broadcast_to(src[:, :, None], (B, P, P, k, 3))
            pair_w = jnp.broadcast_to(prob[:, :, None], (B, P, P, k))
        body = None
        if overlap > 0:
            stride = max(1, N // BODY)
            bidx = jnp.arange(0, stride * min(BODY, N), stride)
            body = (points_BxPxNx3[:, :, bidx], 1.0 - jax.nn.sigmoid(logits_BxPxN[:, :, bidx]), points_BxPxNx3)
        R, t = _pairwise_assembly(pair_src, pair_w, mask, anchor, R, t, iters, starts, prior, body=body,
                                  overlap=overlap)
    elif starts > 1:
        mu = jnp.sum(prob[..., None] * src, axis=-2) / jnp.maximum(jnp.sum(prob, -1), 1e-12)[..., None]   # B x P x 3
        turns = jnp.asarray(start_rotations(starts), points_BxPxNx3.dtype)
        order = jnp.argsort(-g.part_sizes(points_BxPxNx3, mask), axis=-1)                  # B x P, largest first

        def search_part(j, pose):               # one part at a time, the others where they are
            R, t = pose
            one = moves & (jnp.arange(P)[None] == order[:, j][:, None])                      # B x P

            def run(Q):
                c = jnp.einsum("bpij,bpj->bpi", R, mu) + t                                   # posed contact centroids
                R0 = jnp.where(one[..., None, None], jnp.einsum("ij,bpjk->bpik", Q, R), R)
                t0 = jnp.where(one[..., None], c - jnp.einsum("bpij,bpj->bpi", R0, mu), t)
                R1, t1 = icp(R0, t0, one)
                return R1, t1, _fit_score(one, anchor, R1, rot_BxPx3x3, prob, matches(R1, t1)[2], has_other, prior)

            Rs, ts, score = jax.lax.map(run, turns)                                         # S x ...
            best = jnp.argmax(score, axis=0)                                                 # B
            return (jnp.take_along_axis(Rs, best[None, :, None, None, None], axis=0)[0],
                    jnp.take_along_axis(ts, best[None, :, None, None], axis=0)[0])

        R, t = jax.lax.fori_loop(0, P, search_part, (R, t))
    R, t = icp(R, t, moves)
    if consensus:
        refined = jnp.einsum("bpij,bpnj->bpni", R, points_BxPxNx3) + t[:, :, None]
        network = jnp.einsum("bpij,bpnj->bpni", rot_BxPx3x3, points_BxPxNx3) + trans_BxPx3[:, :, None]
        w = jnp.broadcast_to(mask[..., None], refined.shape[:-1]).astype(refined.dtype).reshape(B, -1)
        G, s = rigid_fit(refined.reshape(B, -1, 3), network.reshape(B, -1, 3), w)          # B x 3 x 3, B x 3
        R_c = jnp.einsum("bij,bpjk->bpik", G, R)
        t_c = jnp.einsum("bij,bpj->bpi", G, t) + s[:, None]
        R, t = jnp.where(mask[..., None, None], R_c, R), jnp.where(mask[..., None], t_c, t)
    return R, t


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


def _pairwise_assembly(pair_src_BxPxPxkx3, pair_w_BxPxPxk, mask_BxP, anchor_B, R, t, iters, starts, prior,
                       anchors=ANCHORS, body=None, overlap=0.0):
    """The greedy assembly of :func:`refine_poses`. ``pair_src[b, i, j]`` are the points (input
    frame of part i) with which part i meets part j, ``pair_w[b, i, j]`` their weights: the part's
    whole contact set for every j in :func:`refine_poses`, or per neighbour where it is known
    which points meet which part. In the assembled frame of the poses ``(R, t)``:

    1. every ordered pair (i, j) of valid parts is registered by those points alone: i's set for
       j, posed, turned by each of :func:`start_rotations` and shifted so that one of its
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


def _fit_score(scored_BxP, anchor_B, R, rot_net, prob_BxPxk, e2_BxPxk, has_other_BxPx1, prior=PRIOR):
    """``[B]``: how well the ``scored`` parts meet the others, for the search: the share of
    their contact mass (contact probabilities, parts that have another part) whose match lies
    within about ``MATCH``, less ``prior`` per radian that their rotations relative to the anchor
    are turned away from the network's (the network's relative pose is evidence too)."""
    w = prob_BxPxk * has_other_BxPx1 * scored_BxP[..., None]
    inlier = jnp.sum(w * jnp.exp(-e2_BxPxk / (2 * MATCH ** 2)), axis=(1, 2)) / jnp.maximum(jnp.sum(w, (1, 2)), 1e-12)
    pick = lambda x: jnp.take_along_axis(x, anchor_B.reshape((-1,) + (1,) * (x.ndim - 1)), axis=1)     # B x 1 x ...
    rel = jnp.einsum("bpij,bqkj->bpik", R, pick(R))
    rel_net = jnp.einsum("bpij,bqkj->bpik", rot_net, pick(rot_net))
    turn = g.geodesic_distance(rel, rel_net)                                                 # B x P
    turn = jnp.sum(turn * scored_BxP, -1) / jnp.maximum(jnp.sum(scored_BxP, -1), 1)
    return inlier - prior * turn



