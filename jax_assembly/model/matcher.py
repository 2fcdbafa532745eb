"""The learned matcher: point-to-point matches between pieces, for :mod:`.matching`'s geometric stages.

For one sample (``points [P, N, 3]``, ``mask [P]``, every piece in an arbitrary pose) it gives, for
every ordered pair of pieces ``(i, j)``, a soft assignment between ``K`` candidate points of i and
``K`` of j with a "no partner" slot, a score of whether the two pieces touch at all, and from
both a :class:`~.matching.Matches` that :func:`~.matching.assemble_batch` consumes directly.

1. **Descriptors** (:func:`point_descriptors`): the frame-averaged point network of
   :mod:`.encoder` (its edge convolutions and point block, same layout and widths, so a shipped
   encoder's parameters can start it) on every piece centred on its point mean, in the four
   right-handed sign flips of its PCA frame; the per-point features are averaged over the four
   branches, which makes them invariant to a rotation and a translation of the piece's input (a
   rotation permutes the branches). A linear map and a layer norm give ``D`` channels; a linear
   head on them gives a per-point saliency (logit of "lies on a fracture surface that meets
   another piece"). ``descriptor="ppf"`` uses :func:`local_geometry`'s point-pair features in
   place of the point network, ``"fa+ppf"`` both side by side.
2. **Candidates**: the ``K`` points of highest saliency per piece (``lax.top_k``). A
   discontinuity: a point whose saliency crosses the K-th largest enters or leaves the set (ties
   go to the lower index). No gradient flows through the choice.
3. **Attention**: per pair, ``layers`` rounds of self-attention within each candidate set, then
   cross-attention of each set to the other (both updated from the same inputs, so ``(j, i)``
   computes exactly what ``(i, j)`` does with the roles swapped), single head, residual message
   MLPs on ``[x, message]``. With ``distance_bins > 0`` the self-attention is geometric: the
   distance between two candidates of a piece (pose-invariant), expanded in Gaussian bins
   (:func:`distance_embedding`) and mapped to ``D`` channels ``r_ab``, enters the logit as
   ``q_a . (k_b + r_ab)`` and the message as ``v_b + r_ab``, so a candidate learns where it lies
   among the others (its place on an interface), not only what its neighbourhood looks like.
4. **Assignment** (:func:`dual_softmax`): scores ``S = f_i f_j^T / sqrt(D)`` between the two sets,
   bordered by a learned "no partner" score ``z``; each row is a softmax over the ``K`` points of j
   and the slot, each column over the ``K`` points of i and the slot; a match's probability is the
   product of its row and column probabilities (the dual softmax, in log space).
5. **Touch score**: a logit of "the pieces touch", from the max-pooled candidate features of both
   (symmetric products and sums) and the share of rows and columns that do not pick the slot.

:func:`to_matches` keeps, per ordered pair, the ``count`` candidates of i whose best partner is most
probable, each with that partner, weight 1 where the pair's touch probability is at least
``touch_threshold`` and the match's probability at least ``min_prob`` (else 0): the format of
:func:`~.matching.true_matches`. Another discontinuity: those thresholds and the argmax.

:func:`matcher_loss` trains all of it from the ground truth alone (the assembled frame of a
training sample): the assignment's cross-entropy (a candidate of i with a candidate of j within
``eps`` there: its row's and column's log-probability of those partners; one with none: of the
slot; rows with a partner and rows without averaged apart and summed), the saliency's binary
cross-entropy against :func:`~.matching.true_matches`' contact points, and the touch score's against
"at least ``min_touch`` true matches over both directions" (the oracle's neighbour rule).

Every function is pure; batch with ``jax.vmap``. The parameters are a dict of arrays (saved as a
flat ``.npz`` by :func:`save_params`).
"""
from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import geometry, graph
from .encoder import _dense, _dense_init, _fa_edge_apply, _fa_edge_init, _layer_norm, _layer_norm_init, _scalar_block_init
from ..solve.matches import EPS, Matches, true_matches

