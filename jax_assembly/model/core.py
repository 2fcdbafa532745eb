"""The assembly network end to end, and the public ``init_params`` / ``assemble``."""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from .._jit import jit
from ..config import Config, ModelConfig
from .context import context_apply, context_init, film_apply, film_init
from .correlation import correlate, g_proj_init, mean_of_other_parts
from .encoder import encoder_apply, encoder_init, fa_combine, fa_encoder_branches, fa_pool, fa_readout
from .heads import Decoder, Discriminator, pair_match_logits, pose_head_apply, pose_head_init
from .refine import refine_poses

__all__ = ["model_config", "object_stage_config", "init_params", "forward", "translation_context", "assemble", "decode", "encode_whole",
           "discriminate", "count_params", "validate_inputs"]

_TE_FRAMES = ("input", "assembled")
FA_BRANCHES = ("average", "hypotheses")


def model_config(config) -> ModelConfig:
    """Accept a full :class:`Config` or a :class:`ModelConfig`."""
    if isinstance(config, Config):
        return config.model
    if isinstance(config, ModelConfig):
        return config
    raise TypeError(f"expected jax_assembly Config or ModelConfig, got {type(config).__name__}")


_STAGE_ONLY = ("contact_head", "contact_mlp", "contact_pool", "pair_match", "refine_iters", "refine_fraction", "refine_consensus",
               "refine_starts", "refine_greedy", "refine_prior", "refine_overlap",
               "object_pose")


def object_stage_config(config) -> ModelConfig:
    """The model of the object-pose stage of ``model.object_pose``: the same architecture with
    the first stage's own options (contact head, refinement, the object stage itself) at their
    defaults. Training it: the same model config with ``data.whole_object``."""
    cfg = model_config(config)
    defaults = ModelConfig()
    return dataclasses.replace(cfg, **{k: getattr(defaults, k) for k in _STAGE_ONLY})


