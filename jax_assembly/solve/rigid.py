"""Rigid fits and the soft matching's scales, shared by the ICP (:mod:`.icp`), the greedy pairwise
assembly (:mod:`.greedy`) and the matching pipeline's pairwise consensus (:mod:`.pairwise`)."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .. import geometry as g

__all__ = ["rigid_fit", "start_rotations", "SIGMA", "TAU", "MATCH"]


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
    (normalised Gaussian quaternions from a fixed seed): the restarts of :func:`.icp.refine_poses`'s
    search, the same on every call."""
    rng = np.random.default_rng(20231)
    q = rng.normal(size=(max(count - 1, 0), 4))
    q = np.concatenate([[[1.0, 0.0, 0.0, 0.0]], q / np.linalg.norm(q, axis=-1, keepdims=True)])[:count]
    with jax.ensure_compile_time_eval():   # a constant, also when called under jit
        return np.asarray(g.quaternion_to_matrix(jnp.asarray(q, jnp.float32)))


MATCH = 0.04
"""Scale of a contact point's "has a partner" score in the search (``exp(-d^2 / (2 MATCH^2))``)."""