__all__ = ["MatcherConfig", "MatcherOutput", "DESCRIPTORS", "matcher_init", "contact_candidates", "point_descriptors", "local_geometry", "distance_embedding", "dual_softmax", "matcher_apply",
           "to_matches", "match_batch", "matcher_loss", "save_params", "load_params", "init_encoder_from"]


@dataclasses.dataclass(frozen=True)
class MatcherConfig:
    """The matcher's sizes. ``k``, ``channels``, ``width``: the point network's kNN and widths
    (those of :mod:`.encoder`'s frame-averaged encoder: ``model.k``, ``fa_channels``,
    ``fa_width``); ``dim``: descriptor width; ``layers``: self+cross attention rounds;
    ``candidates``: ``K`` per piece; ``train_edges``: whether gradients reach the point network's two
    edge convolutions (off: they stay as initialised, e.g. from a shipped encoder, the backward
    pass skips them, and only the point block and what follows it learn); ``distance_bins``,
    ``distance_max``: the geometric self-attention's Gaussian bins on ``[0, distance_max]`` (0: plain
    self-attention); ``descriptor``: ``"fa"`` (the frame-averaged point network), ``"ppf"``
    (:func:`local_geometry`'s locally invariant point-pair features through a shared MLP, max-pooled
    over the ``k`` neighbours) or ``"fa+ppf"`` (both, concatenated); ``eps``: radius of a true match; ``min_touch``: true matches
    (both directions) that make two pieces neighbours; loss weights ``w_*`` (``w_unmatched``: of the rows and columns
    without a partner, whose target is the slot)."""
    k: int = 16
    channels: int = 16
    width: int = 64
    dim: int = 32
    layers: int = 1
    candidates: int = 64
    eps: float = EPS
    min_touch: int = 6
    train_edges: bool = False
    distance_bins: int = 0
    distance_max: float = 1.0
    descriptor: str = "fa"
    w_unmatched: float = 1.0
    w_saliency: float = 1.0
    w_touch: float = 1.0


class MatcherOutput(NamedTuple):
    """:func:`matcher_apply`'s result for one sample: ``cand [P, K]`` candidate indices,
    ``saliency [P, N]`` logits, ``row_log [P, P, K, K + 1]`` (row of candidate a of i over the
    candidates of j and the slot), ``col_log [P, P, K + 1, K]`` (column of candidate b of j over the
    candidates of i and the slot), ``touch [P, P]`` logits (symmetric; ``-inf`` off the valid
    pairs)."""
    cand: jax.Array
    saliency: jax.Array
    row_log: jax.Array
    col_log: jax.Array
    touch: jax.Array


# ----------------------------------------------------------------------------------------------
# parameters


def _attn_init(key, d, bins=0):
    ks = jax.random.split(key, 6)
    p = {"q": _dense_init(ks[0], d, d, bias=False), "k": _dense_init(ks[1], d, d, bias=False),
         "v": _dense_init(ks[2], d, d, bias=False), "m1": _dense_init(ks[3], 2 * d, 2 * d),
         "ln": _layer_norm_init(2 * d), "m2": _dense_init(ks[4], 2 * d, d)}
    if bins:
        p["r"] = _dense_init(ks[5], bins, d, bias=False)
    return p


DESCRIPTORS = ("fa", "ppf", "fa+ppf")


def _descriptor_parts(cfg: MatcherConfig):
    """``(uses the point network, uses the point-pair features)`` of ``cfg.descriptor``."""
    if cfg.descriptor not in DESCRIPTORS:
        raise ValueError(f"descriptor must be one of {DESCRIPTORS}, got {cfg.descriptor!r}")
    return cfg.descriptor in ("fa", "fa+ppf"), cfg.descriptor in ("ppf", "fa+ppf")


