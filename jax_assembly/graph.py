"""k-nearest-neighbour graphs and edge features for one point set.

All functions act on a single set (``x_NxD`` or ``x_NxCx3``); batch over parts
or objects with ``jax.vmap``. Neighbour lists include the point itself (its
distance is 0), as the reference DGCNN does.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from .geometry import pairwise_sq_dists
from .ops import matmul_last  # channel mixing with a row-major VJP

__all__ = [
    "knn",
    "knn_vectors",
    "gather_neighbors",
    "edge_features",
    "edge_linear",
    "neighbor_max",
]


def knn(x_NxD, k, mask_N=None):
    """Indices ``[N, k]`` of the ``k`` nearest points of every point (self included).

    Exact (all pairwise squared distances, ``lax.top_k``). With a boolean
    ``mask_N``, invalid points are never chosen as neighbours; if a set has fewer
    than ``k`` valid points the nearest valid neighbour is repeated. Rows of
    invalid query points are still filled with valid neighbours.
    """
    if x_NxD.ndim != 2:
        raise ValueError(f"knn expects [N, D] points, got shape {list(x_NxD.shape)}; vmap over batches")
    n = x_NxD.shape[0]
    if not 1 <= k <= n:
        raise ValueError(f"k must be in [1, N={n}], got {k}")
    neg = -pairwise_sq_dists(x_NxD, x_NxD)
    if mask_N is None:
        return jax.lax.top_k(neg, k)[1]
    neg = jnp.where(mask_N[None, :], neg, -jnp.inf)
    vals, idx = jax.lax.top_k(neg, k)
    # top_k ranks valid points first, so column 0 is valid whenever any point is.
    return jnp.where(jnp.isfinite(vals), idx, idx[:, :1])


def knn_vectors(x_NxCx3, k, mask_N=None):
    """:func:`knn` on vector features flattened to ``C * 3`` coordinates."""
    n = x_NxCx3.shape[0]
    return knn(x_NxCx3.reshape(n, -1), k, mask_N)


def gather_neighbors(x_Nx___, idx_Nxk):
    """``x[idx]``: ``[N, k, ...]`` neighbour features.

    The indices must lie in ``[0, N)`` (as :func:`knn`'s do). The gather clamps them
    (``mode="clip"``) instead of jnp.take's default bounds check with a NaN fill, a compare and
    select per gathered element that kept XLA:CPU from running the gather as plain copies
    (measured: the frame-averaged encoder's forward 2x faster)."""
    return jnp.take(x_Nx___, idx_Nxk, axis=0, mode="clip")


def edge_features(x_NxCx3, idx_Nxk):
    """DGCNN edge features ``[x_j - x_i, x_i]`` -> ``[N, k, 2C, 3]`` (vector layout).

    Works for scalar features too if given as ``[N, C, 1]``.
    """
    xj = gather_neighbors(x_NxCx3, idx_Nxk)
    xi = jnp.broadcast_to(x_NxCx3[:, None], xj.shape)
    return jnp.concatenate([xj - xi, xi], axis=-2)


def edge_linear(w_Ox2C, x_NxCx3, idx_Nxk, vec_axis=-1):
    """``W @ edge_features(x, idx)`` computed without building the edge tensor first.

    With ``W = [A | B]`` split over the two halves of the edge feature,
    ``A (x_j - x_i) + B x_i = A x_j + (B - A) x_i``: both maps act on the ``N``
    points, and only the ``O``-channel result is gathered. Returns ``[N, k, O, 3]``
    (``[N, k, 3, O]`` for the channels-last layout ``vec_axis=-2``).
    """
    chan = -2 if vec_axis == -1 else -1
    c = x_NxCx3.shape[chan]
    if w_Ox2C.shape[-1] != 2 * c:
        raise ValueError(f"edge weight expects {w_Ox2C.shape[-1]} = 2C input channels, C={c}")
    a, b = w_Ox2C[:, :c], w_Ox2C[:, c:]
    if vec_axis == -1:
        yj = jnp.einsum("oc,ncd->nod", a, x_NxCx3)
        yi = jnp.einsum("oc,ncd->nod", b - a, x_NxCx3)
    else:
        yj, yi = matmul_last(x_NxCx3, a), matmul_last(x_NxCx3, b - a)
    return gather_neighbors(yj, idx_Nxk) + yi[:, None]


@jax.custom_vjp
def neighbor_max(y_NxC, idx_Nxk):
    """``max_j y[idx[n, j], c]`` -> ``[N, C]``: the largest neighbour value per channel.

    Equal to ``jnp.max(y[idx], axis=1)``, with a gradient that skips the ``[N, k, C]`` scatter
    of that expression: only each ``(n, c)``'s selected neighbour receives ``dout[n, c]`` (one
    scatter of ``N x C`` values, measured 2.5x faster backward of the frame-averaged encoder).
    For a monotone ``act``, ``max_j act(y_j + b) = act(max_j y_j + b)``, which is how the
    EdgeConv layers use it. At exact ties the first neighbour in ``idx`` takes the gradient.
    """
    return jnp.max(gather_neighbors(y_NxC, idx_Nxk), axis=1)


def _neighbor_max_fwd(y_NxC, idx_Nxk):
    g = gather_neighbors(y_NxC, idx_Nxk)                                 # N x k x C
    m_NxC = jnp.max(g, axis=1)
    # the first maximal neighbour, as argmax picks it, but as two plain reductions: XLA:CPU
    # fuses argmax's (value, index) reduce with the gather into one slow loop (measured 1.5x
    # slower gradient of the frame-averaged encoder, whose four branches share idx)
    k = idx_Nxk.shape[1]
    first_NxC = jnp.min(jnp.where(g == m_NxC[:, None], jnp.arange(k, dtype=idx_Nxk.dtype)[:, None], k), axis=1)
    src_NxC = jnp.take_along_axis(idx_Nxk, first_NxC, axis=1)
    return m_NxC, (src_NxC, y_NxC.shape[0])


def _neighbor_max_bwd(res, dout_NxC):
    src_NxC, n = res
    cols = jnp.arange(dout_NxC.shape[-1])[None, :]
    dy = jnp.zeros((n,) + dout_NxC.shape[1:], dout_NxC.dtype).at[src_NxC, cols].add(dout_NxC)
    return dy, None


neighbor_max.defvjp(_neighbor_max_fwd, _neighbor_max_bwd)