def init_params(key, config):
    """Parameter pytree ``{"gen": {...}, "disc": {...}}``.

    ``gen`` holds everything the generator optimiser trains (encoder, ``G``
    projection when ``corr`` is on, pose heads, decoder); ``disc`` the discriminator (empty when
    ``model.adv`` is off). There is no normalisation state (see :mod:`jax_assembly.vn`).
    """
    cfg = model_config(config)
    if cfg.te_frame not in _TE_FRAMES:
        raise ValueError(f"unknown te_frame {cfg.te_frame!r}; expected one of {_TE_FRAMES}")
    if cfg.trans_context and (cfg.rot_head not in ("vn", "vn_svd") or cfg.head_trans != "vector"):
        raise ValueError(f"model.trans_context={cfg.trans_context} weights the equivariant translation vectors of a "
                         f"VN head: it needs rot_head='vn' or 'vn_svd' and head_trans='vector' (got rot_head="
                         f"{cfg.rot_head!r}, head_trans={cfg.head_trans!r})")
    if cfg.trans_context < 0:
        raise ValueError(f"model.trans_context must be >= 0, got {cfg.trans_context}")
    if cfg.fa_branches not in FA_BRANCHES:
        raise ValueError(f"unknown model.fa_branches {cfg.fa_branches!r}; expected one of {FA_BRANCHES}")
    if cfg.fa_branches == "hypotheses":
        clash = [name for name, on in (("encoder != 'fa'", cfg.encoder != "fa"), ("frame != 'pca'", cfg.frame != "pca"),
                                       ("corr", cfg.corr), ("te", cfg.te), ("trans_context", cfg.trans_context)) if on]
        if clash:
            raise ValueError("model.fa_branches='hypotheses' poses each branch of the frame-averaged encoder "
                             "(encoder='fa', frame='pca') on its own; it does not combine with " + ", ".join(clash))
    if cfg.corr_residual and not cfg.corr:
        raise ValueError("model.corr_residual=True adds the part correlation to F_i, but model.corr is False "
                         "(no correlation to add): set model.corr=True as well")
    if cfg.contact_head and (cfg.encoder != "fa" or cfg.fa_branches != "average"):
        raise ValueError("model.contact_head reads the point features of the frame-averaged encoder: it needs "
                         f"encoder='fa' and fa_branches='average' (got {cfg.encoder!r}, {cfg.fa_branches!r})")
    if cfg.contact_mlp and not cfg.contact_head:
        raise ValueError("model.contact_mlp is the width of the contact head's MLP: set model.contact_head=True")
    if cfg.pair_match and not cfg.contact_mlp:
        raise ValueError("model.pair_match reads the hidden features of the contact MLP: set model.contact_head=True "
                         f"and model.contact_mlp > 0 (got pair_match={cfg.pair_match}, contact_mlp={cfg.contact_mlp})")
    if cfg.pair_match < 0:
        raise ValueError(f"model.pair_match must be >= 0; got {cfg.pair_match}")
    if cfg.contact_pool and not cfg.contact_head:
        raise ValueError("model.contact_pool pools by the contact logits of model.contact_head: set "
                         "model.contact_head=True (and a loss.contact weight that trains it)")
    if cfg.refine_iters and not cfg.contact_head:
        raise ValueError("model.refine_iters aligns the parts' predicted contact points: it needs "
                         "model.contact_head=True (a model trained with loss.contact)")
    if cfg.refine_iters < 0 or not 0 < cfg.refine_fraction <= 1 or cfg.refine_starts < 0:
        raise ValueError(f"model.refine_iters and model.refine_starts must be >= 0 and model.refine_fraction in "
                         f"(0, 1]; got {cfg.refine_iters}, {cfg.refine_starts}, {cfg.refine_fraction}")
    if cfg.refine_greedy and cfg.refine_starts < 2:
        raise ValueError("model.refine_greedy builds the assembly by a search over start rotations: set "
                         f"model.refine_starts > 1 (got {cfg.refine_starts})")
    if cfg.refine_prior < 0:
        raise ValueError(f"model.refine_prior must be >= 0; got {cfg.refine_prior}")
    if cfg.refine_overlap < 0 or (cfg.refine_overlap and not cfg.refine_greedy):
        raise ValueError("model.refine_overlap penalises the greedy assembly's pairs: it needs model.refine_greedy=True "
                         f"and must be >= 0 (got {cfg.refine_overlap})")
    if cfg.part_context:
        clash = [name for name, on in (("encoder != 'fa'", cfg.encoder != "fa"),
                                       ("fa_branches != 'average'", cfg.fa_branches != "average"),
                                       ("te", cfg.te)) if on]
        if clash:
            raise ValueError("model.part_context lets the parts of an object see each other inside the frame-averaged "
                             "encoder (encoder='fa', fa_branches='average'); it does not combine with " + ", ".join(clash))
    ks = jax.random.split(key, 7)
    f = cfg.f
    gen = {"encoder": encoder_init(ks[0], cfg), "head": pose_head_init(ks[2], cfg)}
    if cfg.part_context:
        g = gen["encoder"]["to_F"]["w"].shape[0]  # the pooled branch feature's width
        gen["context"] = {"attn": context_init(ks[5], g, cfg.part_context, cfg.part_context_heads),
                          "film": film_init(ks[6], cfg.part_context, g)}
    if cfg.corr:
        gen["g_proj"] = g_proj_init(ks[1], f)
    if cfg.object_pose:
        gen["object"] = init_params(jax.random.fold_in(key, 1), object_stage_config(cfg))["gen"]
    if cfg.recon:
        gen["decoder"] = Decoder(tuple(cfg.recon_widths), cfg.recon_points).init(ks[3], jnp.zeros((f, 3)))["params"]
    disc = {}
    if cfg.adv:
        disc = Discriminator(tuple(cfg.disc_widths)).init(ks[4], jnp.zeros((8, 3)), jnp.ones((8,), bool))["params"]
    return {"gen": gen, "disc": disc}


def count_params(tree) -> int:
    return int(sum(x.size for x in jax.tree_util.tree_leaves(tree)))