def matcher_init(key, cfg: MatcherConfig):
    """Fresh parameters (the point network's as :func:`~.encoder.fa_encoder_init` makes them)."""
    c, w, d = cfg.channels, cfg.width, cfg.dim
    uses_fa, uses_ppf = _descriptor_parts(cfg)
    ks = jax.random.split(key, 8 + 2 * cfg.layers)
    params = {
        "proj": _dense_init(ks[3], uses_fa * w + uses_ppf * (w + 3), d), "proj_ln": _layer_norm_init(d),
        "saliency": _dense_init(ks[4], d, 1),
        "final": _dense_init(ks[5], d, d),
        "touch_in": _dense_init(ks[6], d, d),
        "touch_out": _dense_init(ks[7], 2 * d + 1, 1),
        "dustbin": jnp.asarray(1.0, jnp.float32),
        "self": [_attn_init(ks[8 + 2 * i], d, cfg.distance_bins) for i in range(cfg.layers)],
        "cross": [_attn_init(ks[9 + 2 * i], d) for i in range(cfg.layers)],
    }
    if uses_fa:
        params["encoder"] = {"edge1": _fa_edge_init(ks[0], 3, c), "edge2": _fa_edge_init(ks[1], c, c),
                             "point": _scalar_block_init(ks[2], 3 + 2 * c, w)}
    if uses_ppf:
        kp = jax.random.split(jax.random.fold_in(ks[2], 1) if uses_fa else ks[2], 2)
        params["ppf"] = {"l1": _dense_init(kp[0], 4, w), "ln": _layer_norm_init(w), "l2": _dense_init(kp[1], w, w)}
    # the message MLPs start near zero: every attention block starts near the identity
    for blk in params["self"] + params["cross"]:
        blk["m2"]["w"] = blk["m2"]["w"] * 0.1
    return params


def init_encoder_from(params, encoder_params):
    """``params`` with the point network taken from a frame-averaged encoder's parameters
    (``edge1``, ``edge2``, ``point``; same widths), e.g. a shipped checkpoint's ``encoder``."""
    if "encoder" not in params:
        raise ValueError("this matcher has no point network to start (descriptor='ppf')")
    enc = {k: jax.tree_util.tree_map(jnp.asarray, encoder_params[k]) for k in ("edge1", "edge2", "point")}
    shapes = lambda t: jax.tree_util.tree_map(jnp.shape, t)
    if shapes(enc) != shapes(params["encoder"]):
        raise ValueError("the encoder's widths differ from the matcher's (k/channels/width)")
    return dict(params, encoder=enc)


def _flatten(tree, prefix=""):
    if isinstance(tree, dict):
        out = {}
        for k, v in tree.items():
            out.update(_flatten(v, f"{prefix}{k}/"))
        return out
    if isinstance(tree, list):
        out = {}
        for i, v in enumerate(tree):
            out.update(_flatten(v, f"{prefix}{i}/"))
        return out
    return {prefix[:-1]: np.asarray(tree)}


def save_params(path, params, cfg: MatcherConfig):
    """Write ``params`` and ``cfg`` to one ``.npz`` (arrays keyed by their path in the tree)."""
    flat = _flatten(params)
    flat["__config__"] = np.asarray(repr(dataclasses.asdict(cfg)))
    np.savez(path, **flat)


def load_params(path):
    """``(params, cfg)`` from :func:`save_params`' file."""
    import ast

    z = np.load(path)
    cfg = MatcherConfig(**ast.literal_eval(str(z["__config__"])))
    tree: dict = {}
    for key in z.files:
        if key == "__config__":
            continue
        parts, node = key.split("/"), tree
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = jnp.asarray(z[key])

    def lists(t):
        if isinstance(t, dict):
            if t and all(k.isdigit() for k in t):
                return [lists(t[str(i)]) for i in range(len(t))]
            return {k: lists(v) for k, v in t.items()}
        return t
    return lists(tree), cfg


# ----------------------------------------------------------------------------------------------
# the network


