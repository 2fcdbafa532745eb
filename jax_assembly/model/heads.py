"""Pose heads, canonical-reconstruction decoder and discriminator.

Plain MLPs are Flax linen modules (their params are ordinary pytrees); the
equivariant rotation head is built from the pure VN layers.
"""
from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from .. import geometry, vn

__all__ = ["MLP", "MLPPoseHead", "vn_head_init", "vn_head_apply", "VN_HEAD_TRANS", "POSE_HEADS", "pose_head_init",
           "pose_head_apply", "Decoder", "Discriminator"]


class MLP(nn.Module):
    """Dense -> LayerNorm -> LeakyReLU(0.2) per hidden width, then a linear output."""

    widths: Sequence[int]
    out: int
    norm: bool = True

    @nn.compact
    def __call__(self, x):
        for w in self.widths:
            x = nn.Dense(w)(x)
            if self.norm:
                x = nn.LayerNorm()(x)
            x = nn.leaky_relu(x, 0.2)
        return nn.Dense(self.out)(x)


class MLPPoseHead(nn.Module):
    """The paper's regressor on flattened ``H_i`` (``f * 3``): a shared trunk, then
    a 6D rotation head (Gram-Schmidt) and a translation head. Not equivariant."""

    trunk: Sequence[int]
    hidden: int

    @nn.compact
    def __call__(self, H_xfx3):
        x = H_xfx3.reshape(H_xfx3.shape[:-2] + (-1,))
        for w in self.trunk:
            x = nn.leaky_relu(nn.LayerNorm()(nn.Dense(w)(x)), 0.2)
        r6 = MLP((self.hidden,), 6, name="rot")(x)
        t = MLP((self.hidden,), 3, name="trans")(x)
        return geometry.rotation_6d_to_matrix(r6), t


def vn_head_init(key, f, channels, hidden, n_vectors=2, trans="invariant", context=0):
    """Exactly equivariant head: VN blocks ``f -> channels...``, ``n_vectors`` output
    vectors for the rotation (2: Gram-Schmidt, 3: nearest rotation by SVD), and for the
    translation a learned frame giving invariant features for an MLP
    (``trans="invariant"``), one more output vector (``trans="vector"``), or an MLP on the
    features turned into the predicted assembled frame (``trans="canonical"``). With
    ``trans="vector"`` and ``context = K > 0`` the translation is ``K`` output vectors
    weighted by an MLP on invariants of the part and of the other parts (``f * 3 * 2``
    inputs, see :func:`vn_head_apply`)."""
    if trans not in VN_HEAD_TRANS:
        raise ValueError(f"unknown translation mode {trans!r}; expected one of {VN_HEAD_TRANS}")
    keys = jax.random.split(key, len(channels) + 3)
    blocks, c_in = [], f
    for i, c in enumerate(channels):
        blocks.append(vn.block_init(keys[i], c_in, c))
        c_in = c
    p = {"blocks": blocks, "rot": vn.linear_init(keys[-3], c_in, n_vectors)}
    if context and trans != "vector":
        raise ValueError(f"an inter-part translation context needs head_trans='vector', got {trans!r}")
    if trans == "vector" and context:
        p["trans_vec"] = vn.linear_init(keys[-2], c_in, context)
        mlp = MLP((hidden,), context).init(keys[-1], jnp.zeros((2 * f * 3,)))["params"]
        last = max(k for k in mlp if k.startswith("Dense"))
        # zero output layer: the weights start at 1 / K, the plain vector head's translation
        mlp[last] = jax.tree_util.tree_map(jnp.zeros_like, mlp[last])
        p["trans_weights"] = mlp
    elif trans == "vector":
        p["trans_vec"] = vn.linear_init(keys[-2], c_in, 1)
    elif trans == "canonical":
        p["trans_canonical"] = MLP((hidden,), 3).init(keys[-1], jnp.zeros((c_in * 3,)))["params"]
    else:
        p["frame"] = vn.linear_init(keys[-2], c_in, 3)
        p["trans"] = MLP((hidden,), 3).init(keys[-1], jnp.zeros((c_in * 3,)))["params"]
    return p


VN_HEAD_TRANS = ("invariant", "vector", "canonical")


