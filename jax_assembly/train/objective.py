"""The training objective: run the model on a batch and sum the weighted loss terms.

:data:`GENERATOR_TERMS` names every term of the generator objective with the
:class:`~jax_assembly.config.LossConfig` field that weights it; a term whose weight is 0
(or whose module is off in the model config) is not computed at all. The terms themselves
are the pure functions of :mod:`jax_assembly.losses`.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from .. import losses
from ..config import SYMMETRY_POINTS, Config
from ..geometry import apply_pose
from ..model import decode, discriminate, forward

__all__ = ["GENERATOR_TERMS", "subsample_valid", "take_points", "generator_loss", "discriminator_loss"]

GENERATOR_TERMS = {
    # name: (LossConfig weight field, term(ctx) -> scalar); ctx holds the predictions and targets
    "rot": ("rot", lambda c: losses.rotation_loss(c["R"], c["R_gt"], c["mask"])),
    "trans": ("trans", lambda c: losses.translation_loss(c["t"], c["t_gt"], c["mask"])),
    "trans_dist": ("trans_dist", lambda c: losses.translation_distance_loss(c["t"], c["t_gt"], c["mask"])),
    "point": ("point", lambda c: losses.point_loss(c["pred_pts"], c["gt_pts"], c["mask"])),
    "recon": ("recon", lambda c: losses.reconstruction_loss(c["recon"](), c["gt_pts"], c["frame_mask"])),
    "embed": ("embed", lambda c: losses.embedding_loss(c["H"], c["F_whole"], c["frame_mask"], c["R_embed"])),
    "adv": ("adv", lambda c: losses.generator_adversarial_loss(c["score_fake"]())),
    "contact": ("contact", lambda c: losses.contact_loss(c["contact_logits"], c["contact_labels"](), c["mask"])),
}


def subsample_valid(key, mask_BxP, n_points, k):
    """Indices ``[B, k]`` of ``k`` distinct points drawn uniformly among the valid
    parts' points of each object (flattened ``P * N``), and their validity ``[B, k]``
    (False only when an object has fewer than ``k`` valid points)."""
    valid = jnp.repeat(mask_BxP, n_points, axis=1)                # B x (P*N)
    gumbel = jax.random.gumbel(key, valid.shape)
    vals, idx = jax.lax.top_k(jnp.where(valid, gumbel, -jnp.inf), k)
    return idx, jnp.isfinite(vals)


def take_points(pts_BxPxNx3, idx_Bxk):
    """The points ``[B, k, 3]`` at flattened ``P * N`` indices."""
    flat = pts_BxPxNx3.reshape(pts_BxPxNx3.shape[0], -1, 3)
    return jnp.take_along_axis(flat, idx_Bxk[..., None], axis=1)


def generator_loss(params, batch, key, config: Config, train: bool = True):
    """Weighted generator objective.

    ``params`` is the full ``{"gen", "disc"}`` tree (gradients are taken w.r.t.
    ``gen`` only by the caller); ``batch`` holds the :data:`jax_assembly.batch.BATCH_KEYS`
    (and optionally ``azimuth_free``). Returns ``(total, (terms, aux))`` where ``terms``
    maps term names to unweighted scalars and ``aux`` holds the predictions and the
    subsampled assembled shapes the discriminator step reuses. With ``model.norm="batch"``,
    ``train`` picks the batch statistics (``aux["stats"]``: the updated running averages) or the
    running ones (``params["stats"]``).

    With ``batch["pose_free"]`` (bool ``[B]``) the objects it marks are shapes with no canonical
    pose, stored under a random rotation: their predicted assembly is first turned as a whole to
    its best rotation onto the ground truth (:func:`jax_assembly.losses.best_rotation`), so the
    pose and point terms score the parts' relative placement; their reconstruction and embedding
    terms, which read the canonical frame itself, are masked out.
    """
    mcfg, w = config.model, config.loss
    pts, mask = batch["points"], batch["mask"].astype(bool)
    gt_pts = apply_pose(batch["rot"], batch["trans"], pts)
    n = pts.shape[2]
    k_te, k_adv = jax.random.split(key)
    k_sym = jax.random.fold_in(key, 2)
    on = {"recon": mcfg.recon, "embed": mcfg.te, "adv": mcfg.adv, "contact": mcfg.contact_head}
    weights = {name: getattr(w, field) for name, (field, _) in GENERATOR_TERMS.items() if on.get(name, True)}
    weights = {name: v for name, v in weights.items() if v}
    whole = None
    if "embed" in weights:
        # the GT-assembled whole shape, subsampled to the part point count
        idx, _ = subsample_valid(k_te, mask, n, n)
        whole = take_points(gt_pts, idx)
    out = forward(params, pts, mask, mcfg, whole_BxNx3=whole, refine=False, train=train)  # the network's own poses
    R, t = out["rot"], out["trans"]
    if "azimuth_free" in batch:
        R, t = losses.best_azimuth(R, t, batch["rot"], batch["trans"], mask, batch["azimuth_free"])
    if "pose_free" in batch:
        R, t = losses.best_rotation(R, t, batch["rot"], batch["trans"], mask, batch["pose_free"].astype(bool))
    if w.symmetric != "none":
        idx, valid = subsample_valid(k_sym, mask, n, min(SYMMETRY_POINTS, pts.shape[1] * n))
        R, t = losses.best_symmetry(R, t, batch["rot"], batch["trans"], take_points(gt_pts, idx), valid, mask,
                                    w.sym_tolerance, per_part=w.symmetric == "part", part_BxM=idx // n)
    pred_pts = apply_pose(R, t, pts)
    aux = {"rot": R, "trans": t}
    if "stats" in out:
        aux["stats"] = out["stats"]
    if mcfg.adv:
        idx, valid = subsample_valid(k_adv, mask, n, min(mcfg.disc_points, pts.shape[1] * n))
        fake, real = take_points(pred_pts, idx), take_points(gt_pts, idx)
        aux.update(fake=fake, real=real, valid=valid)
    # the parts whose canonical frame is meaningful (all, unless some objects are pose-free)
    frame_mask = mask & ~batch["pose_free"].astype(bool)[:, None] if "pose_free" in batch else mask
    ctx = {
        "R": R, "t": t, "R_gt": batch["rot"], "t_gt": batch["trans"], "mask": mask, "frame_mask": frame_mask,
        "pred_pts": pred_pts, "gt_pts": gt_pts, "H": out["H"], "F_whole": out.get("F_whole"),
        "R_embed": R if mcfg.te_frame == "assembled" else None,
        "contact_logits": out.get("contact_logits"),
        "contact_labels": lambda: losses.contact_labels(gt_pts, mask, w.contact_radius),
        "recon": lambda: decode(params, out["inv"], mcfg),
        "score_fake": lambda: discriminate(params["disc"], aux["fake"], aux["valid"], mcfg),
    }
    terms = {name: GENERATOR_TERMS[name][1](ctx) for name in weights}
    total = sum(weights[k] * terms[k] for k in terms)
    return total, (terms, aux)


def discriminator_loss(disc_params, fake_BxMx3, real_BxMx3, valid_BxM, config: Config):
    """``L_D = E|M(P')| + E|M(P) - 1|`` on (stop-gradient) assembled shapes."""
    mcfg = config.model
    s_fake = discriminate(disc_params, jax.lax.stop_gradient(fake_BxMx3), valid_BxM, mcfg)
    s_real = discriminate(disc_params, real_BxMx3, valid_BxM, mcfg)
    return losses.discriminator_adversarial_loss(s_fake, s_real)