def validate_inputs(parts, mask, allow_unbatched: bool = False):
    """Raise ``ValueError`` unless ``parts`` is ``[B, P, N, 3]`` with ``mask`` ``[B, P]`` (or, with
    ``allow_unbatched``, ``[P, N, 3]`` with ``mask`` ``[P]``); the messages name the shapes the
    caller used."""
    if allow_unbatched and parts.ndim == 3:
        if parts.shape[-1] != 3:
            raise ValueError(f"parts must be [P, N, 3] (or [B, P, N, 3]), got {list(parts.shape)}")
        if mask.shape != parts.shape[:1]:
            raise ValueError(f"mask must be [P] = {list(parts.shape[:1])} for unbatched parts "
                             f"{list(parts.shape)}, got {list(mask.shape)}")
        return
    if parts.ndim != 4 or parts.shape[-1] != 3:
        raise ValueError(f"parts must be [B, P, N, 3], got {list(parts.shape)}")
    if mask.shape != parts.shape[:2]:
        raise ValueError(f"mask must be [B, P] = {list(parts.shape[:2])}, got {list(mask.shape)}")


def encode_parts(gen, pts_BxPxNx3, cfg, encode_one=encoder_apply):
    """Encode every part -> ``(F, inv)`` ``[B, P, f, 3]`` (or whatever ``encode_one(params,
    pts_Nx3, cfg)`` returns for one part, with ``[B, P]`` in front of every output).

    By default all parts are encoded in one vmapped call (fastest). With
    ``cfg.encoder_chunk = c > 0`` the ``B * P`` parts are encoded ``c`` at a time in
    a ``lax.map`` whose body is rematerialised, so the backward pass holds one
    chunk's activations instead of the whole batch's (peak memory / ~B*P/c, for
    ~1.3x the time).
    """
    enc = jax.vmap(functools.partial(encode_one, cfg=cfg), in_axes=(None, 0))
    B, P = pts_BxPxNx3.shape[:2]
    n, c = B * P, cfg.encoder_chunk
    flat = pts_BxPxNx3.reshape((n,) + pts_BxPxNx3.shape[2:])
    if c <= 0 or c >= n:
        out = enc(gen["encoder"], flat)
    else:
        pad = (-n) % c
        if pad:
            flat = jnp.concatenate([flat, jnp.zeros((pad,) + flat.shape[1:], flat.dtype)])
        body = jax.checkpoint(lambda x: enc(gen["encoder"], x))
        out = jax.lax.map(body, flat.reshape((-1, c) + flat.shape[1:]))
        out = jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[2:])[:n], out)
    return jax.tree_util.tree_map(lambda x: x.reshape((B, P) + x.shape[1:]), out)


def placeholder_part(n: int):
    """A fixed, centred, anisotropic ``[n, 3]`` cloud of distinct points (a curve on an
    ellipsoid) that stands in for padded parts inside the network.

    Padded slots hold zeros; a part of coincident points makes every equivariant vector
    zero, and the gradients of norms and of the SVD at zero are NaN, which the mask that
    discards the slot's outputs cannot undo (``0 * NaN``). With this cloud every slot is a
    well-conditioned part; its outputs are still discarded.
    """
    a = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False) + 0.1
    pts = np.stack([0.3 * np.cos(a), 0.2 * np.sin(3 * a), 0.1 * np.cos(5 * a + 0.3) + 0.02 * np.sin(a)], -1)
    return jnp.asarray(pts - pts.mean(0), jnp.float32)


def translation_context(inv_BxPxfx3, mask_BxP):
    """``ctx [B, P, 2 f 3]``: each part's invariants next to the mean of the other valid parts'
    (its own again when it is alone); padded parts contribute nothing. Invariant, and
    unchanged by the order of the other parts."""
    s = inv_BxPxfx3.reshape(inv_BxPxfx3.shape[:2] + (-1,))
    return jnp.concatenate([s, mean_of_other_parts(s, mask_BxP)], axis=-1)


