"""Per-part encoders: VN-DGCNN (equivariant) and a plain DGCNN baseline.

Both map one centred part ``pts_Nx3`` to

* ``F_fx3``: the equivariant feature (``F(pts @ Q.T) == F(pts) @ Q.T`` for the VN encoder),
* ``inv_fx3``: the invariant factor of ``G``. The paper's ``G = Linear(3 -> f)(inv)``
  is ``inv @ W.T + 1 b.T`` (``f x f`` of rank <= 4); it is never materialised,
  see :mod:`jax_assembly.model.correlation`.

Batch over parts with ``jax.vmap``.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from .. import graph, vn

__all__ = ["vn_encoder_init", "vn_encoder_apply", "vn_edge_backbone", "dgcnn_encoder_init", "dgcnn_encoder_apply",
           "encoder_init", "encoder_apply"]


# ----------------------------------------------------------------------------- VN-DGCNN
def _edge_block_init(key, c_in, c_out):
    # a block whose input is the edge feature [x_j - x_i, x_i] (2 * c_in channels)
    return vn.block_init(key, 2 * c_in, c_out)


# The encoder runs in the channels-last layout (x_Nx3xC, vec_axis=-2), which XLA's
# CPU backend executes several times faster than x_NxCx3; F is returned as f x 3.
_L = -2


def _edge_block_apply(params, x_Nx3xC, idx_Nxk, norm_mode):
    """VN block on the edge features of ``x``, with both linear maps applied before the gather."""
    y = graph.edge_linear(params["lin"]["w"], x_Nx3xC, idx_Nxk, vec_axis=_L)
    y = vn.norm_apply(params["norm"], y, norm_mode, vec_axis=_L)
    d = graph.edge_linear(params["dir"]["w"], x_Nx3xC, idx_Nxk, vec_axis=_L)
    return vn.directional_leaky_relu(y, d, vec_axis=_L)


def vn_encoder_init(key, cfg):
    c = cfg.edge_channels
    ks = jax.random.split(key, 8)
    return {
        "conv1": _edge_block_init(ks[0], 1, c),
        "conv2": vn.block_init(ks[1], c, c),
        "conv3": _edge_block_init(ks[2], c, c),
        "conv4": vn.block_init(ks[3], c, c),
        "conv5": _edge_block_init(ks[4], c, c),
        "conv6": vn.block_init(ks[5], 3 * c, cfg.feat_dim, share=True),
        "std": vn.std_feature_init(ks[6], cfg.f),
    }


def vn_edge_backbone(params, pts_Nx3, cfg):
    """The three dynamic-graph edge-convolution stages of :func:`vn_encoder_apply`.

    Returns the per-point features ``x_Nx3x3c`` (the three stages concatenated) and the
    neighbour indices ``[idx_Nxk] * 3`` of the three graphs (on the points, then on the
    flattened features of stages 1 and 2).
    """
    k, mode = cfg.k, cfg.norm
    x0 = pts_Nx3[:, :, None]                                             # N x 3 x 1
    idx1 = graph.knn(pts_Nx3, k)
    e = _edge_block_apply(params["conv1"], x0, idx1, mode)               # N x k x 3 x c
    x1 = jnp.mean(vn.block_apply(params["conv2"], e, mode, vec_axis=_L), axis=1)  # N x 3 x c
    idx2 = graph.knn_vectors(x1, k)
    e = _edge_block_apply(params["conv3"], x1, idx2, mode)
    x2 = jnp.mean(vn.block_apply(params["conv4"], e, mode, vec_axis=_L), axis=1)
    idx3 = graph.knn_vectors(x2, k)
    x3 = jnp.mean(_edge_block_apply(params["conv5"], x2, idx3, mode), axis=1)
    return jnp.concatenate([x1, x2, x3], axis=-1), [idx1, idx2, idx3]


def vn_encoder_apply(params, pts_Nx3, cfg):
    """VN-DGCNN on one centred part -> ``(F_fx3, inv_fx3)``.

    Three dynamic kNN graphs (on the points, then on the flattened features),
    edge convolutions averaged over neighbours (:func:`vn_edge_backbone`), a
    shared-nonlinearity layer to ``feat_dim`` channels concatenated with its mean over
    points and mean-pooled (so ``F`` has ``2 * feat_dim`` channels whose halves
    coincide, as in the reference network), and a std-feature head for the invariant factor.
    """
    mode = cfg.norm
    x, _ = vn_edge_backbone(params, pts_Nx3, cfg)                        # N x 3 x 3c
    x = vn.block_apply(params["conv6"], x, mode, vec_axis=_L)            # N x 3 x feat
    m = jnp.mean(x, axis=0).T                                            # feat x 3
    F = jnp.concatenate([m, m], axis=0)                                  # mean-pool of [x, mean(x)]
    inv, _ = vn.std_feature_apply(params["std"], F, cfg.head_norm)
    return F, inv


# ----------------------------------------------------------------------------- DGCNN baseline
def _dense_init(key, c_in, c_out, bias=True):
    bound = 1.0 / math.sqrt(c_in)
    kw, kb = jax.random.split(key)
    p = {"w": jax.random.uniform(kw, (c_in, c_out), jnp.float32, -bound, bound)}
    if bias:
        p["b"] = jax.random.uniform(kb, (c_out,), jnp.float32, -bound, bound)
    return p


def _scalar_block_init(key, c_in, c_out):
    p = _dense_init(key, c_in, c_out, bias=False)
    p["gamma"] = jnp.ones((c_out,), jnp.float32)
    p["beta"] = jnp.zeros((c_out,), jnp.float32)
    return p


def _scalar_norm_act(p, y):
    axes = tuple(range(y.ndim - 1))  # instance norm over points (and neighbours)
    mean = jnp.mean(y, axis=axes)
    var = jnp.var(y, axis=axes)
    y = (y - mean) * jax.lax.rsqrt(var + 1e-5) * p["gamma"] + p["beta"]
    return jax.nn.leaky_relu(y, 0.2)


def _dense(x, w_IxO):
    return vn.matmul_last(x, w_IxO.T)  # x @ w, with the row-major VJP


def _scalar_edge_block(p, x_NxC, idx_Nxk):
    c = x_NxC.shape[-1]
    a, b = p["w"][:c], p["w"][c:]
    y = jnp.take(_dense(x_NxC, a), idx_Nxk, axis=0) + _dense(x_NxC, b - a)[:, None]
    return _scalar_norm_act(p, y)


def _scalar_block(p, x):
    return _scalar_norm_act(p, _dense(x, p["w"]))


def dgcnn_encoder_init(key, cfg):
    c = cfg.dgcnn_channels
    ks = jax.random.split(key, 8)
    return {
        "conv1": _scalar_block_init(ks[0], 6, c),
        "conv2": _scalar_block_init(ks[1], c, c),
        "conv3": _scalar_block_init(ks[2], 2 * c, c),
        "conv4": _scalar_block_init(ks[3], c, c),
        "conv5": _scalar_block_init(ks[4], 2 * c, c),
        "conv6": _scalar_block_init(ks[5], 3 * c, cfg.f),
        "to_F": _dense_init(ks[6], cfg.f, cfg.f * 3),
        "to_inv": _dense_init(ks[7], cfg.f, cfg.f * 3),
    }


def dgcnn_encoder_apply(params, pts_Nx3, cfg):
    """Plain DGCNN on coordinates (same graphs and widths as VN-DGCNN, scalar features,
    max over neighbours); ``F`` and ``inv`` are linear read-outs of the pooled feature.
    Not equivariant: the baseline for what equivariance buys."""
    k = cfg.k
    idx = graph.knn(pts_Nx3, k)
    x1 = jnp.max(_scalar_block(params["conv2"], _scalar_edge_block(params["conv1"], pts_Nx3, idx)), axis=1)
    idx = graph.knn(x1, k)
    x2 = jnp.max(_scalar_block(params["conv4"], _scalar_edge_block(params["conv3"], x1, idx)), axis=1)
    idx = graph.knn(x2, k)
    x3 = jnp.max(_scalar_edge_block(params["conv5"], x2, idx), axis=1)
    x = _scalar_block(params["conv6"], jnp.concatenate([x1, x2, x3], axis=-1))
    g = jnp.max(x, axis=0)
    F = (g @ params["to_F"]["w"] + params["to_F"]["b"]).reshape(cfg.f, 3)
    inv = (g @ params["to_inv"]["w"] + params["to_inv"]["b"]).reshape(cfg.f, 3)
    return F, inv


_ENCODERS = {"vn": (vn_encoder_init, vn_encoder_apply), "dgcnn": (dgcnn_encoder_init, dgcnn_encoder_apply)}


def _lookup(cfg):
    if cfg.encoder not in _ENCODERS:
        raise ValueError(f"unknown encoder {cfg.encoder!r}; expected one of {sorted(_ENCODERS)}")
    return _ENCODERS[cfg.encoder]


def encoder_init(key, cfg):
    return _lookup(cfg)[0](key, cfg)


def encoder_apply(params, pts_Nx3, cfg):
    """One centred part -> ``(F_fx3, inv_fx3)`` with the configured encoder."""
    return _lookup(cfg)[1](params, pts_Nx3, cfg)
