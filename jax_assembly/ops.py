"""Array primitives shared by the VN layers, the graph ops and the encoder.

:func:`matmul_last` is channel mixing over the last axis with a gradient that XLA's CPU
backend runs fast; :mod:`jax_assembly.vn`, :mod:`jax_assembly.graph` and the encoders
use it instead of a bare ``@``.
"""
from __future__ import annotations

import jax

__all__ = ["matmul_last"]


@jax.custom_vjp
def matmul_last(x, w):
    """``x @ w.T`` over the last axis of ``x`` (any leading axes), with a hand-written VJP.

    XLA's autodiff of a dot with several leading axes contracts the weight
    gradient over all of them and, on CPU, materialises the incoming gradient
    transposed (strided writes of the biggest tensors in the network). Here both
    gradients are plain 2-D matmuls on row-major data, and an optimisation
    barrier keeps the incoming gradient row-major (measured: 2x faster
    backward of a VN edge block).
    """
    return x @ w.T


def _matmul_last_fwd(x, w):
    return x @ w.T, (x, w)


def _matmul_last_bwd(res, dy):
    x, w = res
    dy = jax.lax.optimization_barrier(dy)
    dy2 = dy.reshape(-1, dy.shape[-1])
    dx = (dy2 @ w).reshape(x.shape)
    dw = dy2.T @ x.reshape(-1, x.shape[-1])
    return dx, dw


matmul_last.defvjp(_matmul_last_fwd, _matmul_last_bwd)
