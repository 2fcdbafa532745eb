"""Vector Neuron layers as pure functions over parameter pytrees.

A vector-neuron feature is a list of 3D vectors: ``x_...xCx3`` (any leading axes,
``C`` vector channels, a trailing axis of size 3). Rotating every input point by
``Q`` (``x -> Q x``) turns a feature ``x`` into ``x @ Q.T``; every layer here
satisfies ``f(x @ Q.T) == f(x) @ Q.T`` (equivariance) or ``f(x @ Q.T) == f(x)``
(invariance, :func:`std_feature_apply`'s first output).

Each layer is an ``*_init(key, ...) -> params`` / ``*_apply(params, x, ...)``
pair; params are plain dicts of ``jnp`` arrays.

Layout
------
The default layout has the vector axis last (``x_NxCx3``, ``vec_axis=-1``).
Every apply function also takes ``vec_axis=-2`` for the channels-last layout
``x_Nx3xC``, which XLA's CPU backend runs several times faster (channel mixing
is then a plain matmul over the contiguous last axis); the encoder uses it
internally. Both layouts compute the same function, which the tests check.

Normalisation
-------------
:func:`norm_apply` is a *stateless* vector-norm normalisation with statistics
of the sample itself (over its points for ``instance*`` modes, over channels for
``layer*`` modes). It is equivariant for the same reason VN batch-norm is
(norms are invariant), but it carries no running averages: a part's features
never depend on the other samples of a batch (padded parts cannot pollute
statistics), inference and training compute the same function, and the train
state has no extra collection to thread, resume or shard. The ``*_rms`` modes
(the model's default) only rescale each channel by the RMS of its norms;
the standardising modes reproduce VN batch-norm's affine map of the norms,
which turns near-zero vectors (direction = rounding noise) into unit-size ones
and, through a deep stack, amplifies float32 equivariance error ~1000x
(measured: 9e-3 vs 9e-6 relative after six layers at 512 points).
"""
from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp

from .geometry import masked_mean
from .ops import matmul_last

__all__ = [
    "EPS",
    "linear_init", "linear_apply",
    "leaky_relu_init", "leaky_relu_apply", "directional_leaky_relu",
    "norm_init", "norm_apply",
    "block_init", "block_apply", "block_mean_apply",
    "mean_pool", "max_pool_init", "max_pool_apply",
    "std_feature_init", "std_feature_apply",
    "invariant_norms",
]

EPS = 1e-6
NORM_MODES = ("instance", "layer", "instance_rms", "layer_rms", "none")


def _uniform(key, shape, fan_in):
    bound = 1.0 / math.sqrt(max(fan_in, 1))
    return jax.random.uniform(key, shape, jnp.float32, -bound, bound)


def _chan_axis(vec_axis):
    if vec_axis == -1:
        return -2
    if vec_axis == -2:
        return -1
    raise ValueError(f"vec_axis must be -1 ([..., C, 3]) or -2 ([..., 3, C]), got {vec_axis}")


def _check_vn(x, c=None, name="vector feature", vec_axis=-1):
    chan = _chan_axis(vec_axis)
    shape = list(jnp.shape(x))
    want = "[..., C, 3]" if vec_axis == -1 else "[..., 3, C]"
    if len(shape) < 2 or shape[vec_axis] != 3:
        raise ValueError(f"{name} must have shape {want}, got {shape}")
    if c is not None and shape[chan] != c:
        raise ValueError(f"{name} has {shape[chan]} vector channels, layer expects {c}")


def _mix(w, x, vec_axis):
    """Channel mixing ``y_o = sum_c w[o, c] x_c`` in either layout."""
    if vec_axis == -1:
        return jnp.einsum("oc,...cd->...od", w, x)
    return matmul_last(x, w)


# ----------------------------------------------------------------------------- linear
def linear_init(key, c_in, c_out):
    """Bias-free channel mixing ``W`` (``c_out x c_in``); a bias would break equivariance."""
    return {"w": _uniform(key, (c_out, c_in), c_in)}


def linear_apply(params, x_xCx3, vec_axis=-1):
    """``y_o = sum_c W[o, c] x_c`` -> ``[..., c_out, 3]``."""
    w = params["w"]
    _check_vn(x_xCx3, w.shape[1], vec_axis=vec_axis)
    return _mix(w, x_xCx3, vec_axis)


