"""Per-part encoders: VN-DGCNN (equivariant), a frame-averaged point network (equivariant)
and a plain DGCNN baseline.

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

from .. import geometry, graph, vn
from ..ops import matmul_last

__all__ = ["vn_encoder_init", "vn_encoder_apply", "vn_edge_backbone", "dgcnn_encoder_init", "dgcnn_encoder_apply",
           "fa_encoder_init", "fa_encoder_apply", "fa_encoder_branches", "fa_combine", "contact_head_init",
           "contact_head_apply", "encoder_init", "encoder_apply", "encode_part"]


# ----------------------------------------------------------------------------- VN-DGCNN
def _edge_block_init(key, c_in, c_out):
    # a block whose input is the edge feature [x_j - x_i, x_i] (2 * c_in channels)
    return vn.block_init(key, 2 * c_in, c_out)


# The encoder runs in the channels-last layout (x_Nx3xC, vec_axis=-2), which XLA's
# CPU backend executes several times faster than x_NxCx3; F is returned as f x 3.
_L = -2


def _edge_block_apply(params, x_Nx3xC, idx_Nxk, norm_mode, eps=1e-5):
    """VN block on the edge features of ``x``, with both linear maps applied before the gather."""
    y = graph.edge_linear(params["lin"]["w"], x_Nx3xC, idx_Nxk, vec_axis=_L)
    d = graph.edge_linear(params["dir"]["w"], x_Nx3xC, idx_Nxk, vec_axis=_L)
    y = vn.norm_apply(params["norm"], y, norm_mode, vec_axis=_L, eps=eps)
    return vn.directional_leaky_relu(y, d, vec_axis=_L)


def vn_encoder_init(key, cfg):
    c = cfg.edge_channels
    ks = jax.random.split(key, 10)
    return {
        "conv1": _edge_block_init(ks[0], 1, c),
        "conv2": vn.block_init(ks[1], c, c),
        "conv3": _edge_block_init(ks[2], c, c),
        "conv4": vn.block_init(ks[3], c, c),
        "conv5": _edge_block_init(ks[4], c, c),
        "conv6": vn.block_init(ks[5], 3 * c, cfg.feat_dim, share=True),
        "std": vn.std_feature_init(ks[6], cfg.f),
    }


def vn_edge_backbone(params, pts_Nx3, cfg, norm=None):
    """The three dynamic-graph edge-convolution stages of :func:`vn_encoder_apply`.

    Returns the per-point features ``x_Nx3x3c`` (the three stages concatenated) and the
    neighbour indices ``[idx_Nxk] * 3`` of the three graphs (on the points, then on the
    flattened features of stages 1 and 2). ``norm(layer_name)`` (optional) gives each layer's
    norm mode instead of ``cfg.norm`` (a callable one: :mod:`jax_assembly.model.norm_state`).
    """
    k, eps = cfg.k, cfg.norm_eps
    mode = norm or (lambda name: cfg.norm)
    x0 = pts_Nx3[:, :, None]                                             # N x 3 x 1
    idx1 = graph.knn(pts_Nx3, k)
    e = _edge_block_apply(params["conv1"], x0, idx1, mode("conv1"), eps)          # N x k x 3 x c
    x1 = jnp.mean(vn.block_apply(params["conv2"], e, mode("conv2"), vec_axis=_L, eps=eps), axis=1)  # N x 3 x c
    idx2 = graph.knn_vectors(x1, k)
    e = _edge_block_apply(params["conv3"], x1, idx2, mode("conv3"), eps)
    x2 = jnp.mean(vn.block_apply(params["conv4"], e, mode("conv4"), vec_axis=_L, eps=eps), axis=1)
    idx3 = graph.knn_vectors(x2, k)
    x3 = jnp.mean(_edge_block_apply(params["conv5"], x2, idx3, mode("conv5"), eps), axis=1)
    return jnp.concatenate([x1, x2, x3], axis=-1), [idx1, idx2, idx3]


def vn_encoder_apply(params, pts_Nx3, cfg, norm=None):
    """VN-DGCNN on one centred part -> ``(F_fx3, inv_fx3)``.

    Three dynamic kNN graphs (on the points, then on the flattened features),
    edge convolutions averaged over neighbours (:func:`vn_edge_backbone`), a
    shared-nonlinearity layer to ``feat_dim`` channels concatenated with its mean over
    points and mean-pooled (so ``F`` has ``2 * feat_dim`` channels whose halves
    coincide, as in the reference network), and a std-feature head for the invariant factor.
    ``norm``: as in :func:`vn_edge_backbone` (the std-feature head keeps ``cfg.head_norm``).
    """
    x, _ = vn_edge_backbone(params, pts_Nx3, cfg, norm)                  # N x 3 x 3c
    if norm is None:   # the stateless norms: conv6 and its mean over points as one factored expression
        m = vn.block_mean_apply(params["conv6"], x, cfg.norm, vec_axis=_L, eps=cfg.norm_eps).T  # feat x 3
    else:              # model.norm="batch": the batch norm's statistics need conv6 at every point
        x = vn.block_apply(params["conv6"], x, norm("conv6"), vec_axis=_L, eps=cfg.norm_eps)  # N x 3 x feat
        m = vn.mean_pool(x, axis=0).T                                    # feat x 3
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
    return matmul_last(x, w_IxO.T)  # x @ w, with the row-major VJP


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


# ----------------------------------------------------------------------------- frame averaging
# A plain point network runs on the part's coordinates in its principal-axes frame, once for
# each of the frame's four right-handed sign choices (geometry.SIGN_FLIPS). The frame rotates
# with the part, and a rotation of the input only permutes the four branches, so the score-
# weighted combination of the branches is exactly equivariant (frame averaging, Puny et al.,
# ICLR 2022) while the network inside sees ordinary coordinates and learns like any point
# network. With ``frame="none"`` the same network runs once on the raw coordinates: the
# non-equivariant counterpart at equal size.

def _layer_norm(x, p, eps=1e-5):
    mean = jnp.mean(x, axis=-1, keepdims=True)
    var = jnp.var(x, axis=-1, keepdims=True)
    return (x - mean) * jax.lax.rsqrt(var + eps) * p["gamma"] + p["beta"]


def _layer_norm_init(c):
    return {"gamma": jnp.ones((c,), jnp.float32), "beta": jnp.zeros((c,), jnp.float32)}


def _fa_edge_init(key, c_in, c_out):
    k1, k2 = jax.random.split(key)
    return {"nbr": _dense_init(k1, c_in, c_out, bias=False), "ctr": _dense_init(k2, c_in, c_out),
            "ln": _layer_norm_init(c_out)}


def _fa_edge_apply(p, h_NxDxC, idx_Nxk):
    """EdgeConv ``max_j leaky(A (h_j - h_i) + B h_i + b)`` of every branch ``d`` on the shared graph,
    with both maps applied before the gather; the leaky ReLU is monotone, so it is applied after
    the max over neighbours (:func:`jax_assembly.graph.neighbor_max`, whose gradient is one small
    scatter). The branches sit inside each point's row, so the gather moves contiguous rows of
    ``D * C`` values (a gather vmapped over the branches moved ``D`` strided pieces per neighbour,
    measured several times slower on CPU)."""
    n, D = h_NxDxC.shape[:2]
    y = _dense(h_NxDxC, p["nbr"]["w"])                                   # N x D x C'
    z = _dense(h_NxDxC, p["ctr"]["w"]) + p["ctr"]["b"]
    m = graph.neighbor_max(y.reshape(n, -1), idx_Nxk).reshape(y.shape)
    return _layer_norm(jax.nn.leaky_relu(m + (z - y), 0.2), p["ln"])


def _frames(cfg, pts_Nx3):
    """``(frames [D, 3, 3], scale)``: the branch frames (columns = axes) and the part's RMS radius."""
    if cfg.frame == "pca":
        E, lam = geometry.pca_frame(pts_Nx3)
        frames = E[None] * jnp.asarray(geometry.SIGN_FLIPS, E.dtype)[:, None, :]
        return frames, jnp.sqrt(jnp.sum(lam) + 1e-12)
    if cfg.frame == "none":
        scale = jnp.sqrt(jnp.mean(jnp.sum(jax.lax.stop_gradient(pts_Nx3) ** 2, -1)) + 1e-12)
        return jnp.eye(3, dtype=pts_Nx3.dtype)[None], scale
    raise ValueError(f"unknown model.frame {cfg.frame!r}; expected 'pca' or 'none'")