def vn_head_apply(params, H_fx3, hidden, norm_mode="layer_rms", ctx_c=None):
    """One part: ``R`` with ``R(H @ Q.T) == R(H) @ Q.T`` and ``t`` invariant.

    The predicted vectors rotate with the part (``v -> Q v``). Two vectors give a frame
    ``B`` by Gram-Schmidt, three the nearest rotation to ``B = [v1 v2 v3]`` (SVD); either
    way ``B -> Q B`` and the head returns ``R = B.T``. The SVD form can represent every
    rotation even when all three vectors lie in a mirror plane of the part (an O(3)-
    equivariant network cannot produce the plane's normal).

    Translation (of the centred part): with a ``trans_vec`` map the head predicts, as an
    equivariant vector ``u``, where the assembled object's origin lies relative to the part,
    and returns ``t = -R u`` (the part is placed so that that point lands on the origin);
    with ``trans_canonical`` an MLP reads the features in the predicted assembled frame
    (``R v`` for every vector ``v`` of ``h``, invariant because ``R(Q X) = R(X) Q.T``) and
    predicts ``t`` there, so its size and direction are free parameters of a plain MLP
    rather than a combination of normalised VN vectors; otherwise an MLP on invariant
    features of a learned frame predicts ``t`` directly.

    With a ``trans_weights`` MLP (``model.trans_context = K``), ``u = sum_k w_k u_k`` over
    ``K`` equivariant vectors, with invariant weights ``w = 1/K + MLP(ctx_c)`` read from
    ``ctx_c``: the part's own invariants and the mean of the other parts' (built by
    :func:`jax_assembly.model.forward`). A part alone cannot know how large the rest of the
    object is, which sets how far its centroid lies from the object's; the weights can.
    """
    h = H_fx3
    for p in params["blocks"]:
        h = vn.block_apply(p, h, norm_mode)
    v = vn.linear_apply(params["rot"], h)                        # n_vectors x 3
    if v.shape[0] == 2:
        R = jnp.swapaxes(geometry.gram_schmidt(v[0], v[1]), -1, -2)
    else:
        R = geometry.nearest_rotation(v)                         # = nearest_rotation(B).T
    if "trans_weights" in params:
        if ctx_c is None:
            raise ValueError("this head has an inter-part translation context: pass ctx_c")
        u = vn.linear_apply(params["trans_vec"], h)                      # K x 3
        K = u.shape[0]
        w = 1.0 / K + MLP((hidden,), K).apply({"params": params["trans_weights"]}, ctx_c)
        return R, -R @ (w @ u)
    if "trans_vec" in params:
        t = -R @ vn.linear_apply(params["trans_vec"], h)[0]
        return R, t
    if "trans_canonical" in params:
        x = (h @ jax.lax.stop_gradient(R).T).reshape(-1)  # the translation loss does not steer R
        t = MLP((hidden,), 3).apply({"params": params["trans_canonical"]}, x)
        return R, t
    frame = vn.linear_apply(params["frame"], h)                  # 3 x 3
    inv = jnp.einsum("cd,kd->ck", h, frame).reshape(-1)          # invariant
    t = MLP((hidden,), 3).apply({"params": params["trans"]}, inv)
    return R, t


def _leading_vmap(fn, n_lead, n_args=1):
    for _ in range(n_lead):
        fn = jax.vmap(fn, in_axes=(None,) + (0,) * n_args)
    return fn


def _mlp_init(key, cfg):
    return MLPPoseHead(tuple(cfg.regressor_widths), cfg.head_hidden).init(key, jnp.zeros((cfg.f, 3)))["params"]


def _mlp_apply(params, H_xfx3, cfg, ctx_xc=None):
    return MLPPoseHead(tuple(cfg.regressor_widths), cfg.head_hidden).apply({"params": params}, H_xfx3)


def _vn_init(n_vectors):
    def init(key, cfg):
        return vn_head_init(key, cfg.f, tuple(cfg.vn_head_channels), cfg.head_hidden, n_vectors, cfg.head_trans,
                            cfg.trans_context)
    return init


def _vn_apply(params, H_xfx3, cfg, ctx_xc=None):
    if ctx_xc is None:
        one = lambda p, h: vn_head_apply(p, h, cfg.head_hidden, cfg.head_norm)
        return _leading_vmap(one, H_xfx3.ndim - 2)(params, H_xfx3)
    one = lambda p, h, c: vn_head_apply(p, h, cfg.head_hidden, cfg.head_norm, c)
    return _leading_vmap(one, H_xfx3.ndim - 2, 2)(params, H_xfx3, ctx_xc)


POSE_HEADS = {
    "mlp": (_mlp_init, _mlp_apply),          # the paper's regressor (6D rotation), not equivariant
    "vn": (_vn_init(2), _vn_apply),          # equivariant, Gram-Schmidt of two vectors
    "vn_svd": (_vn_init(3), _vn_apply),      # equivariant, nearest rotation to three vectors
}
"""Rotation heads by ``model.rot_head``: ``(init(key, cfg), apply(params, H_...xfx3, cfg, ctx=None) -> (R, t))``;
``apply`` maps over any leading axes of ``H`` (and of the translation context ``ctx``)."""


def _head(cfg):
    if cfg.rot_head not in POSE_HEADS:
        raise ValueError(f"unknown rot_head {cfg.rot_head!r}; expected one of {sorted(POSE_HEADS)}")
    if cfg.head_trans not in VN_HEAD_TRANS:
        raise ValueError(f"unknown head_trans {cfg.head_trans!r}; expected one of {VN_HEAD_TRANS}")
    return POSE_HEADS[cfg.rot_head]