# ----------------------------------------------------------------------------- leaky relu
def _leaky(x, d, negative_slope, vec_axis, eps=None):
    dot = jnp.sum(x * d, axis=vec_axis, keepdims=True)
    d_sq = jnp.sum(d * d, axis=vec_axis, keepdims=True)
    return x - (1.0 - negative_slope) * jnp.minimum(dot, 0.0) / (d_sq + _eps(eps)) * d


def _eps(eps):
    return EPS if eps is None else eps


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3, 4))
def directional_leaky_relu(x_xCx3, d_xDx3, negative_slope=0.2, vec_axis=-1, eps=None):
    """VN leaky ReLU of ``x`` against learned directions ``d`` (``D == C`` or ``D == 1``).

    Where ``<x, d> >= 0`` the vector passes; otherwise its component along ``d`` is
    removed; the result is mixed with ``negative_slope * x``. Computed as
    ``x - (1 - slope) * min(<x, d>, 0) / (|d|^2 + eps) * d``, which is the same
    function with one multiply-add per element. The hand-written VJP recomputes
    the per-vector scalars from ``(x, d)`` in one fused pass (measured 2x faster
    than autodiff on CPU). ``eps`` (default :data:`EPS`) is added to ``|d|^2``.
    """
    return _leaky(x_xCx3, d_xDx3, negative_slope, vec_axis, eps)


def _leaky_fwd(x, d, negative_slope, vec_axis, eps):
    return _leaky(x, d, negative_slope, vec_axis, eps), (x, d)


def _leaky_bwd(negative_slope, vec_axis, eps, res, g):
    x, d = res
    t = jnp.sum(x * d, axis=vec_axis, keepdims=True)
    q = jnp.sum(d * d, axis=vec_axis, keepdims=True) + _eps(eps)
    s = jnp.where(t < 0, (1.0 - negative_slope) / q, 0.0)   # d out / d(projection), per vector
    gd = jnp.sum(g * d, axis=vec_axis, keepdims=True)
    s_gd, s_t = s * gd, s * t
    gx = g - s_gd * d
    gdir = -s_t * g - s_gd * x + (2.0 * s_t * gd / q) * d
    if gdir.shape != d.shape:  # shared direction: sum over the broadcast channels
        chan = -2 if vec_axis == -1 else -1
        gdir = jnp.sum(gdir, axis=chan, keepdims=True)
    return gx, gdir


directional_leaky_relu.defvjp(_leaky_fwd, _leaky_bwd)


def leaky_relu_init(key, c, share=False):
    """Direction map ``U`` (``c -> c`` or ``c -> 1`` if ``share``) for a standalone VN leaky ReLU."""
    return {"dir": _uniform(key, (1 if share else c, c), c)}


def leaky_relu_apply(params, x_xCx3, negative_slope=0.2, vec_axis=-1, eps=None):
    """Standalone VN leaky ReLU: directions ``d = U x`` from the layer input itself."""
    d = _mix(params["dir"], x_xCx3, vec_axis)
    return directional_leaky_relu(x_xCx3, d, negative_slope, vec_axis, eps)


# ----------------------------------------------------------------------------- norm
def norm_init(c):
    """Per-channel affine ``(gamma, beta)`` applied to the standardised vector norms."""
    return {"gamma": jnp.ones((c,), jnp.float32), "beta": jnp.zeros((c,), jnp.float32)}