def fa_encoder_init(key, cfg):
    c, w, f = cfg.fa_channels, cfg.fa_width, cfg.f
    ks = jax.random.split(key, 7)
    g = 2 * w + 1  # max- and mean-pooled features, log scale
    params = {
        "edge1": _fa_edge_init(ks[0], 3, c),
        "edge2": _fa_edge_init(ks[1], c, c),
        "point": _scalar_block_init(ks[2], 3 + 2 * c, w),
        "to_F": _dense_init(ks[3], g, f * 3),
        "to_inv": _dense_init(ks[4], g, f * 3),
        "score": _dense_init(ks[5], g, 1),
    }
    if cfg.contact_head:
        params["contact"] = contact_head_init(jax.random.fold_in(ks[6], 1), w, cfg.contact_mlp)
    return params


def _fa_branches(params, X_NxDx3, idx_Nxk, log_scale):
    """The point network on every branch's frame coordinates -> ``(pooled [D, 2 w + 1], contact
    logits [D, N] or None)``; the branches are independent (the same network on each)."""
    h1 = _fa_edge_apply(params["edge1"], X_NxDx3, idx_Nxk)
    h2 = _fa_edge_apply(params["edge2"], h1, idx_Nxk)
    p = params["point"]
    h = jax.nn.leaky_relu(_layer_norm(_dense(jnp.concatenate([X_NxDx3, h1, h2], -1), p["w"]), p), 0.2)  # N x D x w
    D = h.shape[1]
    pooled = jnp.concatenate([jnp.max(h, axis=0), jnp.mean(h, axis=0), jnp.broadcast_to(log_scale, (D, 1))], -1)
    if "contact" not in params:
        return pooled, None
    return pooled, jax.vmap(contact_head_apply, in_axes=(None, 1, 0))(params["contact"], h, pooled)