def forward(params, parts_BxPxNx3, mask_BxP, config, whole_BxNx3=None, refine=True):
    """Full forward pass. Returns a dict with

    ``rot`` ``[B, P, 3, 3]`` and ``trans`` ``[B, P, 3]`` (the pose of the raw input
    points: ``rot @ x + trans``), ``F``, ``inv``, ``H`` (``[B, P, f, 3]``) and
    ``centroid`` ``[B, P, 3]``. Padded parts get the identity pose (inside the network they
    are replaced by :func:`placeholder_part`, so no gradient is NaN).

    ``whole_BxNx3`` (optional, same ``N``): whole shapes encoded in the same
    encoder call as the parts (one compiled encoder instead of two); their
    equivariant features are returned as ``F_whole`` ``[B, f, 3]``.

    With ``model.refine_iters`` (and ``refine``, which training turns off) the poses are then
    refined by aligning the parts' predicted contact points (:mod:`jax_assembly.model.refine`);
    the network's own poses are also returned as ``rot_net`` / ``trans_net``. With
    ``model.object_pose`` (and ``refine``) the assembly is then moved as one by the object
    stage (:func:`object_pose`); the poses before it are ``rot_parts`` / ``trans_parts``.
    """
    cfg = model_config(config)
    validate_inputs(parts_BxPxNx3, mask_BxP)
    mask = mask_BxP.astype(bool)
    gen = params["gen"]
    centroid = jnp.mean(parts_BxPxNx3, axis=-2)
    centred = parts_BxPxNx3 - centroid[..., None, :]
    placeholder = placeholder_part(parts_BxPxNx3.shape[-2]).astype(centred.dtype)
    centred = jnp.where(mask[..., None, None], centred, placeholder)  # padded slots: see placeholder_part
    if cfg.fa_branches == "hypotheses":
        return _forward_hypotheses(gen, centred, centroid, mask, cfg)
    extra = {}
    if whole_BxNx3 is not None:
        whole = whole_BxNx3 - jnp.mean(whole_BxNx3, axis=-2, keepdims=True)
        F, inv = encode_parts(gen, jnp.concatenate([centred, whole[:, None]], axis=1), cfg)
        extra["F_whole"] = F[:, -1]
        F, inv = F[:, :-1], inv[:, :-1]
    elif cfg.part_context or cfg.contact_head:
        F, inv, contact = _encode_staged(gen, centred, mask, cfg)
        if contact is not None and contact.ndim == 4:                       # model.pair_match: logits, descriptors
            extra["pair_log_p"], extra["pair_logits"] = pair_match_logits(
                gen["encoder"]["contact"]["pair"], contact[..., 0], contact[..., 1:], mask)
            contact = contact[..., 0]
        if contact is not None:
            extra["contact_logits"] = contact
    else:
        F, inv = encode_parts(gen, centred, cfg)
    H = F
    if cfg.corr:
        # the paper's H_i = mean_j G_j F_i passes on only 4 vectors of F_i (see correlate);
        # the residual form adds them to F_i itself
        C = correlate(gen["g_proj"], F, inv, mask)
        H = F + C if cfg.corr_residual else C
    R, t_c = pose_head_apply(gen["head"], H, cfg, translation_context(inv, mask) if cfg.trans_context else None)
    # the heads pose the centred part: R (x - c) + t_c = R x + (t_c - R c)
    trans = t_c - jnp.einsum("bpij,bpj->bpi", R, centroid)
    R, trans = _mask_poses(R, trans, mask)
    if cfg.refine_iters and refine:
        extra.update(rot_net=R, trans_net=trans)
        R, trans = refine_poses(parts_BxPxNx3, mask, R, trans, extra["contact_logits"], cfg.refine_iters,
                                cfg.refine_fraction, cfg.refine_consensus, cfg.refine_starts, cfg.refine_greedy,
                                cfg.refine_prior, pair_logits_BxPxPxN=extra.get("pair_logits"),
                                overlap=cfg.refine_overlap)
    if cfg.object_pose and refine:
        extra.update(rot_parts=R, trans_parts=trans)
        R, trans = object_pose(gen["object"], parts_BxPxNx3, mask, R, trans, cfg)
    return {"rot": R, "trans": trans, "F": F, "inv": inv, "H": H, "centroid": centroid, **extra}


