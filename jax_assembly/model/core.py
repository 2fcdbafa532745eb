"""The assembly network end to end, and the public ``init_params`` / ``assemble``.

One pipeline of stages, each a function that reads its own section of the model config
(:data:`jax_assembly.config.MODEL_SECTIONS`); :func:`forward` is their composition::

    encode       encoder (+ contact head)   parts -> F_i, inv_i (, contact logits)   .encoder
    pose         pose head                  F -> H_i -> R_i, t_i (the network's)     .correlation, .heads
    solve        geometric solve            R, t finished on the contact points      solve.icp (inference)
    object_pose  object stage               the assembly moved as one                (inference)

The paper's architecture and the CPU recipe are two encoder / pose-head choices of the same
pipeline (``model.encoder``, ``model.rot_head``, ``model.corr``, ...).
"""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from .. import geometry
from .._jit import jit
from ..config import MODEL_SECTIONS, Config, ModelConfig
from .correlation import correlate, g_proj_init
from .encoder import encode_part, encoder_apply, encoder_init
from .heads import Decoder, Discriminator, pose_head_apply, pose_head_init
from ..solve.icp import refine_poses
from .norm_state import encode_parts_batch_norm, init_stats, uses_batch_norm

__all__ = ["model_config", "object_stage_config", "init_params", "forward", "centre_parts", "encode", "pose", "solve", "moves_network_poses",
           "solve_settings", "register_parts", "object_pose", "assemble", "assemble_placement", "decode", "encode_whole", "discriminate", "count_params",
           "validate_inputs"]

_TE_FRAMES = ("input", "assembled")


def model_config(config) -> ModelConfig:
    """Accept a full :class:`Config` or a :class:`ModelConfig`."""
    if isinstance(config, Config):
        return config.model
    if isinstance(config, ModelConfig):
        return config
    raise TypeError(f"expected jax_assembly Config or ModelConfig, got {type(config).__name__}")


_FIRST_STAGE_ONLY = MODEL_SECTIONS["contact_head"] + MODEL_SECTIONS["solve"] + MODEL_SECTIONS["object"]


def object_stage_config(config) -> ModelConfig:
    """The model of the object-pose stage of ``model.object_pose``: the same architecture with
    the first stage's own sections (contact head, geometric solve, the object stage itself) at
    their defaults. Training it: the same model config with ``data.whole_object``."""
    cfg = model_config(config)
    defaults = ModelConfig()
    return dataclasses.replace(cfg, **{k: getattr(defaults, k) for k in _FIRST_STAGE_ONLY})


def _check_sections(cfg):
    """Refuse settings that do not combine, section by section."""
    # encoder
    if uses_batch_norm(cfg) and (cfg.encoder != "vn" or cfg.encoder_chunk):
        raise ValueError("model.norm='batch' batch-normalises the VN encoder over the whole batch: it needs "
                         f"encoder='vn' and encoder_chunk=0 (got {cfg.encoder!r}, {cfg.encoder_chunk})")
    if uses_batch_norm(cfg) and cfg.object_pose:
        raise ValueError("model.norm='batch' keeps running averages for the first stage only: the object stage "
                         "(model.object_pose) needs a stateless model.norm")
    # pose head
    if cfg.corr_residual and not cfg.corr:
        raise ValueError("model.corr_residual=True adds the part correlation to F_i, but model.corr is False "
                         "(no correlation to add): set model.corr=True as well")
    # contact head
    if cfg.contact_head and cfg.encoder != "fa":
        raise ValueError("model.contact_head reads the point features of the frame-averaged encoder: it needs "
                         f"encoder='fa' (got {cfg.encoder!r})")
    if cfg.contact_mlp and not cfg.contact_head:
        raise ValueError("model.contact_mlp is the width of the contact head's MLP: set model.contact_head=True")
    # geometric solve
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
    if cfg.refine_overlap < 0 or (cfg.refine_overlap and not (cfg.refine_greedy or cfg.refine_register)):
        raise ValueError("model.refine_overlap penalises the greedy assembly's or the registration's pairs: it needs "
                         f"model.refine_greedy=True or model.refine_register=True and must be >= 0 (got {cfg.refine_overlap})")
    if cfg.refine_register and not cfg.contact_head:
        raise ValueError("model.refine_register registers the parts on their predicted contact points: it needs "
                         "model.contact_head=True (a model trained with loss.contact)")
    if cfg.refine_register and (cfg.refine_iters or cfg.refine_starts or cfg.refine_greedy or cfg.refine_consensus):
        raise ValueError("model.refine_register replaces the ICP, its search and the greedy assembly: leave "
                         "model.refine_iters, refine_starts, refine_greedy and refine_consensus at their defaults")
    # training
    if cfg.te_frame not in _TE_FRAMES:
        raise ValueError(f"unknown te_frame {cfg.te_frame!r}; expected one of {_TE_FRAMES}")