def local_geometry(pts_Nx3, k: int):
    """Locally invariant geometry of every point's ``k`` nearest neighbours (self included):
    ``(ppf [N, k, 4], shape [N, 3])``. With ``n_p`` the normal of p's neighbourhood (the
    eigenvector of its covariance with the smallest eigenvalue), for each neighbour q at
    ``d = q - p``: ``(|d|, |n_p . d| / |d|, |n_q . d| / |d|, |n_p . n_q|)`` (absolute values: a
    normal's sign is arbitrary; ``|d| = 0`` gives zeros), and per point the covariance's eigenvalues
    over their sum, largest first. Unchanged by any rotation and translation of the piece, and
    unlike the frame-averaged features, by where the patch lies or how it is turned within the
    piece: two pieces' sides of one interface see the same numbers. A function of the input only
    (no gradient flows into ``pts``); a neighbourhood whose two smallest eigenvalues are nearly
    equal (a line) has an ill-defined normal."""
    x = jax.lax.stop_gradient(pts_Nx3)
    idx = graph.knn(x, k)
    nb = x[idx]                                                                        # N x k x 3
    c = nb - jnp.mean(nb, 1, keepdims=True)
    cov = jnp.einsum("nki,nkj->nij", c, c) / k
    lam, vec = jnp.linalg.eigh(cov)                                                    # ascending
    normal = vec[..., 0]                                                               # N x 3
    d = nb - x[:, None]
    r = jnp.linalg.norm(d, axis=-1)                          # no gradient flows here: no safe norm needed
    u = d / jnp.where(r > 0, r, 1.0)[..., None]
    nq = normal[idx]
    ppf = jnp.stack([r, jnp.abs(jnp.einsum("ni,nki->nk", normal, u)), jnp.abs(jnp.sum(nq * u, -1)),
                     jnp.abs(jnp.einsum("ni,nki->nk", normal, nq))], -1)
    shape = lam[:, ::-1] / jnp.maximum(jnp.sum(lam, -1, keepdims=True), 1e-12)
    return jax.lax.stop_gradient(ppf), jax.lax.stop_gradient(shape)


def _ppf_features(params, pts_Nx3, cfg: MatcherConfig):
    """``[N, W + 3]``: the point-pair MLP max-pooled over the neighbours, and the eigenvalue shares."""
    ppf, shape = local_geometry(pts_Nx3, cfg.k)
    p = params["ppf"]
    scaled = ppf * jnp.asarray([1.0 / EPS, 1.0, 1.0, 1.0], ppf.dtype)      # distances in units of the match radius
    h = jax.nn.leaky_relu(_layer_norm(_dense(scaled, p["l1"]["w"]) + p["l1"]["b"], p["ln"]), 0.2)
    h = jnp.max(_dense(h, p["l2"]["w"]) + p["l2"]["b"], 1)                                  # N x W
    return jnp.concatenate([h, shape], -1)


def _fa_features(params, pts_Nx3, cfg: MatcherConfig):
    """``[N, W]``: the frame-averaged point network (module docstring, stage 1)."""
    x = pts_Nx3 - jnp.mean(pts_Nx3, 0)
    E, lam = geometry.pca_frame(x)
    frames = E[None] * jnp.asarray(geometry.SIGN_FLIPS, E.dtype)[:, None, :]          # 4 x 3 x 3
    scale = jnp.sqrt(jnp.sum(lam) + 1e-12)
    idx = graph.knn(jax.lax.stop_gradient(x), cfg.k)
    X = jnp.einsum("ni,dij->dnj", x, frames) / scale                                  # 4 x N x 3
    enc = params["encoder"]

    def branch(X_Nx3):
        h1 = _fa_edge_apply(enc["edge1"], X_Nx3, idx)
        h2 = _fa_edge_apply(enc["edge2"], h1, idx)
        if not cfg.train_edges:
            h1, h2 = jax.lax.stop_gradient(h1), jax.lax.stop_gradient(h2)
        p = enc["point"]
        return jax.nn.leaky_relu(_layer_norm(_dense(jnp.concatenate([X_Nx3, h1, h2], -1), p["w"]), p), 0.2)

    return jnp.mean(jax.vmap(branch)(X), 0)                                           # N x W