def object_pose(object_gen, parts_BxPxNx3, mask_BxP, R_BxPx3x3, trans_BxPx3, config):
    """The object-pose stage: the parts posed by ``(R, trans)`` form one cloud of ``P * N``
    points (a padded slot repeats a real part's posed points, round robin over the real
    parts), which the object model (``object_gen``, of :func:`object_stage_config`) poses as
    a single part; that pose ``(S, u)`` moves the whole assembly: ``(S R_i, S t_i + u)``.

    So the parts keep their relative poses and the object's orientation is read from all of
    them. The union is invariant to how the input parts were turned whenever the first
    stage's poses are, and the object model is equivariant, so the contract holds. Two-part
    objects with no padding give exactly the cloud the object model was trained on
    (``data.whole_object``: ``N`` points per piece); with padding the repeated parts make it
    denser than in training.
    """
    cfg = object_stage_config(config)
    B, P, N = parts_BxPxNx3.shape[:3]
    posed = jnp.einsum("bpij,bpnj->bpni", R_BxPx3x3, parts_BxPxNx3) + trans_BxPx3[:, :, None]
    mask = mask_BxP.astype(bool)
    # slot p takes the points of real slot order[p mod n] (order: the real slots first)
    order = jnp.argsort(~mask, axis=1, stable=True)
    n = jnp.maximum(jnp.sum(mask, axis=1, keepdims=True), 1)
    src = jnp.where(mask, jnp.arange(P)[None], jnp.take_along_axis(order, jnp.arange(P)[None] % n, axis=1))
    union = jnp.take_along_axis(posed, src[:, :, None, None], axis=1).reshape(B, 1, P * N, 3)
    out = forward({"gen": object_gen}, union, jnp.ones((B, 1), bool), cfg, refine=False)
    S, u = out["rot"][:, 0], out["trans"][:, 0]
    R = jnp.einsum("bij,bpjk->bpik", S, R_BxPx3x3)
    trans = jnp.einsum("bij,bpj->bpi", S, trans_BxPx3) + u[:, None]
    return _mask_poses(R, trans, mask)


def _encode_staged(gen, centred_BxPxNx3, mask_BxP, cfg):
    """The frame-averaged encoder in two stages: every part's pooled branch features
    (:func:`fa_pool`); with ``model.part_context`` the cross-part context of their branch
    means scales and shifts them (:mod:`jax_assembly.model.context`); then the read-outs ->
    ``(F, inv, contact)``: ``[B, P, f, 3]`` twice and the contact logits ``[B, P, N]`` (or
    ``None`` without ``model.contact_head``)."""
    g, frames, scale, contact = encode_parts(gen, centred_BxPxNx3, cfg, fa_pool)   # B x P x D x G, ...
    if cfg.part_context:
        z = context_apply(gen["context"]["attn"], jnp.mean(g, axis=2), mask_BxP, cfg.part_context_heads)
        g = film_apply(gen["context"]["film"], z, g)
    readout = functools.partial(fa_readout, gen["encoder"], cfg=cfg)
    F_d, inv_d, score_d = jax.vmap(jax.vmap(readout))(g, frames, scale)
    F, inv = jax.vmap(jax.vmap(fa_combine))(F_d, inv_d, score_d)
    return F, inv, contact


def _mask_poses(R, trans, mask):
    """Padded parts (``mask`` False; ``R [B, P, ..., 3, 3]``, ``trans [B, P, ..., 3]``) get the identity pose."""
    eye = jnp.broadcast_to(jnp.eye(3, dtype=R.dtype), R.shape)
    m = mask.reshape(mask.shape + (1,) * (R.ndim - 2 - mask.ndim))
    return jnp.where(m[..., None, None], R, eye), jnp.where(m[..., None], trans, 0.0)