def init_params(key, config):
    """Parameter pytree ``{"gen": {...}, "disc": {...}}``.

    ``gen`` holds everything the generator optimiser trains (encoder with its contact head,
    ``G`` projection when ``corr`` is on, pose head, decoder, the object stage's network);
    ``disc`` the discriminator (empty when ``model.adv`` is off). With ``model.norm="batch"``
    there is a third entry, ``stats``: the batch norms' running averages, which no optimiser
    trains (:mod:`jax_assembly.model.norm_state`); the other norms have no state.
    """
    cfg = model_config(config)
    _check_sections(cfg)
    ks = jax.random.split(key, 7)
    f = cfg.f
    gen = {"encoder": encoder_init(ks[0], cfg), "head": pose_head_init(ks[2], cfg)}
    if cfg.corr:
        gen["g_proj"] = g_proj_init(ks[1], f)
    if cfg.object_pose:
        gen["object"] = init_params(jax.random.fold_in(key, 1), object_stage_config(cfg))["gen"]
    if cfg.recon:
        gen["decoder"] = Decoder(tuple(cfg.recon_widths), cfg.recon_points).init(ks[3], jnp.zeros((f, 3)))["params"]
    disc = {}
    if cfg.adv:
        disc = Discriminator(tuple(cfg.disc_widths)).init(ks[4], jnp.zeros((8, 3)), jnp.ones((8,), bool))["params"]
    if uses_batch_norm(cfg):
        return {"gen": gen, "disc": disc, "stats": init_stats(cfg)}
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


