"""Batch normalisation with explicit running statistics, scalar and vector-neuron, as pure functions.

The stateless :func:`jax_assembly.vn.norm_apply` normalises every sample with its own
statistics. These functions are the other kind, the one the public release trains with
(``nn.BatchNorm*`` and its ``VNBatchNorm``): in train mode the statistics come from the whole
batch (every sample, point and neighbour at once, per channel) and update running averages;
in eval mode the running averages are used, so the layer is a fixed per-channel affine map.

* ``init(c) -> (params, stats)``: ``params = {"gamma", "beta"}`` (trained), ``stats = {"mean",
  "var"}`` (running averages, not trained: keep them out of the optimiser).
* ``apply(params, stats, y_xC, train, ...) -> (out, new_stats)``: scalar features, channels last.
* ``vn_apply(params, stats, x_xCx3, train, ...) -> (out, new_stats)``: vector features; the
  statistics are those of the vector norms ``n = |x_c|``, which are standardised
  (``gamma (n - mean) / sqrt(var + eps) + beta``), and each vector is rescaled to its new norm.
  Norms are invariant, so the layer is equivariant whatever the statistics.

Conventions follow PyTorch's batch norm, so weights trained there carry over: the
normalisation divides by the biased batch variance, the running variance is updated with the
unbiased one, ``new = (1 - momentum) * old + momentum * batch``. ``mask`` (boolean, the
shape of the leading axes of ``y`` it covers, e.g. ``[B]`` for parts or ``[B, N]``) keeps
padded entries out of the statistics (their outputs are computed, and meaningless). Inside
``jax.vmap(..., axis_name=name)`` pass ``axis_name=name`` to take the statistics over the
mapped axis as well (a batch norm over parts encoded one at a time).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["MOMENTUM", "EPS", "init", "apply", "vn_apply", "batch_moments"]

MOMENTUM = 0.1
"""Weight of the batch statistics in the running averages (PyTorch's default)."""
EPS = 1e-5
"""Added to the variance before the square root (PyTorch's default)."""


def init(c):
    """``(params, stats)`` of a ``c``-channel batch norm: identity affine map, running
    mean 0 and variance 1 (PyTorch's initial values)."""
    params = {"gamma": jnp.ones((c,), jnp.float32), "beta": jnp.zeros((c,), jnp.float32)}
    stats = {"mean": jnp.zeros((c,), jnp.float32), "var": jnp.ones((c,), jnp.float32)}
    return params, stats


def batch_moments(y_xC, mask=None, axis_name=None):
    """Per-channel ``(mean, biased variance, count)`` of ``y`` over all its leading axes
    (and the mapped ``axis_name``), counting only the entries ``mask`` keeps."""
    axes = tuple(range(y_xC.ndim - 1))
    if mask is None:
        m = jnp.ones(y_xC.shape[:-1], y_xC.dtype)
    else:
        m = jnp.broadcast_to(mask.reshape(mask.shape + (1,) * (y_xC.ndim - 1 - mask.ndim)),
                             y_xC.shape[:-1]).astype(y_xC.dtype)
    m = m[..., None]
    cnt = jnp.sum(m, axis=axes) * jnp.ones(y_xC.shape[-1:], y_xC.dtype)
    s1 = jnp.sum(y_xC * m, axis=axes)
    if axis_name is not None:
        cnt, s1 = jax.lax.psum(cnt, axis_name), jax.lax.psum(s1, axis_name)
    mean = s1 / jnp.maximum(cnt, 1.0)
    s2 = jnp.sum(jnp.square(y_xC - mean) * m, axis=axes)
    if axis_name is not None:
        s2 = jax.lax.psum(s2, axis_name)
    return mean, s2 / jnp.maximum(cnt, 1.0), cnt


def apply(params, stats, y_xC, train, mask=None, momentum=MOMENTUM, eps=EPS, axis_name=None):
    """Batch norm of scalar features ``y [..., C]`` -> ``(out [..., C], new_stats)``.

    ``train=True``: batch statistics (over every leading axis; see the module docstring), and
    the running averages updated; ``train=False``: the running averages, returned unchanged.
    """
    if train:
        mean, var, cnt = batch_moments(y_xC, mask, axis_name)
        unbiased = var * cnt / jnp.maximum(cnt - 1.0, 1.0)
        new_stats = {"mean": (1.0 - momentum) * stats["mean"] + momentum * jax.lax.stop_gradient(mean),
                     "var": (1.0 - momentum) * stats["var"] + momentum * jax.lax.stop_gradient(unbiased)}
    else:
        mean, var, new_stats = stats["mean"], stats["var"], stats
    out = (y_xC - mean) * jax.lax.rsqrt(var + eps) * params["gamma"] + params["beta"]
    return out, new_stats


def vn_apply(params, stats, x_xCx3, train, mask=None, momentum=MOMENTUM, eps=EPS, norm_eps=1e-9, vec_axis=-1,
             axis_name=None):
    """VN batch norm of ``x [..., C, 3]`` (``[..., 3, C]`` with ``vec_axis=-2``) -> ``(out, new_stats)``.

    The vector norms ``n = |x_c| + norm_eps`` (the release's 1e-9 by default; the gradient of
    ``|x|`` at a zero vector is taken as 0) go through :func:`apply`, and every vector is
    rescaled to its normalised norm: ``x * apply(n) / n``. ``mask`` covers leading axes of
    ``x`` (e.g. ``[B]`` or ``[B, N]``).
    """
    if vec_axis not in (-1, -2):
        raise ValueError(f"vec_axis must be -1 ([..., C, 3]) or -2 ([..., 3, C]), got {vec_axis}")
    sq = jnp.sum(x_xCx3 * x_xCx3, axis=vec_axis)                                     # [..., C]
    pos = sq > 0
    n = jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0) + norm_eps             # |x_c| + eps, gradient 0 at 0
    n_new, new_stats = apply(params, stats, n, train, mask, momentum, eps, axis_name)
    return x_xCx3 * jnp.expand_dims(n_new / n, vec_axis), new_stats
