"""Part correlation ``H_i = 1/(N-1) sum_{j != i, j valid} G_j @ F_i`` in factored form.

``G_j = Linear(3 -> f)(inv_j) = inv_j @ W.T + 1 b.T`` has rank <= 4. Writing
``A_j = [inv_j, 1]`` (``f x 4``) and ``B = [W.T; b.T]`` (``4 x f``), ``G_j = A_j B``
and ``G_j F_i = A_j (B F_i)``: the sum over ``j`` is taken over the ``f x 4``
factors and the only product with ``F_i`` is ``4 x f`` by ``f x 3``. No ``f x f``
matrix is ever built.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["g_proj_init", "mean_of_other_parts", "correlate", "dense_G"]


def g_proj_init(key, f):
    """``Linear(3 -> f)`` with bias, initialised like PyTorch's ``nn.Linear``."""
    kw, kb = jax.random.split(key)
    bound = 1.0 / jnp.sqrt(3.0)
    return {
        "w": jax.random.uniform(kw, (f, 3), jnp.float32, -bound, bound),
        "b": jax.random.uniform(kb, (f,), jnp.float32, -bound, bound),
    }


def _factors(params, inv_xfx3):
    ones = jnp.ones(inv_xfx3.shape[:-1] + (1,), inv_xfx3.dtype)
    A = jnp.concatenate([inv_xfx3, ones], axis=-1)                       # ... x f x 4
    B = jnp.concatenate([params["w"].T, params["b"][None, :]], axis=0)   # 4 x f
    return A, B


def dense_G(params, inv_xfx3):
    """The ``f x f`` invariant feature ``G`` itself (for tests and inspection only)."""
    A, B = _factors(params, inv_xfx3)
    return A @ B


def mean_of_other_parts(x_BxPx, mask_BxP):
    """For every part, the mean of ``x`` over the *other* valid parts of its object (any
    trailing shape); a part alone gets its own ``x`` back. Padded parts contribute nothing."""
    m = mask_BxP.astype(x_BxPx.dtype).reshape(mask_BxP.shape + (1,) * (x_BxPx.ndim - 2))
    n = jnp.sum(m, axis=1, keepdims=True)
    total = jnp.sum(x_BxPx * m, axis=1, keepdims=True)
    return jnp.where(n > 1, (total - x_BxPx * m) / jnp.maximum(n - 1, 1), x_BxPx)


def correlate(params, F_BxPxfx3, inv_BxPxfx3, mask_BxP):
    """``H_BxPxfx3``: each part's equivariant feature correlated with the other valid parts.

    ``N`` is the number of valid parts of each object; padded parts contribute
    nothing. For a one-part object there are no other parts; ``H_i`` then falls
    back to ``G_i F_i`` (no division by zero, still equivariant).
    """
    A, B = _factors(params, inv_BxPxfx3)
    others = mean_of_other_parts(A, mask_BxP)                            # B x P x f x 4
    M = jnp.einsum("kf,bpfd->bpkd", B, F_BxPxfx3)                        # B x P x 4 x 3
    return jnp.einsum("bpfk,bpkd->bpfd", others, M)
