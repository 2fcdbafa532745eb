"""Equivariance-test helpers, shipped as API so downstream code can check its own layers."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ._jit import jit
from .geometry import random_rotation

__all__ = ["rotate_vectors", "equivariance_error", "invariance_error", "assert_equivariant", "assert_invariant",
           "rigid_fit", "FLOAT32_EPS", "float32_atol"]

FLOAT32_EPS = float(np.finfo(np.float32).eps)
"""The float32 machine epsilon, ``2**-23``: one rounding moves a value by at most half of it, relative."""


def rotate_vectors(x_xCx3, Q_3x3):
    """Rotate every 3-vector of a feature by ``Q`` (``v -> Q v``)."""
    return jnp.einsum("ij,...j->...i", Q_3x3, x_xCx3)


def equivariance_error(fn, x_xCx3, Q_3x3):
    """``max |fn(Q x) - Q fn(x)|`` over all outputs (``fn`` returns one array or a tuple)."""
    out = jax.tree_util.tree_leaves(fn(x_xCx3))
    out_rot = jax.tree_util.tree_leaves(fn(rotate_vectors(x_xCx3, Q_3x3)))
    return max(float(jnp.max(jnp.abs(r - rotate_vectors(o, Q_3x3)))) for o, r in zip(out, out_rot))


def invariance_error(fn, x_xCx3, Q_3x3):
    """``max |fn(Q x) - fn(x)|`` over all outputs."""
    out = jax.tree_util.tree_leaves(fn(x_xCx3))
    out_rot = jax.tree_util.tree_leaves(fn(rotate_vectors(x_xCx3, Q_3x3)))
    return max(float(jnp.max(jnp.abs(r - o))) for o, r in zip(out, out_rot))


def _check(err_fn, fn, x, key, num_rotations, atol, what):
    fn = jit(fn)
    Qs = random_rotation(key, (num_rotations,))
    errs = [err_fn(fn, x, Qs[i]) for i in range(num_rotations)]
    worst = float(np.max(errs))
    if not worst <= atol:
        raise AssertionError(f"{what} error {worst:.3g} exceeds atol {atol:.3g} (over {num_rotations} rotations)")
    return worst


def assert_equivariant(fn, x_xCx3, key, num_rotations=4, atol=1e-5):
    """Assert ``fn(Q x) == Q fn(x)`` within ``atol`` for Haar-random ``Q``; returns the worst error.

    ``x`` holds vectors in its last axis (``[..., C, 3]``); ``fn`` maps such arrays to such arrays.

    Examples:
        A linear map of the channels is equivariant; adding a fixed vector is not:

        >>> import jax, jax.numpy as jnp
        >>> x = jax.random.normal(jax.random.PRNGKey(0), (5, 3))
        >>> W = jax.random.normal(jax.random.PRNGKey(1), (4, 5))
        >>> assert_equivariant(lambda v: W @ v, x, jax.random.PRNGKey(2)) < 1e-5
        True
        >>> assert_equivariant(lambda v: v + 1.0, x, jax.random.PRNGKey(2))
        Traceback (most recent call last):
        ...
        AssertionError: ...
    """
    return _check(equivariance_error, fn, x_xCx3, key, num_rotations, atol, "equivariance")


def assert_invariant(fn, x_xCx3, key, num_rotations=4, atol=1e-5):
    """Assert ``fn(Q x) == fn(x)`` within ``atol`` for Haar-random ``Q``; returns the worst error."""
    return _check(invariance_error, fn, x_xCx3, key, num_rotations, atol, "invariance")


def rigid_fit(a_Nx3, b_Nx3):
    """The rigid motion closest to mapping points ``a`` onto corresponding points ``b``
    (least squares, proper rotation, no scaling; float64): ``(G [3, 3], g [3], rms)`` with
    ``b ~ a @ G.T + g`` and ``rms`` the root-mean-square distance left.

    Examples:
        >>> import numpy as np
        >>> a = np.random.default_rng(0).normal(size=(10, 3))
        >>> G, g, rms = rigid_fit(a, a[:, [1, 0, 2]] * [1, 1, -1] + 5.0)  # a turn about z, a shift
        >>> bool(rms < 1e-12), np.round(g, 6).tolist()
        (True, [5.0, 5.0, 5.0])
    """
    a, b = np.asarray(a_Nx3, np.float64), np.asarray(b_Nx3, np.float64)
    ca, cb = a.mean(0), b.mean(0)
    U, _, Vt = np.linalg.svd((b - cb).T @ (a - ca))
    d = np.sign(np.linalg.det(U @ Vt))
    G = U @ np.diag([1.0, 1.0, d]) @ Vt
    g = cb - G @ ca
    rms = float(np.sqrt(np.mean(np.sum((a @ G.T + g - b) ** 2, axis=1))))
    return G, g, rms


def float32_atol(scale=1.0, depth=1, width=1, conditioning=1.0):
    """A worst-case absolute tolerance for a float32 computation evaluated twice with different
    roundings (another order of sums, a rotated input): ``depth`` layers of sums of ``width``
    terms, each rounding relative to the quantity's ``scale``, amplified by ``conditioning``
    (an eigen-decomposition or SVD: about the inverse relative gap of the values it separates).

    Examples:
        >>> f"{float32_atol(1.0, depth=2, width=10):.2e}"
        '2.38e-06'
    """
    return FLOAT32_EPS * float(scale) * max(depth, 1) * max(width, 1) * max(conditioning, 1.0)