def norm_apply(params, x_xCx3, mode="instance", mask=None, vec_axis=-1, eps=1e-5):
    """Stateless vector-norm normalisation (see the module docstring).

    Modes (statistics of the vector norms ``n_c = |x_c|``):

    * ``'instance'``: per channel over all leading axes (the points, and
      neighbours, of one sample); the norms are standardised, ``gamma * (n - mean) / std + beta``,
      and the vectors rescaled to them (VN batch-norm's map, with per-sample statistics);
    * ``'layer'``: the same with statistics over the channels at every leading position;
    * ``'instance_rms'`` / ``'layer_rms'``: scale only, ``x * gamma / rms(n)``. A pure
      per-channel rescaling, so it never turns a near-zero vector (whose direction is
      rounding noise) into a unit-size one: float32 equivariance errors stay at the
      level of the inputs' instead of being amplified through deep stacks;
    * ``'none'``: identity;
    * a callable ``mode(params, x, vec_axis) -> out``: a norm with state (the model's batch norm,
      :mod:`jax_assembly.model.norm_state`), which then owns the whole computation.

    ``mask`` (boolean, shape = the first leading axes of ``x``) excludes padded
    points from ``instance*`` statistics. ``eps`` is added to the variance (mean square
    for the RMS modes); with ``eps > 0`` the layer is not exactly scale-invariant for
    features whose mean square is comparable to ``eps``.
    """
    if callable(mode):  # a norm with state, bound to its layer by the caller (jax_assembly.model.norm_state)
        return mode(params, x_xCx3, vec_axis)
    if mode not in NORM_MODES:
        raise ValueError(f"unknown norm mode {mode!r}; expected one of {NORM_MODES}")
    if mode == "none":
        return x_xCx3
    _check_vn(x_xCx3, vec_axis=vec_axis)
    sq = jnp.sum(x_xCx3 * x_xCx3, axis=vec_axis)  # [..., C] in both layouts
    rms_only = mode.endswith("_rms")
    if mode.startswith("instance"):
        if sq.ndim < 2:
            raise ValueError("instance norm needs at least one leading (point) axis")
        axes = tuple(range(sq.ndim - 1))
        keep = False
    else:
        axes, keep = (-1,), True
    if mask is not None and mode.startswith("instance"):
        m = mask.reshape(mask.shape + (1,) * (sq.ndim - mask.ndim)).astype(sq.dtype)
        m = jnp.broadcast_to(m, sq.shape)
        cnt = jnp.maximum(jnp.sum(m, axis=axes), 1.0)
        mean_of = lambda v: jnp.sum(v * m, axis=axes) / cnt
    else:
        mean_of = lambda v: jnp.mean(v, axis=axes, keepdims=keep)
    if rms_only:
        scale = params["gamma"] * jax.lax.rsqrt(mean_of(sq) + eps)
        return x_xCx3 * jnp.expand_dims(scale, vec_axis)
    n = jnp.sqrt(sq + EPS * EPS)
    mean = mean_of(n)
    var = mean_of(jnp.square(n - mean))
    n_new = (n - mean) * jax.lax.rsqrt(var + eps) * params["gamma"] + params["beta"]
    return x_xCx3 * jnp.expand_dims(n_new / n, vec_axis)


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


def block_apply(params, x_xCx3, norm_mode="instance", mask=None, negative_slope=0.2, vec_axis=-1, eps=1e-5):
    """``leaky(norm(W x), U x)`` -> ``[..., c_out, 3]``."""
    y = linear_apply(params["lin"], x_xCx3, vec_axis)
    if "norm" in params:
        y = norm_apply(params["norm"], y, norm_mode, mask, vec_axis, eps)
    d = _mix(params["dir"]["w"], x_xCx3, vec_axis)
    return directional_leaky_relu(y, d, negative_slope, vec_axis)


