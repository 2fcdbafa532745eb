"""Vector Neuron layers as pure functions over parameter pytrees.

A vector-neuron feature is a list of 3D vectors: ``x_...xCx3`` (any leading axes,
``C`` vector channels, a trailing axis of size 3). Rotating every input point by
``Q`` (``x -> Q x``) turns a feature ``x`` into ``x @ Q.T``; every layer here
satisfies ``f(x @ Q.T) == f(x) @ Q.T`` (equivariance) or ``f(x @ Q.T) == f(x)``
(invariance, :func:`std_feature_apply`'s first output).

Each layer is an ``*_init(key, ...) -> params`` / ``*_apply(params, x, ...)``
pair; params are plain dicts of ``jnp`` arrays.

Normalisation
-------------
:func:`norm_apply` is a *stateless* vector-norm normalisation: the norms
``|x_c|`` are standardised with statistics of the sample itself (over points for
``mode='instance'``, over channels for ``mode='layer'``), then an affine map
per channel is applied and the vectors are rescaled to the new norms. It is
equivariant for the same reason VN batch-norm is (norms are invariant), but it
carries no running averages: a part's features never depend on the other
samples of a batch (padded parts cannot pollute statistics), inference and
training compute the same function, and the train state has no extra
collection to thread, resume or shard.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from .geometry import check_last_dims

__all__ = [
    "EPS",
    "linear_init", "linear_apply",
    "leaky_relu_init", "leaky_relu_apply", "directional_leaky_relu",
    "norm_init", "norm_apply",
    "block_init", "block_apply",
    "mean_pool", "max_pool_init", "max_pool_apply",
    "std_feature_init", "std_feature_apply",
    "invariant_norms",
]

EPS = 1e-6
NORM_MODES = ("instance", "layer", "none")


def _uniform(key, shape, fan_in):
    bound = 1.0 / math.sqrt(max(fan_in, 1))
    return jax.random.uniform(key, shape, jnp.float32, -bound, bound)


def _check_vn(x, c=None, name="vector feature"):
    check_last_dims(x, (3,), name)
    if jnp.ndim(x) < 2:
        raise ValueError(f"{name} must have shape [..., C, 3], got {list(jnp.shape(x))}")
    if c is not None and jnp.shape(x)[-2] != c:
        raise ValueError(f"{name} has {jnp.shape(x)[-2]} vector channels, layer expects {c}")


# ----------------------------------------------------------------------------- linear
def linear_init(key, c_in, c_out):
    """Bias-free channel mixing ``W`` (``c_out x c_in``); a bias would break equivariance."""
    return {"w": _uniform(key, (c_out, c_in), c_in)}


def linear_apply(params, x_xCx3):
    """``y_o = sum_c W[o, c] x_c`` -> ``[..., c_out, 3]``."""
    w = params["w"]
    _check_vn(x_xCx3, w.shape[1])
    return jnp.einsum("oc,...cd->...od", w, x_xCx3)


# ----------------------------------------------------------------------------- leaky relu
def directional_leaky_relu(x_xCx3, d_xDx3, negative_slope=0.2):
    """VN leaky ReLU of ``x`` against learned directions ``d`` (``D == C`` or ``D == 1``).

    Where ``<x, d> >= 0`` the vector passes; otherwise its component along ``d`` is
    removed; the result is mixed with ``negative_slope * x``.
    """
    dot = jnp.sum(x_xCx3 * d_xDx3, axis=-1, keepdims=True)
    d_sq = jnp.sum(d_xDx3 * d_xDx3, axis=-1, keepdims=True)
    proj = x_xCx3 - (dot / (d_sq + EPS)) * d_xDx3
    relu = jnp.where(dot >= 0, x_xCx3, proj)
    return negative_slope * x_xCx3 + (1.0 - negative_slope) * relu


def leaky_relu_init(key, c, share=False):
    """Direction map ``U`` (``c -> c`` or ``c -> 1`` if ``share``) for a standalone VN leaky ReLU."""
    return {"dir": _uniform(key, (1 if share else c, c), c)}


def leaky_relu_apply(params, x_xCx3, negative_slope=0.2):
    """Standalone VN leaky ReLU: directions ``d = U x`` from the layer input itself."""
    d = jnp.einsum("oc,...cd->...od", params["dir"], x_xCx3)
    return directional_leaky_relu(x_xCx3, d, negative_slope)


# ----------------------------------------------------------------------------- norm
def norm_init(c):
    """Per-channel affine ``(gamma, beta)`` applied to the standardised vector norms."""
    return {"gamma": jnp.ones((c,), jnp.float32), "beta": jnp.zeros((c,), jnp.float32)}


def norm_apply(params, x_xCx3, mode="instance", mask=None):
    """Stateless vector-norm normalisation (see the module docstring).

    ``mode='instance'``: statistics per channel over all leading axes (the points,
    and neighbours, of one sample); ``mask`` (boolean, shape = the first leading
    axes of ``x``) excludes padded points from the statistics.
    ``mode='layer'``: statistics over the channels at every leading position.
    ``mode='none'``: identity.
    """
    if mode not in NORM_MODES:
        raise ValueError(f"unknown norm mode {mode!r}; expected one of {NORM_MODES}")
    if mode == "none":
        return x_xCx3
    _check_vn(x_xCx3)
    n = jnp.sqrt(jnp.sum(x_xCx3 * x_xCx3, axis=-1) + EPS * EPS)  # [..., C]
    if mode == "instance":
        if n.ndim < 2:
            raise ValueError("instance norm needs at least one leading (point) axis")
        axes = tuple(range(n.ndim - 1))
        if mask is None:
            mean = jnp.mean(n, axis=axes)
            var = jnp.mean(jnp.square(n - mean), axis=axes)
        else:
            m = mask.reshape(mask.shape + (1,) * (n.ndim - mask.ndim)).astype(n.dtype)
            m = jnp.broadcast_to(m, n.shape)
            cnt = jnp.maximum(jnp.sum(m, axis=axes), 1.0)
            mean = jnp.sum(n * m, axis=axes) / cnt
            var = jnp.sum(jnp.square(n - mean) * m, axis=axes) / cnt
    else:  # layer
        mean = jnp.mean(n, axis=-1, keepdims=True)
        var = jnp.mean(jnp.square(n - mean), axis=-1, keepdims=True)
    n_new = (n - mean) * jax.lax.rsqrt(var + 1e-5) * params["gamma"] + params["beta"]
    return x_xCx3 * (n_new / n)[..., None]


# ----------------------------------------------------------------------------- block
def block_init(key, c_in, c_out, share=False, norm=True):
    """Linear + norm + leaky ReLU (the VN-DGCNN building block).

    The leaky ReLU's directions come from the *block input* through their own
    bias-free map (``c_in -> c_out``, or ``c_in -> 1`` when ``share``).
    """
    k1, k2 = jax.random.split(key)
    p = {"lin": linear_init(k1, c_in, c_out), "dir": linear_init(k2, c_in, 1 if share else c_out)}
    if norm:
        p["norm"] = norm_init(c_out)
    return p


def block_apply(params, x_xCx3, norm_mode="instance", mask=None, negative_slope=0.2):
    """``leaky(norm(W x), U x)`` -> ``[..., c_out, 3]``."""
    y = linear_apply(params["lin"], x_xCx3)
    if "norm" in params:
        y = norm_apply(params["norm"], y, norm_mode, mask)
    d = linear_apply(params["dir"], x_xCx3)
    return directional_leaky_relu(y, d, negative_slope)


# ----------------------------------------------------------------------------- pooling
def mean_pool(x_xNxCx3, axis=-3, mask=None):
    """Mean over ``axis`` (default: the point axis of ``[..., N, C, 3]``).

    ``mask`` (boolean, shape of ``x`` up to and including ``axis``) excludes padded entries.
    """
    if mask is None:
        return jnp.mean(x_xNxCx3, axis=axis)
    axis = axis % x_xNxCx3.ndim
    m = mask.reshape(mask.shape + (1,) * (x_xNxCx3.ndim - mask.ndim)).astype(x_xNxCx3.dtype)
    return jnp.sum(x_xNxCx3 * m, axis=axis) / jnp.maximum(jnp.sum(m, axis=axis), 1.0)


def max_pool_init(key, c):
    """Direction map for VN max pooling."""
    return {"dir": _uniform(key, (c, c), c)}


def max_pool_apply(params, x_xNxCx3, axis=-3, mask=None):
    """VN max pooling: per channel, keep the vector with the largest projection
    onto its learned direction ``d = U x`` (an equivariant choice)."""
    axis = axis % x_xNxCx3.ndim
    d = jnp.einsum("oc,...cd->...od", params["dir"], x_xNxCx3)
    score = jnp.sum(x_xNxCx3 * d, axis=-1)  # [..., N, C]
    if mask is not None:
        m = mask.reshape(mask.shape + (1,) * (score.ndim - mask.ndim))
        score = jnp.where(m, score, -jnp.inf)
    best = jnp.argmax(score, axis=axis)
    idx = jnp.expand_dims(best, axis)[..., None]
    return jnp.squeeze(jnp.take_along_axis(x_xNxCx3, idx, axis=axis), axis)


# ----------------------------------------------------------------------------- invariants
def std_feature_init(key, c):
    """Learned-frame head ``c -> c/2 -> c/4 -> 3`` vectors."""
    k1, k2, k3 = jax.random.split(key, 3)
    c2, c4 = max(c // 2, 1), max(c // 4, 1)
    return {
        "b1": block_init(k1, c, c2),
        "b2": block_init(k2, c2, c4),
        "frame": linear_init(k3, c4, 3),
    }


def std_feature_apply(params, x_xCx3, norm_mode="layer", mask=None):
    """Invariant features ``x @ Z^T`` (``[..., C, 3]``) and the learned frame ``Z`` (``[..., 3, 3]``).

    ``Z`` is three equivariant vectors predicted from ``x``; since both ``x`` and ``Z``
    rotate the same way, ``x @ Z^T`` is SO(3)-invariant.
    """
    z = block_apply(params["b1"], x_xCx3, norm_mode, mask)
    z = block_apply(params["b2"], z, norm_mode, mask)
    frame = linear_apply(params["frame"], z)  # [..., 3, 3], rows are vectors
    inv = jnp.einsum("...cd,...kd->...ck", x_xCx3, frame)
    return inv, frame


def invariant_norms(x_xCx3):
    """SO(3)-invariant vector norms ``[..., C]`` (finite gradient at zero)."""
    return jnp.sqrt(jnp.sum(x_xCx3 * x_xCx3, axis=-1) + EPS * EPS)