def point_descriptors(params, pts_Nx3, cfg: MatcherConfig):
    """Pose-invariant per-point descriptors of one piece: ``(desc [N, D], saliency [N])`` (module
    docstring, stage 1): from the frame-averaged point network (``descriptor="fa"``), from the
    point-pair features (``"ppf"``) or from both side by side (``"fa+ppf"``: their features
    concatenated before the linear map, so the point network can be started from a shipped
    encoder and the local geometry comes on top). Invariant to any rotation and translation of
    ``pts`` (up to float32 rounding and, with the point network, the PCA frame's conditioning: a
    piece whose second moments are nearly equal has an ill-defined frame)."""
    uses_fa, uses_ppf = _descriptor_parts(cfg)
    feats = []
    if uses_fa:
        feats.append(_fa_features(params, pts_Nx3, cfg))
    if uses_ppf:
        feats.append(_ppf_features(params, pts_Nx3, cfg))
    h = jnp.concatenate(feats, -1)
    desc = _layer_norm(_dense(h, params["proj"]["w"]) + params["proj"]["b"], params["proj_ln"])
    sal = _dense(desc, params["saliency"]["w"])[:, 0] + params["saliency"]["b"][0]
    return desc, sal


def distance_embedding(pts_Kx3, bins: int, dmax: float):
    """Gaussian bins of the pairwise distances of ``pts``: ``[K, K, bins]``, bin ``b`` centred at
    ``b * dmax / (bins - 1)`` with that spacing as its width, ``exp(-((d - c_b) / width)^2)``.
    Invariant to a rotation and a translation of ``pts``; the gradient of ``d`` at ``d = 0`` (the
    diagonal) is held at zero."""
    diff = pts_Kx3[:, None] - pts_Kx3[None, :]
    d2 = jnp.sum(diff * diff, -1)
    d = jnp.sqrt(jnp.where(d2 > 0, d2, 1.0)) * (d2 > 0)      # exactly 0 on the diagonal, a zero gradient there
    width = dmax / max(bins - 1, 1)
    centres = jnp.arange(bins, dtype=pts_Kx3.dtype) * width
    return jnp.exp(-(((d[..., None] - centres) / width) ** 2))


def _attend(p, x_KxD, y_MxD, rbf_KxMxB=None):
    """``x`` updated by one attention over ``y`` (residual MLP on ``[x, message]``); with
    ``rbf`` (a self-attention's :func:`distance_embedding`) the geometric form of the module
    docstring, stage 3."""
    d = x_KxD.shape[-1]
    q, k, v = x_KxD @ p["q"]["w"], y_MxD @ p["k"]["w"], y_MxD @ p["v"]["w"]
    if rbf_KxMxB is None:
        a = jax.nn.softmax(q @ k.T / math.sqrt(d), -1)
        msg = a @ v
    else:
        r = rbf_KxMxB @ p["r"]["w"]                                                     # K x M x D
        a = jax.nn.softmax((q @ k.T + jnp.einsum("kd,kmd->km", q, r)) / math.sqrt(d), -1)
        msg = a @ v + jnp.einsum("km,kmd->kd", a, r)
    h = jnp.concatenate([x_KxD, msg], -1)
    h = jax.nn.leaky_relu(_layer_norm(h @ p["m1"]["w"] + p["m1"]["b"], p["ln"]), 0.2)
    return x_KxD + h @ p["m2"]["w"] + p["m2"]["b"]


def dual_softmax(S_KxM, z):
    """The dual softmax with a "no partner" slot, in log space: ``(row_log [K, M + 1], col_log
    [K + 1, M])``. Row a is ``log_softmax([S[a, :], z])``, column b ``log_softmax([S[:, b], z])``;
    the probability that a and b match is ``exp(row_log[a, b] + col_log[a, b])``, that a has no
    partner ``exp(row_log[a, M])``, that b has none ``exp(col_log[K, b])``."""
    K, M = S_KxM.shape
    zr = jnp.broadcast_to(z, (K, 1)).astype(S_KxM.dtype)
    zc = jnp.broadcast_to(z, (1, M)).astype(S_KxM.dtype)
    row = jax.nn.log_softmax(jnp.concatenate([S_KxM, zr], 1), 1)
    col = jax.nn.log_softmax(jnp.concatenate([S_KxM, zc], 0), 0)
    return row, col