def _forward_hypotheses(gen, centred_BxPxNx3, centroid_BxPx3, mask_BxP, cfg):
    """``model.fa_branches="hypotheses"``: the pose head on each of the D branches of
    :func:`~jax_assembly.model.encoder.fa_encoder_branches`, and the best-scored branch's pose.

    Also returns ``rot_hyp`` ``[B, P, D, 3, 3]``, ``trans_hyp`` ``[B, P, D, 3]`` and
    ``branch_logits`` ``[B, P, D]``. A rotation of a part rotates its hypotheses and permutes
    them with their scores, so the selected pose stays equivariant (ties aside: when the
    flips map a part onto itself, its branches agree up to those flips and any is a pose)."""
    B, P = centred_BxPxNx3.shape[:2]
    F_d, inv_d, logits = encode_parts(gen, centred_BxPxNx3, cfg, fa_encoder_branches)   # B x P x D x ...
    R_d, t_c = pose_head_apply(gen["head"], F_d, cfg)                           # B x P x D x 3 x 3, B x P x D x 3
    trans_d = t_c - jnp.einsum("bpdij,bpj->bpdi", R_d, centroid_BxPx3)
    R_d, trans_d = _mask_poses(R_d, trans_d, mask_BxP)
    best = jnp.argmax(logits, axis=-1)                                          # B x P
    pick = lambda x: jnp.take_along_axis(x, best.reshape(B, P, *(1,) * (x.ndim - 2)), axis=2)[:, :, 0]
    F, inv = pick(F_d), pick(inv_d)
    return {"rot": pick(R_d), "trans": pick(trans_d), "F": F, "inv": inv, "H": F, "centroid": centroid_BxPx3,
            "rot_hyp": R_d, "trans_hyp": trans_d, "branch_logits": logits}


@functools.partial(jit, static_argnames=("config",))
def _assemble_batched(params, parts, mask, config):
    out = forward(params, parts, mask, config)
    return out["rot"], out["trans"]


def assemble(params, parts, mask, config):
    """Predict every part's pose: ``(rotations [B, P, 3, 3], translations [B, P, 3])``.

    ``parts`` ``[B, P, N, 3]`` are raw points, each part in any pose (not
    pre-centred); ``mask`` ``[B, P]`` is True for real parts. Contract:
    ``rotations[b, p] @ x + translations[b, p]`` places every input point ``x``
    of part ``p`` in the assembled object's frame. Unbatched ``[P, N, 3]`` /
    ``[P]`` inputs give unbatched outputs. Jit-compiled (``config`` is static and
    hashable); works inside the caller's ``jax.jit`` and ``jax.vmap`` (on CPU, pass
    ``compiler_options=jax_assembly.compiler_options()`` to your ``jax.jit`` to keep the
    speed-up this function's own compilation gets, see :mod:`jax_assembly._jit`).
    Inference uses no statistics of other samples.

    Examples:
        >>> import jax, jax.numpy as jnp
        >>> import jax_assembly as ja
        >>> config = ja.presets.get("smoke")
        >>> params = ja.init_params(jax.random.PRNGKey(0), config)
        >>> parts = jax.random.normal(jax.random.PRNGKey(1), (3, 64, 3))  # 3 parts of 64 points
        >>> R, t = ja.assemble(params, parts, jnp.ones(3, bool), config)
        >>> R.shape, t.shape
        ((3, 3, 3), (3, 3))
    """
    parts = jnp.asarray(parts, jnp.float32)
    mask = jnp.asarray(mask, bool)
    cfg = model_config(config)
    validate_inputs(parts, mask, allow_unbatched=True)
    if parts.ndim == 3:
        R, t = _assemble_batched(params, parts[None], mask[None], cfg)
        return R[0], t[0]
    return _assemble_batched(params, parts, mask, cfg)


def decode(params, inv_xfx3, config):
    """Canonical reconstruction ``[..., recon_points, 3]`` from the invariant factor."""
    cfg = model_config(config)
    return Decoder(tuple(cfg.recon_widths), cfg.recon_points).apply({"params": params["gen"]["decoder"]}, inv_xfx3)


def encode_whole(params, pts_BxNx3, config):
    """Equivariant feature ``F*`` ``[B, f, 3]`` of whole (assembled) shapes, centred first."""
    cfg = model_config(config)
    centred = pts_BxNx3 - jnp.mean(pts_BxNx3, axis=-2, keepdims=True)
    enc = functools.partial(encoder_apply, cfg=cfg)
    F, _ = jax.vmap(enc, in_axes=(None, 0))(params["gen"]["encoder"], centred)
    return F


def discriminate(disc_params, pts_BxMx3, mask_BxM, config):
    """Discriminator score ``[B]`` of assembled point clouds."""
    cfg = model_config(config)
    return Discriminator(tuple(cfg.disc_widths)).apply({"params": disc_params}, pts_BxMx3, mask_BxM)
