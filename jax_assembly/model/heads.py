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

__all__ = ["MLP", "MLPPoseHead", "vn_head_init", "vn_head_apply", "Decoder", "Discriminator"]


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


def vn_head_init(key, f, channels, hidden):
    """Exactly equivariant head: VN blocks ``f -> channels...``, two output vectors
    for the rotation, a learned frame for the invariant translation features."""
    keys = jax.random.split(key, len(channels) + 3)
    blocks, c_in = [], f
    for i, c in enumerate(channels):
        blocks.append(vn.block_init(keys[i], c_in, c))
        c_in = c
    trans_mlp = MLP((hidden,), 3)
    return {
        "blocks": blocks,
        "rot": vn.linear_init(keys[-3], c_in, 2),
        "frame": vn.linear_init(keys[-2], c_in, 3),
        "trans": trans_mlp.init(keys[-1], jnp.zeros((c_in * 3,)))["params"],
    }


def vn_head_apply(params, H_fx3, hidden, norm_mode="layer_rms"):
    """One part: ``R`` with ``R(H @ Q.T) == R(H) @ Q.T`` and ``t`` invariant.

    The two predicted vectors rotate with the part (``v -> Q v``); Gram-Schmidt
    gives a frame ``B`` with ``B -> Q B``; the head returns ``R = B.T``.
    """
    h = H_fx3
    for p in params["blocks"]:
        h = vn.block_apply(p, h, norm_mode)
    v = vn.linear_apply(params["rot"], h)                        # 2 x 3
    R = jnp.swapaxes(geometry.gram_schmidt(v[0], v[1]), -1, -2)
    frame = vn.linear_apply(params["frame"], h)                  # 3 x 3
    inv = jnp.einsum("cd,kd->ck", h, frame).reshape(-1)          # invariant
    t = MLP((hidden,), 3).apply({"params": params["trans"]}, inv)
    return R, t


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
