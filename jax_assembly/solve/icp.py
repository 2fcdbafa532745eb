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
   :func:`.rigid.rigid_fit`).

Everything happens in the assembled frame on posed points, so a rotation or shift of any input
part changes nothing (the network's poses absorb it): the refinement keeps the equivariance,
and, matches being soft, it is a continuous function of its inputs except where a point enters
or leaves a top-``K`` contact set (``fraction=1`` uses every point). The order of the parts does
not matter either (simultaneous updates; the anchor is the largest part, whatever its slot).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from .. import geometry as g
from .greedy import BODY, greedy_assembly
from .rigid import MATCH, SIGMA, TAU, rigid_fit, start_rotations

__all__ = ["PRIOR", "refine_poses"]


PRIOR = 0.1
"""The search's penalty per radian of turn away from the network's relative rotations."""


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
    they are): the part's rotation is turned by each of :func:`.rigid.start_rotations` (the first is
    the identity) about its posed contact centroid, the ICP moves that part alone from each
    start, and the run that scores best is kept (:func:`_fit_score`: how many of its contact
    points end with a partner, less a penalty for turning away from the network's relative
    rotations); then the ICP moves all parts together as without the search. The turns act in
    the assembled frame, so the search keeps the equivariance, and the order goes by the parts'
    sizes, not their slots.

    ``greedy`` (with ``starts > 1``) builds the assembly from pairs instead, for pieces whose
    network poses are far off (:func:`.greedy.greedy_assembly`): every ordered pair of parts is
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
    registration by that weight times the share of the moving part's outer surface (:data:`~.greedy.BODY`
    of its points, weighted by ``1 - sigmoid(logit)``) that ends within about
    :data:`.greedy.OVERLAP_SCALE` of the other part's points: outer surfaces do not touch in an assembly."""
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
        R, t = greedy_assembly(pair_src, pair_w, mask, anchor, R, t, iters, starts, prior, body=body,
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
