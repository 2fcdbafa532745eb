"""Parts that see each other: invariant attention across the parts of an object.

Every part ``i`` of an object gives an invariant summary ``s_i`` (its frame-averaged pooled
feature, see :func:`jax_assembly.model.encoder.fa_pool`). One attention layer lets each part
read the *other* valid parts' summaries::

    x_i = LN(s_i W_in)                       token
    m_i = sum_{j != i, j valid} a_ij v_j     a_i = softmax_j(q_i . k_j / sqrt(d)) per head
    z_i = x_i + m_i W_o
    z_i = z_i + MLP(LN(z_i))                 the part's context

``z_i`` is invariant (it reads only invariants), does not depend on the order of the other
parts nor on what fills a padded slot, and is the part's own token alone when the object has
no other part (``m_i = 0``). :func:`film_apply` turns it into a per-channel scale and shift of
the part's pooled feature inside each frame branch, so every equivariant vector the encoder
reads out becomes a function of the part's own shape *and* of the other parts' shapes, and the
output still rotates with the part alone (the context is a scalar of every branch). The scale
and shift start at zero: at initialisation the network is the one without the context.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from .encoder import _dense_init as _dense
from .encoder import _layer_norm as _ln
from .encoder import _layer_norm_init as _ln_init

__all__ = ["context_init", "context_apply", "film_init", "film_apply"]


def _lin(p, x):
    return x @ p["w"] + p["b"]


def context_init(key, d_in: int, width: int, heads: int):
    """Parameters of the cross-part attention (``d_in`` summary channels, ``width`` context
    channels, ``heads`` attention heads; ``width`` must be a multiple of ``heads``)."""
    if width <= 0 or heads <= 0 or width % heads:
        raise ValueError(f"model.part_context={width} must be a positive multiple of "
                         f"model.part_context_heads={heads}")
    ks = jax.random.split(key, 7)
    return {"inp": _dense(ks[0], d_in, width), "ln_in": _ln_init(width),
            "q": _dense(ks[1], width, width), "k": _dense(ks[2], width, width), "v": _dense(ks[3], width, width),
            "o": _dense(ks[4], width, width), "ln_mlp": _ln_init(width),
            "mlp1": _dense(ks[5], width, 2 * width), "mlp2": _dense(ks[6], 2 * width, width)}


def context_apply(params, s_BxPxD, mask_BxP, heads: int):
    """``z [B, P, width]``: every part's context from the invariant summaries ``s`` of the
    valid parts of its object (see the module docstring)."""
    B, P, _ = s_BxPxD.shape
    x = _ln(_lin(params["inp"], s_BxPxD), params["ln_in"])                       # B x P x C
    C = x.shape[-1]
    d = C // heads
    split = lambda y: y.reshape(B, P, heads, d)
    q, k, v = split(_lin(params["q"], x)), split(_lin(params["k"], x)), split(_lin(params["v"], x))
    logits = jnp.einsum("bihd,bjhd->bhij", q, k) / math.sqrt(d)                  # B x H x P x P
    mask = mask_BxP.astype(bool)
    others = mask[:, None, None, :] & ~jnp.eye(P, dtype=bool)[None, None]       # j valid and j != i
    logits = jnp.where(others, logits, -1e30)
    a = jax.nn.softmax(logits, axis=-1)
    a = jnp.where(jnp.any(others, axis=-1, keepdims=True), a, 0.0)              # no other part: no message
    m = jnp.einsum("bhij,bjhd->bihd", a, v).reshape(B, P, C)
    z = x + _lin(params["o"], m)
    h = jax.nn.gelu(_lin(params["mlp1"], _ln(z, params["ln_mlp"])))
    return z + _lin(params["mlp2"], h)


def film_init(key, width: int, channels: int):
    """The context's scale and shift of ``channels`` pooled channels, zero at initialisation."""
    del key
    return {"w": jnp.zeros((width, 2 * channels), jnp.float32), "b": jnp.zeros((2 * channels,), jnp.float32)}


def film_apply(params, z_xC, g_xDxG):
    """``g (1 + a) + b`` with ``[a, b] = z W + c``, the same for every branch ``D`` of a part."""
    ab = _lin(params, z_xC)
    a, b = jnp.split(ab, 2, axis=-1)
    return g_xDxG * (1.0 + a[..., None, :]) + b[..., None, :]