def _pair(params, xi_KxD, xj_KxD, z, gi=None, gj=None):
    for ps, pc in zip(params["self"], params["cross"]):
        xi, xj = _attend(ps, xi_KxD, xi_KxD, gi), _attend(ps, xj_KxD, xj_KxD, gj)
        xi_KxD, xj_KxD = _attend(pc, xi, xj), _attend(pc, xj, xi)
    fi = xi_KxD @ params["final"]["w"] + params["final"]["b"]
    fj = xj_KxD @ params["final"]["w"] + params["final"]["b"]
    S = fi @ fj.T / math.sqrt(fi.shape[-1])
    row, col = dual_softmax(S, z)
    ti = jnp.max(jax.nn.leaky_relu(xi_KxD @ params["touch_in"]["w"] + params["touch_in"]["b"], 0.2), 0)
    tj = jnp.max(jax.nn.leaky_relu(xj_KxD @ params["touch_in"]["w"] + params["touch_in"]["b"], 0.2), 0)
    mass = 0.5 * (jnp.mean(1.0 - jnp.exp(row[:, -1])) + jnp.mean(1.0 - jnp.exp(col[-1, :])))
    feat = jnp.concatenate([ti * tj, ti + tj, mass[None]])
    touch = feat @ params["touch_out"]["w"][:, 0] + params["touch_out"]["b"][0]
    return row, col, touch


def contact_candidates(points_PxNx3, mask_P, rot_Px3x3, trans_Px3, k: int, eps: float = EPS):
    """``[P, k]`` point indices per piece: its points within ``eps`` of another piece in the
    assembled frame (the true contact points, which only a training sample has), the lowest indices
    first, filled up with its lowest-indexed other points. A candidate choice for studies of the
    assignment alone (:func:`matcher_apply`'s ``cand``), with the saliency out of the question."""
    tm = true_matches(points_PxNx3, mask_P, rot_Px3x3, trans_Px3, eps=eps)
    contact = jnp.sum(tm.weight, 1) > 0                                                  # P x N
    N = points_PxNx3.shape[1]
    score = contact.astype(jnp.float32) * N - jnp.arange(N, dtype=jnp.float32)
    return jax.lax.top_k(score, k)[1].astype(jnp.int32)


def matcher_apply(params, points_PxNx3, mask_P, cfg: MatcherConfig, cand_PxK=None) -> MatcherOutput:
    """The matcher on one sample (module docstring, stages 1-5): a :class:`MatcherOutput`. Pairs
    of a piece with itself or with a padded slot get ``touch = -inf`` (their assignments are
    computed but mean nothing). ``cand_PxK``: the candidates' point indices (``K`` of them per piece,
    e.g. :func:`contact_candidates`) in place of the saliency's top ``cfg.candidates``."""
    desc, sal = jax.vmap(lambda p: point_descriptors(params, p, cfg))(points_PxNx3)   # P x N x D, P x N
    if cand_PxK is None:
        _, cand = jax.lax.top_k(jax.lax.stop_gradient(sal), cfg.candidates)            # P x K
    else:
        cand = jnp.asarray(cand_PxK)
    x = jnp.take_along_axis(desc, cand[..., None], axis=1)                             # P x K x D
    z = params["dustbin"]
    g = None                                                   # None: plain self-attention (an empty pytree to vmap)
    if cfg.distance_bins:
        cp = jnp.take_along_axis(points_PxNx3, cand[..., None], axis=1)                # P x K x 3
        g = jax.vmap(lambda c: distance_embedding(c, cfg.distance_bins, cfg.distance_max))(cp)
    pair = lambda xi, xj, gi, gj: _pair(params, xi, xj, z, gi, gj)
    row, col, touch = jax.vmap(jax.vmap(pair, (None, 0, None, 0)), (0, None, 0, None))(x, x, g, g)
    m = mask_P.astype(bool)
    valid = m[:, None] & m[None, :] & ~jnp.eye(m.shape[0], dtype=bool)
    return MatcherOutput(cand.astype(jnp.int32), sal, row, col, jnp.where(valid, touch, -jnp.inf))