def block_mean_apply(params, x_NxCx3, norm_mode="instance", negative_slope=0.2, vec_axis=-1, eps=1e-5):
    """``mean_n block_apply(params, x)[n]`` over the points ``n`` of ``x_NxCx3`` (one leading axis)
    -> ``[c_out, 3]`` (``[3, c_out]`` for ``vec_axis=-2``), without the ``N x c_out`` vectors.

    With a shared direction (``block_init(share=True)``) and a norm that only rescales channels
    (``'instance_rms'``, ``'none'``, or no norm), the block's output at point ``n`` is
    ``s * W x_n - (1 - slope) * min(s * <W x_n, d_n>, 0) / (|d_n|^2 + eps) * d_n`` with the
    per-channel scale ``s``, so its mean over the points is

    * ``s * W mean_n(x_n)`` (a linear map of the mean),
    * minus ``(1 - slope) / N`` times ``sum_n c_n d_n``: the scalars ``c_n`` are ``N x c_out``
      (``<W x_n, d_n> = W (x_n^T d_n)``), and ``s`` needs only the ``c_in x c_in`` second moment
      of ``x`` (``mean_n |W x_n|^2 = w S w^T``).

    The same function as :func:`block_apply` then the mean, with ``3x`` fewer values to compute
    and store; any other configuration falls back to exactly that composition.
    """
    w, u = params["lin"]["w"], params["dir"]["w"]
    has_norm = "norm" in params and norm_mode != "none"
    fast = x_NxCx3.ndim == 3 and u.shape[0] == 1 and (not has_norm or norm_mode == "instance_rms")
    if not fast:
        return jnp.mean(block_apply(params, x_NxCx3, norm_mode, None, negative_slope, vec_axis, eps), axis=0)
    _check_vn(x_NxCx3, w.shape[1], vec_axis=vec_axis)
    x = x_NxCx3 if vec_axis == -2 else jnp.swapaxes(x_NxCx3, -1, -2)    # N x 3 x C
    n = x.shape[0]
    d = matmul_last(x, u)[..., 0]                                        # N x 3 shared directions
    p = jnp.einsum("nv,nvc->nc", d, x)                                   # x_n^T d_n: N x C
    if has_norm:
        x2 = x.reshape(-1, x.shape[-1])
        S = (x2.T @ x2) / n                                              # C x C second moment
        scale = params["norm"]["gamma"] * jax.lax.rsqrt(jnp.sum((w @ S) * w, axis=1) + eps)
    else:
        scale = jnp.ones((w.shape[0],), x.dtype)
    t = matmul_last(p, w) * scale                                        # <s W x_n, d_n>: N x O
    coef = jnp.minimum(t, 0.0) / (jnp.sum(d * d, axis=-1, keepdims=True) + EPS)
    out = matmul_last(jnp.mean(x, axis=0), w) * scale - (1.0 - negative_slope) / n * (d.T @ coef)  # 3 x O
    return out if vec_axis == -2 else out.T


# ----------------------------------------------------------------------------- pooling
def mean_pool(x_xNxCx3, axis=-3, mask=None):
    """Mean over ``axis`` (default: the point axis of ``[..., N, C, 3]`` or ``[..., N, 3, C]``).

    ``mask`` (boolean, shape of ``x`` up to and including ``axis``) excludes padded entries.
    """
    return masked_mean(x_xNxCx3, mask, axis=axis)


def max_pool_init(key, c):
    """Direction map for VN max pooling."""
    return {"dir": _uniform(key, (c, c), c)}


def max_pool_apply(params, x_xNxCx3, axis=-3, mask=None, vec_axis=-1):
    """VN max pooling: per channel, keep the vector with the largest projection
    onto its learned direction ``d = U x`` (an equivariant choice)."""
    axis = axis % x_xNxCx3.ndim
    d = _mix(params["dir"], x_xNxCx3, vec_axis)
    score = jnp.sum(x_xNxCx3 * d, axis=vec_axis)  # [..., N, C]
    if mask is not None:
        m = mask.reshape(mask.shape + (1,) * (score.ndim - mask.ndim))
        score = jnp.where(m, score, -jnp.inf)
    best = jnp.argmax(score, axis=axis)
    idx = jnp.expand_dims(jnp.expand_dims(best, axis), vec_axis)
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


def std_feature_apply(params, x_xCx3, norm_mode="layer", mask=None, vec_axis=-1):
    """Invariant features ``x @ Z^T`` (``[..., C, 3]``) and the learned frame ``Z`` (``[..., 3, 3]``).

    ``Z`` is three equivariant vectors predicted from ``x``; since both ``x`` and ``Z``
    rotate the same way, ``x @ Z^T`` is SO(3)-invariant. With ``vec_axis=-2`` both
    outputs come transposed (``[..., 3, C]``, frame vectors as columns).
    """
    z = block_apply(params["b1"], x_xCx3, norm_mode, mask, vec_axis=vec_axis)
    z = block_apply(params["b2"], z, norm_mode, mask, vec_axis=vec_axis)
    frame = linear_apply(params["frame"], z, vec_axis)
    if vec_axis == -1:  # frame rows are the vectors
        inv = jnp.einsum("...cd,...kd->...ck", x_xCx3, frame)
    else:  # frame columns are the vectors
        inv = jnp.einsum("...dc,...dk->...kc", x_xCx3, frame)
    return inv, frame


def invariant_norms(x_xCx3, vec_axis=-1):
    """SO(3)-invariant vector norms ``[..., C]`` (finite gradient at zero)."""
    return jnp.sqrt(jnp.sum(x_xCx3 * x_xCx3, axis=vec_axis) + EPS * EPS)