def pose_head_init(key, cfg):
    """Parameters of the configured pose head."""
    return _head(cfg)[0](key, cfg)


def pose_head_apply(params, H_xfx3, cfg, ctx_xc=None):
    """``(R [..., 3, 3], t [..., 3])`` of the centred parts from their features ``H [..., f, 3]``
    (and, with ``model.trans_context``, the invariant context ``ctx [..., 2 f 3]``)."""
    return _head(cfg)[1](params, H_xfx3, cfg, ctx_xc)


class Decoder(nn.Module):
    """Canonical reconstruction: invariant factor of ``G_i`` -> ``n`` points of the
    part in its assembled pose. (``G_i`` is an affine function of ``inv_i``, so
    decoding ``inv_i`` is decoding ``G_i`` without building it.)"""

    widths: Sequence[int]
    n: int

    @nn.compact
    def __call__(self, inv_xfx3):
        x = inv_xfx3.reshape(inv_xfx3.shape[:-2] + (-1,))
        y = MLP(self.widths, self.n * 3)(x)
        return y.reshape(y.shape[:-1] + (self.n, 3))


class Discriminator(nn.Module):
    """PointNet-style classifier of a (masked) point cloud -> one unbounded score."""

    widths: Sequence[int]

    @nn.compact
    def __call__(self, pts_xMx3, mask_xM):
        x = pts_xMx3
        for w in self.widths:
            x = nn.leaky_relu(nn.Dense(w)(x), 0.2)
        x = jnp.where(mask_xM[..., None], x, -jnp.inf)
        g = jnp.max(x, axis=-2)
        g = jnp.where(jnp.isfinite(g), g, 0.0)
        g = nn.leaky_relu(nn.Dense(self.widths[-1] // 2)(g), 0.2)
        return nn.Dense(1)(g)[..., 0]


PAIR_KEYS = 64
"""The contact points of a part (its highest contact logits) that the pair logits match against."""
PAIR_TEMPERATURE = 0.1
"""Soft maximum's temperature over the cosine similarities of the pair logits."""


def pair_init():
    """The scale of the match scores in the softmax over partners (``model.pair_match``)."""
    return {"w": jnp.full((1,), 10.0, jnp.float32)}


def pair_match_logits(params, contact_BxPxN, desc_BxPxNxD, mask_BxP):
    """Which part every point meets (``model.pair_match``): ``(log_p [B, P, P, N], logits [B, P, P,
    N])``.

    The match ``m_ij[n]`` is a soft maximum (temperature :data:`PAIR_TEMPERATURE`) over part j's
    :data:`PAIR_KEYS` most likely contact points ``m`` of ``cos(d_i[n], d_j[m]) + log
    sigmoid(contact_j[m])``: how well n's descriptor finds a partner among j's fracture points.
    ``log_p[b, i, :, n]`` is the log-softmax over the other valid parts j of ``w m_ij[n]``: if point
    n of part i is a fracture point, the part it meets (trained by :func:`losses.pair_contact_loss`);
    ``logits`` is the logit of ``sigmoid(contact_i[n]) p_ij[n]``, that it is a fracture point *and*
    meets j (what the greedy assembly selects by; the contact logits enter without gradient).
    Descriptors and contact logits are invariant, so both are too; invalid pairs (padded parts,
    ``i == j``) get ``log_p`` -inf-like (-30) and logits -30."""
    B, P, N, _ = desc_BxPxNxD.shape
    c = jax.lax.stop_gradient(contact_BxPxN)
    d = desc_BxPxNxD / jnp.sqrt(jnp.sum(desc_BxPxNxD ** 2, -1, keepdims=True) + 1e-12)
    top, idx = jax.lax.top_k(c, min(PAIR_KEYS, N))                                    # B x P x K
    keys = jnp.take_along_axis(d, idx[..., None], axis=-2)                            # B x P x K x D
    sim = jnp.einsum("bind,bjkd->bijnk", d, keys) / PAIR_TEMPERATURE + jax.nn.log_sigmoid(top)[:, None, :, None]
    match = PAIR_TEMPERATURE * jax.nn.logsumexp(sim, axis=-1)                         # B x P(i) x P(j) x N
    valid = (mask_BxP[:, :, None] & mask_BxP[:, None, :] & ~jnp.eye(P, dtype=bool)[None])[..., None]
    log_p = jax.nn.log_softmax(jnp.where(valid, params["w"][0] * match, -1e9), axis=2)
    log_joint = jnp.minimum(jax.nn.log_sigmoid(c)[:, :, None] + log_p, -1e-6)
    logits = log_joint - jnp.log(-jnp.expm1(log_joint))
    return jnp.where(valid, log_p, -30.0), jnp.where(valid, logits, -30.0)