def fa_encoder_branches(params, pts_Nx3, cfg):
    """The branches of the frame-averaged network, not yet combined:
    ``(F_Dxfx3, inv_Dxfx3, score_D, contact_N)``.

    Branch ``d`` (frame ``E_d``, columns = axes) sees ``pts @ E_d / scale`` and gives a pooled
    feature ``g_d``, read out as ``F_d = W_F(g_d) @ E_d.T`` (``f x 3``), ``inv_d = W_I(g_d)``
    and a score ``s_d``. A rotation of the input rotates every ``F_d`` and permutes the
    branches; ``inv_d`` and ``s_d`` are invariant. The kNN graph (on the points themselves)
    is the same for every branch. ``contact_N`` is the branch mean of the contact head's
    logits (invariant; ``None`` without ``model.contact_head``).
    """
    frames, scale = _frames(cfg, pts_Nx3)
    idx = graph.knn(jax.lax.stop_gradient(pts_Nx3), cfg.k)
    X = jnp.einsum("ni,dij->ndj", pts_Nx3, frames) / scale                  # N x D x 3
    g, contact = _fa_branches(params, X, idx, jnp.log(scale))
    f = cfg.f
    F_d = (g @ params["to_F"]["w"] + params["to_F"]["b"]).reshape(-1, f, 3)
    F_d = jnp.einsum("dfk,dik->dfi", F_d, frames) * scale                   # rotate back: W(g) @ E_d.T
    inv_d = (g @ params["to_inv"]["w"] + params["to_inv"]["b"]).reshape(-1, f, 3)
    score_d = g @ params["score"]["w"][:, 0] + params["score"]["b"][0]
    return F_d, inv_d, score_d, (None if contact is None else jnp.mean(contact, axis=0))


