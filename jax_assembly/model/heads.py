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
    a 6D rotation head and a translation head. Not equivariant.

    The rotation's two predicted vectors are its first two *rows* (Gram-Schmidt, the third
    row their cross product), as the release reads them and as :func:`vn_head_apply` reads its
    equivariant vectors: the ground truth maps a part's input frame to the assembled one, so
    its rows turn with the input (``R(Q x) = R(x) Q^T``) and its columns do not."""

    trunk: Sequence[int]
    hidden: int

    @nn.compact
    def __call__(self, H_xfx3):
        x = H_xfx3.reshape(H_xfx3.shape[:-2] + (-1,))
        for w in self.trunk:
            x = nn.leaky_relu(nn.LayerNorm()(nn.Dense(w)(x)), 0.2)
        r6 = MLP((self.hidden,), 6, name="rot")(x)
        t = MLP((self.hidden,), 3, name="trans")(x)
        return jnp.swapaxes(geometry.rotation_6d_to_matrix(r6), -1, -2), t


def vn_head_init(key, f, channels, hidden, n_vectors=2, trans="invariant"):
    """Exactly equivariant head: VN blocks ``f -> channels...``, ``n_vectors`` output
    vectors for the rotation (2: Gram-Schmidt, 3: nearest rotation by SVD), and for the
    translation a learned frame giving invariant features for an MLP
    (``trans="invariant"``), one more output vector (``trans="vector"``), or an MLP on the
    features turned into the predicted assembled frame (``trans="canonical"``)."""
    if trans not in VN_HEAD_TRANS:
        raise ValueError(f"unknown translation mode {trans!r}; expected one of {VN_HEAD_TRANS}")
    keys = jax.random.split(key, len(channels) + 3)
    blocks, c_in = [], f
    for i, c in enumerate(channels):
        blocks.append(vn.block_init(keys[i], c_in, c))
        c_in = c
    p = {"blocks": blocks, "rot": vn.linear_init(keys[-3], c_in, n_vectors)}
    if trans == "vector":
        p["trans_vec"] = vn.linear_init(keys[-2], c_in, 1)
    elif trans == "canonical":
        p["trans_canonical"] = MLP((hidden,), 3).init(keys[-1], jnp.zeros((c_in * 3,)))["params"]
    else:
        p["frame"] = vn.linear_init(keys[-2], c_in, 3)
        p["trans"] = MLP((hidden,), 3).init(keys[-1], jnp.zeros((c_in * 3,)))["params"]
    return p


VN_HEAD_TRANS = ("invariant", "vector", "canonical")


def vn_head_apply(params, H_fx3, hidden, norm_mode="layer_rms"):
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
    """
    h = H_fx3
    for p in params["blocks"]:
        h = vn.block_apply(p, h, norm_mode)
    v = vn.linear_apply(params["rot"], h)                        # n_vectors x 3
    if v.shape[0] == 2:
        R = jnp.swapaxes(geometry.gram_schmidt(v[0], v[1]), -1, -2)
    else:
        R = geometry.nearest_rotation(v)                         # = nearest_rotation(B).T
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


def _leading_vmap(fn, n_lead):
    for _ in range(n_lead):
        fn = jax.vmap(fn, in_axes=(None, 0))
    return fn


def _mlp_init(key, cfg):
    return MLPPoseHead(tuple(cfg.regressor_widths), cfg.head_hidden).init(key, jnp.zeros((cfg.f, 3)))["params"]


def _mlp_apply(params, H_xfx3, cfg):
    return MLPPoseHead(tuple(cfg.regressor_widths), cfg.head_hidden).apply({"params": params}, H_xfx3)


def _vn_init(n_vectors):
    def init(key, cfg):
        return vn_head_init(key, cfg.f, tuple(cfg.vn_head_channels), cfg.head_hidden, n_vectors, cfg.head_trans)
    return init


def _vn_apply(params, H_xfx3, cfg):
    one = lambda p, h: vn_head_apply(p, h, cfg.head_hidden, cfg.head_norm)
    return _leading_vmap(one, H_xfx3.ndim - 2)(params, H_xfx3)


POSE_HEADS = {
    "mlp": (_mlp_init, _mlp_apply),          # the paper's regressor (6D rotation), not equivariant
    "vn": (_vn_init(2), _vn_apply),          # equivariant, Gram-Schmidt of two vectors
    "vn_svd": (_vn_init(3), _vn_apply),      # equivariant, nearest rotation to three vectors
}
"""Rotation heads by ``model.rot_head``: ``(init(key, cfg), apply(params, H_...xfx3, cfg) -> (R, t))``;
``apply`` maps over any leading axes of ``H``."""


def _head(cfg):
    if cfg.rot_head not in POSE_HEADS:
        raise ValueError(f"unknown rot_head {cfg.rot_head!r}; expected one of {sorted(POSE_HEADS)}")
    if cfg.head_trans not in VN_HEAD_TRANS:
        raise ValueError(f"unknown head_trans {cfg.head_trans!r}; expected one of {VN_HEAD_TRANS}")
    return POSE_HEADS[cfg.rot_head]


def pose_head_init(key, cfg):
    """Parameters of the configured pose head."""
    return _head(cfg)[0](key, cfg)


def pose_head_apply(params, H_xfx3, cfg):
    """``(R [..., 3, 3], t [..., 3])`` of the centred parts from their features ``H [..., f, 3]``."""
    return _head(cfg)[1](params, H_xfx3, cfg)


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
