"""Stage 1 of the matching pipeline (:mod:`.pipeline`): matches between pieces. :class:`Matches`
holds, for every ordered pair of pieces ``(i, j)``, ``K`` index pairs (a point of i, a point of j)
and their weights: ``[P, P, K]`` arrays, never a ``P x P x N x N`` one. :func:`true_matches` reads
them off the ground truth; :func:`corrupt_matches` and :func:`spurious_matches` make them as
imprecise as a matcher might be. A learned matcher is to produce the same structure."""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from .. import geometry as g

__all__ = ["EPS", "Matches", "true_matches", "corrupt_matches", "spurious_matches", "valid_pairs", "contact_points"]

EPS = 0.04
"""Radius of a ground-truth match (the project's contact radius, ``losses.contact_labels``)."""


class Matches(NamedTuple):
    """For every ordered pair ``(i, j)``, ``K`` matches: point ``src[i, j, k]`` of piece i meets
    point ``dst[i, j, k]`` of piece j with weight ``weight[i, j, k]`` (0: no match). ``[P, P, K]``."""
    src: jax.Array
    dst: jax.Array
    weight: jax.Array



def _pairs(P):
    ii, jj = jnp.meshgrid(jnp.arange(P), jnp.arange(P), indexing="ij")
    return ii, jj



def valid_pairs(mask_P):
    """``[P, P]`` bool: the ordered pairs of two distinct valid pieces."""
    m = mask_P.astype(bool)
    return m[:, None] & m[None, :] & ~jnp.eye(m.shape[0], dtype=bool)



def contact_points(matches: Matches, P: int, N: int):
    """``[P, N]`` bool: the points of every piece that take part in a match (either side)."""
    on = (matches.weight > 0).astype(jnp.int32)
    src = jnp.zeros((P, N), jnp.int32).at[jnp.arange(P)[:, None, None], matches.src].max(on)
    dst = jnp.zeros((P, N), jnp.int32).at[jnp.arange(P)[None, :, None], matches.dst].max(on)
    return (src + dst) > 0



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
    valid = (d2 < eps * eps) & valid_pairs(mask_P)[..., None]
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
    empty = (jnp.sum(matches.weight, -1) == 0) & valid_pairs(mask_P)              # P x P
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

