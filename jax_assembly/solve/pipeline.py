"""Assemble pieces from point-to-point matches between them: the geometric stages of the matching
pipeline (no learning). Three stages, one module each, each a pure function of one sample (``[P, N, 3]`` points,
``[P]`` mask), jit-compiled by the caller and batched with ``jax.vmap`` (:func:`assemble_batch`):

1. **Matches** (:mod:`.matches`). :class:`~.matches.Matches` holds, for every ordered pair of pieces ``(i, j)``, ``K`` index
   pairs (a point of i, a point of j) and their weights: ``[P, P, K]`` arrays, never a ``P x P x N
   x N`` one. :func:`~.matches.true_matches` reads them off the ground truth for free (the points of i within
   ``eps`` of a point of j in the assembled frame, each with its nearest point of j); a learned
   matcher is to produce the same structure.
2. **Pairwise poses** (:mod:`.pairwise`, :func:`~.pairwise.pair_hypotheses`): for every pair, RANSAC over triplets of its
   matches (``hypotheses`` draws from ``jax.random``, weighted Kabsch :func:`~.rigid.rigid_fit` on
   each), every draw re-fitted on its inliers, scored by its matches' truncated-quadratic inlier
   weight (MSAC), and the ``keep`` best distinct ones kept (non-maximum suppression), optionally
   scored down by the share of outer surface that ends on the other piece (``overlap``, the
   penalty of the greedy assembly, :mod:`.greedy`) and the best one finished by :mod:`.icp`'s ICP
   (``icp_iters``).
3. **Global solve** (:mod:`.synchronize`, :func:`~.synchronize.global_solve`): every hypothesis is first weighted by the triangles
   that confirm it (:func:`~.synchronize.cycle_support`: through how many third pieces k the motions of (i, k)
   and (k, j) compose to it), so that a pair whose motion its cycles contradict counts less than
   the pairs that outvote it; a maximum spanning tree on those weighted scores, grown from the
   anchor (the largest piece, the PA* convention), gives first poses, and the non-tree edges are
   checked against them; then all pairs are refined jointly by iteratively reweighted least
   squares: chordal rotation averaging (a linear solve, then the nearest rotations), then
   least-squares translations, each pair weighted by its score times a robust kernel
   (Geman-McClure) of its disagreement with the current poses, the kernel's scale shrinking from
   :data:`~.synchronize.SIGMA_START` to :data:`~.synchronize.CYCLE_TOL`, and each pair using whichever of its kept hypotheses
   weighs most. So one wrong pair, even the best-scored one, does not misplace every piece grown
   from it where the triangles through it outnumber it (without the triangle weighting the
   refinement alone does not leave the wrong tree's basin: ``tests/test_matching.py``).

Poses map a piece's input points into the anchor's input frame (the anchor gets the identity):
``x -> R x + t``. A relative motion ``M_ij`` maps piece i's input frame into piece j's (``G_i = G_j
M_ij`` for the global poses ``G``).

Discontinuities, all fixed by the ``key`` argument or by the inputs: which matches are kept
(:func:`~.matches.true_matches` with ``count``), the RANSAC draws (one key per pair, ``fold_in(fold_in(key,
i), j)``, so padding a sample with more slots draws the same triplets), the inlier threshold
``tol``, the non-maximum suppression, the tree and every argmax over hypotheses. Matches are
indices, so rotating or shifting a piece's input changes no draw: its solved pose changes by
exactly that motion (``tests/test_matching.py``).
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from .._jit import jit
from .icp import refine_poses
from .matches import Matches, contact_points, valid_pairs
from .pairwise import TOL, pair_hypotheses
from .register import FINE, contact_hypotheses
from .synchronize import CYCLE_TOL, MIN_SCORE, global_solve

__all__ = ["assemble", "assemble_batch", "assemble_contacts"]


def assemble(points_PxNx3, mask_P, matches: Matches, key, hypotheses: int = 128, tol: float = TOL,
             keep: int = 4, refit: int = 3, overlap: float = 0.0, icp_iters: int = 0, min_score: float = MIN_SCORE,
             solve_iters: int = 8, cycle_tol: float = CYCLE_TOL, cycles: bool = True, final_icp: int = 0,
             final_fraction: float = 0.2):
    """Matches -> :func:`~.pairwise.pair_hypotheses` -> :func:`~.synchronize.global_solve`, for one sample; ``final_icp > 0``
    then runs that many rounds of :func:`~.icp.refine_poses`' joint ICP on the placed pieces (the
    anchor fixed; contact logits +4 on the points in a match, ``final_fraction`` of every piece's
    points as its contact set). Returns ``(Assembly, Hypotheses)``."""
    P, N, _ = points_PxNx3.shape
    hyps = pair_hypotheses(points_PxNx3, mask_P, matches, key, hypotheses=hypotheses, tol=tol, keep=keep,
                           refit=refit, overlap=overlap, icp_iters=icp_iters)
    sol = global_solve(points_PxNx3, mask_P, hyps, min_score=min_score, iters=solve_iters, cycle_tol=cycle_tol,
                       cycles=cycles)
    if final_icp > 0:
        w = matches.weight * valid_pairs(mask_P)[..., None]
        logits = jnp.where(contact_points(matches._replace(weight=w), P, N), 4.0, -4.0)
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


def assemble_contacts(points_PxNx3, mask_P, contact_PxN, key, candidates: int = 64, anchors: int = 16, turns: int = 8,
                      iters: int = 8, radius: float = 0.15, tol: float = TOL, keep: int = 4, overlap: float = 2.0,
                      finish: int = 3, fine: float = FINE, min_score: float = MIN_SCORE, solve_iters: int = 8,
                      cycle_tol: float = CYCLE_TOL, cycles: bool = True, exclusive: float = 0.0,
                      exclusive_radius: float = 0.03):
    """The pipeline without point matches, for one sample: the pieces' contact weights ``contact
    [P, N]`` (in [0, 1]) -> :func:`~.register.contact_hypotheses` (every pair registered on its
    contact points from seeded starts) -> :func:`~.synchronize.global_solve` (``exclusive > 0``: its
    tree avoids laying two pieces on one wall, from the same contact weights). Returns
    ``(Assembly, Hypotheses)``; jit it with the options static and ``jax.vmap`` it over samples."""
    hyps = contact_hypotheses(points_PxNx3, mask_P, contact_PxN, key, candidates=candidates, anchors=anchors,
                              turns=turns, iters=iters, radius=radius, tol=tol, keep=keep, overlap=overlap,
                              finish=finish, fine=fine)
    sol = global_solve(points_PxNx3, mask_P, hyps, min_score=min_score, iters=solve_iters, cycle_tol=cycle_tol,
                       cycles=cycles, contact_PxN=contact_PxN, exclusive=exclusive,
                       exclusive_radius=exclusive_radius)
    return sol, hyps