def to_matches(out: MatcherOutput, count: int, touch_threshold: float = 0.5, min_prob: float = 0.05) -> Matches:
    """:class:`~.matching.Matches` ``[P, P, count]`` from one sample's :class:`MatcherOutput`: per
    ordered pair (i, j) the ``count`` candidates of i whose most probable partner among j's
    candidates is most probable, matched to it; weight 1 where the pair's touch probability is at
    least ``touch_threshold`` and the match's probability at least ``min_prob``, else 0 (and 0 on
    invalid pairs)."""
    K = out.cand.shape[-1]
    prob = jnp.exp(out.row_log[..., :K] + out.col_log[..., :K, :])                    # P x P x K x K
    best = jnp.argmax(prob, -1)                                                        # P x P x K
    pbest = jnp.max(prob, -1)
    top_p, a = jax.lax.top_k(pbest, count)                                             # P x P x count
    b = jnp.take_along_axis(best, a, -1)
    P = out.cand.shape[0]
    src = jnp.take_along_axis(jnp.broadcast_to(out.cand[:, None], (P, P, K)), a, -1)
    dst = jnp.take_along_axis(jnp.broadcast_to(out.cand[None, :], (P, P, K)), b, -1)
    gate = jnp.isfinite(out.touch) & (jax.nn.sigmoid(out.touch) >= touch_threshold)   # invalid pairs: -inf
    w = (gate[..., None] & (top_p >= min_prob)).astype(jnp.float32)
    return Matches(src, dst, w)


def match_batch(params, points_BxPxNx3, mask_BxP, cfg: MatcherConfig, count: int, touch_threshold: float = 0.5,
                min_prob: float = 0.05):
    """``(Matches [B, P, P, count], MatcherOutput [B, ...])`` of a batch (:func:`matcher_apply` and
    :func:`to_matches` vmapped); jit it with ``cfg``, ``count`` static."""
    out = jax.vmap(lambda p, m: matcher_apply(params, p, m, cfg))(points_BxPxNx3, mask_BxP)
    return jax.vmap(lambda o: to_matches(o, count, touch_threshold, min_prob))(out), out


# ----------------------------------------------------------------------------------------------
# the loss


def _bce(logit, label):
    return jnp.maximum(logit, 0.0) - logit * label + jnp.log1p(jnp.exp(-jnp.abs(logit)))


def assignment_nll(row_log, col_log, pos_KxM, valid):
    """Cross-entropy of one pair's dual softmax against the partner labels ``pos [K, M]`` (a and b
    within ``eps`` in the assembled frame): ``(sum over rows and columns with a partner of -log
    P(those partners), their count, the same over those without: -log P(slot), their count)``, all
    times ``valid`` (a scalar: whether the pair counts)."""
    K, M = pos_KxM.shape
    neg = -jnp.inf
    r_has = jnp.any(pos_KxM, 1)
    c_has = jnp.any(pos_KxM, 0)
    # rows (columns) without a partner see zeros, not all -inf (a finite gradient through where)
    r_pos = -jax.nn.logsumexp(jnp.where(r_has[:, None], jnp.where(pos_KxM, row_log[:, :M], neg), 0.0), 1)
    c_pos = -jax.nn.logsumexp(jnp.where(c_has[None, :], jnp.where(pos_KxM, col_log[:K, :], neg), 0.0), 0)
    v = valid.astype(row_log.dtype)
    pos_sum = v * (jnp.sum(jnp.where(r_has, r_pos, 0.0)) + jnp.sum(jnp.where(c_has, c_pos, 0.0)))
    pos_n = v * (jnp.sum(r_has) + jnp.sum(c_has))
    neg_sum = v * (jnp.sum(jnp.where(r_has, 0.0, -row_log[:, M])) + jnp.sum(jnp.where(c_has, 0.0, -col_log[K, :])))
    neg_n = v * (jnp.sum(~r_has) + jnp.sum(~c_has))
    return pos_sum, pos_n, neg_sum, neg_n