def fa_combine(F_Dxfx3, inv_Dxfx3, score_D):
    """The softmax(score)-weighted sums over the branches -> ``(F_fx3, inv_fx3)``."""
    pi = jax.nn.softmax(score_D)
    return jnp.einsum("d,dfi->fi", pi, F_Dxfx3), jnp.einsum("d,dfi->fi", pi, inv_Dxfx3)


def fa_encoder_apply(params, pts_Nx3, cfg):
    """Frame-averaged point network on one centred part -> ``(F_fx3, inv_fx3)``: the
    softmax(score)-weighted sums over the branches of :func:`fa_encoder_branches`, so
    ``F(pts @ Q.T) == F(pts) @ Q.T`` and ``inv`` is invariant.

    A part that a sign flip of its principal axes maps onto itself (a box, a cylinder) gives
    four equal ``g_d``, and ``sum_d F_d`` cancels (the flips sum to zero): an equivariant
    output cannot single out one of the poses such a part cannot tell apart.
    """
    return fa_combine(*fa_encoder_branches(params, pts_Nx3, cfg)[:3])


# ----------------------------------------------------------------------------- contact head
# Per-point logits of "touches another part" (``model.contact_head``), read off the frame-averaged
# encoder's point features in every branch (its parameters live in the encoder's, under "contact");
# the branch mean is invariant.

def contact_head_init(key, width, mlp=0):
    """A linear map of a point's ``width`` features, or with ``mlp > 0`` an MLP of that width on the
    point's features next to the part's pooled ones (``2 width + 1``)."""
    if not mlp:
        return _dense_init(key, width, 1)
    k_hidden, k_out = jax.random.split(key)
    return dict(_dense_init(k_out, mlp, 1), ln=_layer_norm_init(mlp),
                hidden=_dense_init(k_hidden, width + 2 * width + 1, mlp))


def contact_head_apply(params, h_NxW, pooled_G):
    """The contact logits ``[N]`` of one branch's point features ``h`` (and its pooled feature)."""
    if "hidden" not in params:
        return _dense(h_NxW, params["w"])[:, 0] + params["b"][0]
    w = h_NxW.shape[-1]
    z = _dense(h_NxW, params["hidden"]["w"][:w]) + pooled_G @ params["hidden"]["w"][w:] + params["hidden"]["b"]
    z = jax.nn.leaky_relu(_layer_norm(z, params["ln"]), 0.2)
    return z @ params["w"][:, 0] + params["b"][0]


_ENCODERS = {"vn": (vn_encoder_init, vn_encoder_apply), "dgcnn": (dgcnn_encoder_init, dgcnn_encoder_apply),
             "fa": (fa_encoder_init, fa_encoder_apply)}


def _lookup(cfg):
    if cfg.encoder not in _ENCODERS:
        raise ValueError(f"unknown encoder {cfg.encoder!r}; expected one of {sorted(_ENCODERS)}")
    return _ENCODERS[cfg.encoder]


def encoder_init(key, cfg):
    return _lookup(cfg)[0](key, cfg)


def encoder_apply(params, pts_Nx3, cfg):
    """One centred part -> ``(F_fx3, inv_fx3)`` with the configured encoder."""
    return _lookup(cfg)[1](params, pts_Nx3, cfg)


def encode_part(params, pts_Nx3, cfg):
    """The encoder stage on one centred part: ``(F_fx3, inv_fx3, contact_N)``, where ``contact_N``
    is the contact head's logits (``model.contact_head``, frame-averaged encoder) or ``None``."""
    if cfg.encoder == "fa":
        F_d, inv_d, score_d, contact = fa_encoder_branches(params, pts_Nx3, cfg)
        return (*fa_combine(F_d, inv_d, score_d), contact)
    return (*encoder_apply(params, pts_Nx3, cfg), None)