def encode_parts(gen, pts_BxPxNx3, cfg, encode_one=encode_part):
    """Encode every part -> ``(F, inv, contact)``: ``[B, P, f, 3]`` twice and ``[B, P, N]`` or
    ``None`` (:func:`~jax_assembly.model.encoder.encode_part`; or whatever ``encode_one(params,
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


def centre_parts(parts_BxPxNx3, mask_BxP):
    """``(centred [B, P, N, 3], centroid [B, P, 3])``: every part moved to its point mean; padded
    slots hold :func:`placeholder_part` (see there)."""
    centroid = jnp.mean(parts_BxPxNx3, axis=-2)
    centred = parts_BxPxNx3 - centroid[..., None, :]
    placeholder = placeholder_part(parts_BxPxNx3.shape[-2]).astype(centred.dtype)
    return jnp.where(mask_BxP[..., None, None], centred, placeholder), centroid


def encode(gen, centred_BxPxNx3, cfg, whole_BxNx3=None, stats=None, mask_BxP=None, train=False):
    """The encoder stage (section ``encoder``, with ``contact_head``): the centred parts ->
    ``{"F", "inv"}`` ``[B, P, f, 3]``, with the contact head ``"contact_logits"`` ``[B, P, N]``.

    ``whole_BxNx3`` (optional, same ``N``; the translation embedding's assembled shapes) is
    centred and encoded in the same encoder call as the parts (one compiled encoder instead of
    two); its equivariant feature is ``"F_whole"`` ``[B, f, 3]``.

    With ``model.norm="batch"``, ``stats`` are the running averages (``params["stats"]``),
    ``mask_BxP`` the parts whose points enter the batch statistics (train mode), and ``train``
    picks batch statistics (the updated averages are returned as ``"stats"``) or the running ones."""
    B, P = centred_BxPxNx3.shape[:2]
    x = centred_BxPxNx3
    if whole_BxNx3 is not None:
        whole = whole_BxNx3 - jnp.mean(whole_BxNx3, axis=-2, keepdims=True)
        x = jnp.concatenate([x, whole[:, None]], axis=1)
    new_stats = None
    if uses_batch_norm(cfg):
        if stats is None:
            raise ValueError("model.norm='batch' reads its running averages from params['stats'] "
                             "(init_params makes them; a checkpoint of this config holds them)")
        valid = jnp.ones((B, P), bool) if mask_BxP is None else mask_BxP.astype(bool)
        valid = jnp.concatenate([valid, jnp.zeros((B, x.shape[1] - P), bool)], axis=1)  # whole shapes: no stats
        flat = lambda a: a.reshape((-1,) + a.shape[2:])
        F, inv, new_stats = encode_parts_batch_norm(gen["encoder"], stats, flat(x), flat(valid), cfg, train)
        F, inv, contact = F.reshape((B, -1) + F.shape[1:]), inv.reshape((B, -1) + inv.shape[1:]), None
    else:
        F, inv, contact = encode_parts(gen, x, cfg)
    out = {"F": F[:, :P], "inv": inv[:, :P]}
    if new_stats is not None and train:
        out["stats"] = new_stats
    if whole_BxNx3 is not None:
        out["F_whole"] = F[:, P]
    if contact is not None:
        out["contact_logits"] = contact[:, :P]
    return out


def pose(gen, F_BxPxfx3, inv_BxPxfx3, centroid_BxPx3, mask_BxP, cfg):
    """The pose head stage (section ``pose_head``): ``H_i`` (the paper's part correlation with
    ``model.corr``, else ``F_i``), then the head's pose of the centred part, turned into the pose
    of the raw input points -> ``{"H", "rot", "trans"}``; padded parts get the identity."""
    H = F_BxPxfx3
    if cfg.corr:
        # the paper's H_i = mean_j G_j F_i passes on only 4 vectors of F_i (see correlate);
        # the residual form adds them to F_i itself
        C = correlate(gen["g_proj"], F_BxPxfx3, inv_BxPxfx3, mask_BxP)
        H = F_BxPxfx3 + C if cfg.corr_residual else C
    R, t_c = pose_head_apply(gen["head"], H, cfg)
    # the heads pose the centred part: R (x - c) + t_c = R x + (t_c - R c)
    trans = t_c - jnp.einsum("bpij,bpj->bpi", R, centroid_BxPx3)
    R, trans = _mask_poses(R, trans, mask_BxP)
    return {"H": H, "rot": R, "trans": trans}


def solve_settings(config) -> dict:
    """The geometric solve's section (``model.refine_*``) as the keywords of
    :func:`~jax_assembly.solve.icp.refine_poses` (``refine_iters`` -> ``iters``, ...)."""
    cfg = model_config(config)
    return {name[len("refine_"):]: getattr(cfg, name) for name in MODEL_SECTIONS["solve"] if name != "refine_register"}


def moves_network_poses(config) -> bool:
    """Whether inference moves the network's poses further: the geometric solve
    (``model.refine_iters`` or ``model.refine_register``) or the object stage (``model.object_pose``).
    Their discrete choices may flip under a rounding, so tests hold such poses to the part-accuracy
    threshold."""
    cfg = model_config(config)
    return bool(cfg.refine_iters or cfg.refine_register or cfg.object_pose)


def solve(parts_BxPxNx3, mask_BxP, R_BxPx3x3, trans_BxPx3, contact_BxPxN, config):
    """The geometric solve (section ``solve``; inference only): the network's poses finished on
    the parts' predicted contact points, by ICP, the search over start rotations or the greedy
    pairwise assembly (:func:`~jax_assembly.solve.icp.refine_poses`), or with
    ``model.refine_register`` by :func:`register_parts` -> ``(rot, trans)``."""
    cfg = model_config(config)
    if cfg.refine_register:
        return register_parts(parts_BxPxNx3, mask_BxP, R_BxPx3x3, trans_BxPx3, contact_BxPxN, cfg)[:2]
    return refine_poses(parts_BxPxNx3, mask_BxP, R_BxPx3x3, trans_BxPx3, contact_BxPxN, **solve_settings(config))


REGISTER_SEED = 0
"""The key of :func:`register_parts`' seed draws (``jax.random.PRNGKey(REGISTER_SEED)``): fixed, so
one input gives one assembly."""


def register_parts(parts_BxPxNx3, mask_BxP, R_BxPx3x3, trans_BxPx3, contact_BxPxN, config):
    """``model.refine_register``: the parts' contact probabilities (the sigmoid of the contact
    logits) -> :func:`jax_assembly.solve.assemble_contacts` per sample (every pair registered on
    its contact points from seeded starts, the overlap factor ``model.refine_overlap``, the
    exclusive spanning tree from the largest part; no joint refinement, which measured worse on
    these hypotheses: docs/research/matching.md). Its poses are relative to the largest part's
    input frame; the network's pose of that part places the whole assembly, and a part the tree
    does not reach keeps the network's pose. Returns ``(rot [B, P, 3, 3], trans [B, P, 3], placed
    [B, P], score [B, P])``: ``placed``, the parts the tree reached (the anchor included; a part
    it did not reach matched no other well enough and kept the network's pose), ``score``, the
    summed score of each part's accepted pairs (:class:`jax_assembly.solve.Assembly`). The seed draws, the top-K candidates and the tree's
    choices are discontinuities (fixed by :data:`REGISTER_SEED`); the pairs are drawn by the parts'
    slots, so permuting the parts can change an assembly (within the solve's discrete choices)."""
    from ..solve import assemble_contacts
    cfg = model_config(config)
    mask = mask_BxP.astype(bool)
    prob = jax.nn.sigmoid(contact_BxPxN) * mask[..., None]
    key = jax.random.PRNGKey(REGISTER_SEED)
    fn = functools.partial(assemble_contacts, overlap=cfg.refine_overlap, exclusive=2.0, solve_iters=0)
    sol, _ = jax.vmap(lambda p, m, c: fn(p, m, c, key))(parts_BxPxNx3, mask, prob)
    B, P = mask.shape
    Ra = R_BxPx3x3[jnp.arange(B), sol.anchor]                                             # B x 3 x 3
    ta = trans_BxPx3[jnp.arange(B), sol.anchor]
    R = jnp.einsum("bij,bpjk->bpik", Ra, sol.rot)
    t = jnp.einsum("bij,bpj->bpi", Ra, sol.trans) + ta[:, None]
    reached = (sol.parent >= 0) | (jnp.arange(P)[None] == sol.anchor[:, None])
    use = reached & mask
    return (jnp.where(use[..., None, None], R, R_BxPx3x3), jnp.where(use[..., None], t, trans_BxPx3), use,
            jnp.where(mask, sol.score, 0.0))


def forward(params, parts_BxPxNx3, mask_BxP, config, whole_BxNx3=None, refine=True, train=False):
    """Full forward pass: the stages of the module docstring. Returns a dict with

    ``rot`` ``[B, P, 3, 3]`` and ``trans`` ``[B, P, 3]`` (the pose of the raw input
    points: ``rot @ x + trans``), ``F``, ``inv``, ``H`` (``[B, P, f, 3]``) and
    ``centroid`` ``[B, P, 3]``; with the contact head ``contact_logits`` ``[B, P, N]``, with
    ``whole_BxNx3`` ``F_whole`` (:func:`encode`). Padded parts get the identity pose (inside
    the network they are replaced by :func:`placeholder_part`, so no gradient is NaN).

    With ``model.refine_iters`` (and ``refine``, which training turns off) the geometric solve
    finishes the poses (:func:`solve`); the network's own poses are then also returned as
    ``rot_net`` / ``trans_net``; with ``model.refine_register`` also ``placed`` ``[B, P]`` and
    ``placement_score`` ``[B, P]`` (:func:`register_parts`). With ``model.object_pose`` (and ``refine``) the assembly is
    then moved as one by the object stage (:func:`object_pose`); the poses before it are
    ``rot_parts`` / ``trans_parts``.

    ``train`` (the training objective sets it) matters only with ``model.norm="batch"``: the
    batch norms then use the statistics of the batch's valid parts and return their updated
    running averages as ``stats``; otherwise (evaluation, inference) they use ``params["stats"]``.
    """
    cfg = model_config(config)
    validate_inputs(parts_BxPxNx3, mask_BxP)
    mask = mask_BxP.astype(bool)
    gen = params["gen"]
    centred, centroid = centre_parts(parts_BxPxNx3, mask)
    out = encode(gen, centred, cfg, whole_BxNx3, params.get("stats"), mask, train)
    out.update(pose(gen, out["F"], out["inv"], centroid, mask, cfg), centroid=centroid)
    if refine and (cfg.refine_iters or cfg.refine_register):
        out.update(rot_net=out["rot"], trans_net=out["trans"])
        if cfg.refine_register:
            out["rot"], out["trans"], out["placed"], out["placement_score"] = register_parts(
                parts_BxPxNx3, mask, out["rot"], out["trans"], out["contact_logits"], cfg)
        else:
            out["rot"], out["trans"] = solve(parts_BxPxNx3, mask, out["rot"], out["trans"], out["contact_logits"], cfg)
    if refine and cfg.object_pose:
        out.update(rot_parts=out["rot"], trans_parts=out["trans"])
        out["rot"], out["trans"] = object_pose(gen["object"], parts_BxPxNx3, mask, out["rot"], out["trans"], cfg)
    if refine and (cfg.refine_iters or cfg.refine_register or cfg.object_pose):
        # the solve composes many rotations (ICP rounds, pairs grown from pairs, the object's turn):
        # float32 products drift from orthonormal by ~1e-6; hand out the nearest rotations
        # (padded parts keep their exact identity)
        out["rot"] = jnp.where(mask[..., None, None], geometry.nearest_rotation(out["rot"]), out["rot"])
    return out


def object_pose(object_gen, parts_BxPxNx3, mask_BxP, R_BxPx3x3, trans_BxPx3, config):
    """The object stage (section ``object``; inference only): the parts posed by ``(R, trans)``
    form one cloud of ``P * N`` points (a padded slot repeats a real part's posed points, round
    robin over the real parts), which the object model (``object_gen``, of
    :func:`object_stage_config`) poses as a single part; that pose ``(S, u)`` moves the whole
    assembly: ``(S R_i, S t_i + u)``.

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


def _mask_poses(R, trans, mask):
    """Padded parts (``mask`` False; ``R [B, P, 3, 3]``, ``trans [B, P, 3]``) get the identity pose."""
    eye = jnp.broadcast_to(jnp.eye(3, dtype=R.dtype), R.shape)
    return jnp.where(mask[..., None, None], R, eye), jnp.where(mask[..., None], trans, 0.0)


@functools.partial(jit, static_argnames=("config",))
def _assemble_batched(params, parts, mask, config):
    out = forward(params, parts, mask, config)
    return out["rot"], out["trans"]


@functools.partial(jit, static_argnames=("config",))
def _placement_batched(params, parts, mask, config):
    out = forward(params, parts, mask, config)
    return out["rot"], out["trans"], out["placed"], out["placement_score"]


def assemble_placement(params, parts, mask, config):
    """:func:`assemble` with what the solve says about each part: ``(rot, trans, placed, score)``
    (``placed`` ``[B, P]`` bool, ``score`` ``[B, P]``; unbatched inputs give unbatched outputs),
    for a config whose solve reports them (``model.refine_register``: :func:`register_parts`);
    ``placed`` and ``score`` are ``None`` for any other config (its solve places every part)."""
    parts = jnp.asarray(parts, jnp.float32)
    mask = jnp.asarray(mask, bool)
    cfg = model_config(config)
    if not cfg.refine_register:
        R, t = assemble(params, parts, mask, config)
        return R, t, None, None
    validate_inputs(parts, mask, allow_unbatched=True)
    if parts.ndim == 3:
        return tuple(x[0] for x in _placement_batched(params, parts[None], mask[None], cfg))
    return _placement_batched(params, parts, mask, cfg)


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
    Inference uses no statistics of other samples (``model.norm="batch"`` uses the running
    averages stored in ``params["stats"]``).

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
    if uses_batch_norm(cfg):  # eval mode: the running averages
        return encode_parts_batch_norm(params["gen"]["encoder"], params["stats"], centred,
                                       jnp.ones(centred.shape[:1], bool), cfg, False)[0]
    enc = functools.partial(encoder_apply, cfg=cfg)
    F, _ = jax.vmap(enc, in_axes=(None, 0))(params["gen"]["encoder"], centred)
    return F


def discriminate(disc_params, pts_BxMx3, mask_BxM, config):
    """Discriminator score ``[B]`` of assembled point clouds."""
    cfg = model_config(config)
    return Discriminator(tuple(cfg.disc_widths)).apply({"params": disc_params}, pts_BxMx3, mask_BxM)