def labels(points_PxNx3, mask_P, rot_Px3x3, trans_Px3, cand_PxK, cfg: MatcherConfig):
    """Ground truth of one sample for the matcher: ``(pos [P, P, K, K]`` candidate pairs within
    ``eps`` in the assembled frame, ``contact [P, N]`` points within ``eps`` of another piece,
    ``touch [P, P]`` neighbours: at least ``min_touch`` true matches over both directions)."""
    tm = true_matches(points_PxNx3, mask_P, rot_Px3x3, trans_Px3, eps=cfg.eps)          # K = N
    contact = jnp.sum(tm.weight, 1) > 0                                                  # P x N
    n = jnp.sum(tm.weight, -1)
    touch = (n + n.T) >= cfg.min_touch
    posed = geometry.apply_pose(rot_Px3x3, trans_Px3, points_PxNx3)
    cp = jnp.take_along_axis(posed, cand_PxK[..., None], axis=1)                         # P x K x 3
    d2 = jnp.sum((cp[:, None, :, None] - cp[None, :, None, :]) ** 2, -1)                 # P x P x K x K
    m = mask_P.astype(bool)
    valid = m[:, None] & m[None, :] & ~jnp.eye(m.shape[0], dtype=bool)
    return (d2 < cfg.eps ** 2) & valid[..., None, None], contact, touch & valid


def matcher_loss(params, points_BxPxNx3, mask_BxP, rot_BxPx3x3, trans_BxPx3, cfg: MatcherConfig, cand_BxPxK=None):
    """``(loss, parts)`` on a batch (module docstring): the assignment's cross-entropy (mean over the
    rows and columns with a partner plus ``w_unmatched`` times the mean over those without), plus ``w_saliency`` times the
    saliency's and ``w_touch`` times the touch score's mean binary cross-entropy. ``cand_BxPxK``:
    given candidates (:func:`matcher_apply`'s ``cand``), else the saliency's."""
    def one(pts, mask, R, t, cand):
        out = matcher_apply(params, pts, mask, cfg, cand)
        pos, contact, touch = labels(pts, mask, R, t, out.cand, cfg)
        m = mask.astype(bool)
        valid = m[:, None] & m[None, :] & ~jnp.eye(m.shape[0], dtype=bool)
        nll = jax.vmap(jax.vmap(assignment_nll))(out.row_log, out.col_log, pos, valid)
        sums = [jnp.sum(x) for x in nll]
        vm = m[:, None].astype(pts.dtype)
        sal = jnp.sum(vm * _bce(out.saliency, contact.astype(pts.dtype))), jnp.sum(vm) * pts.shape[1]
        tl = jnp.where(valid, _bce(jnp.where(valid, out.touch, 0.0), touch.astype(pts.dtype)), 0.0)
        return sums, sal, (jnp.sum(tl), jnp.sum(valid))

    axes = (0, 0, 0, 0, None if cand_BxPxK is None else 0)              # None: the saliency's candidates
    sums, sal, tch = jax.vmap(one, in_axes=axes)(points_BxPxNx3, mask_BxP, rot_BxPx3x3, trans_BxPx3, cand_BxPxK)
    pos_sum, pos_n, neg_sum, neg_n = (jnp.sum(x) for x in sums)
    match = pos_sum / jnp.maximum(pos_n, 1.0) + cfg.w_unmatched * neg_sum / jnp.maximum(neg_n, 1.0)
    sal_l = jnp.sum(sal[0]) / jnp.maximum(jnp.sum(sal[1]), 1.0)
    touch_l = jnp.sum(tch[0]) / jnp.maximum(jnp.sum(tch[1]), 1.0)
    loss = match + cfg.w_saliency * sal_l + cfg.w_touch * touch_l
    return loss, {"match": match, "match_pos": pos_sum / jnp.maximum(pos_n, 1.0), "saliency": sal_l, "touch": touch_l}
