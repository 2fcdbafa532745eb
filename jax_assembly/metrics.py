"""Benchmark metrics, exactly as the Breaking Bad / shape-mating evaluations define them.

All functions take batched, padded inputs (``[B, P, ...]`` with ``mask_BxP``) and
return **per-object** values ``[B]`` (means over the object's valid parts), so
that callers can average over objects and split by category.

* ``gd``: geodesic distance ``arccos(clip((tr(R_pred^T R_gt) - 1) / 2))`` in radians.
* ``rmse_r`` / ``mae_r``: Euler angles (degrees, ``R = Rz Ry Rx``) of ``R_pred`` and
  ``R_gt`` each on its own, per-angle difference wrapped as ``min(|a - b|, 360 - |a - b|)``,
  root-mean-square / mean over the three angles per part.
* ``rmse_t`` / ``mae_t``: over xyz per part (reported x 1e-2 in tables).
* ``pa``: part accuracy, the fraction of valid parts whose input points posed with the
  predicted and with the GT pose have chamfer distance < ``pa_threshold`` (0.01).
* ``cd``: shape chamfer: all valid parts posed with the prediction vs. with the GT,
  nearest-neighbour squared distances between the two whole shapes in both
  directions, per point ``d1 + d2``, mean over each part's points, mean over the
  valid parts (divided by the true part count; reported x 1e-3).

Anchored metrics (``pa_anchored``, ``gd_anchored``, ``rmse_t_anchored``), the protocol of
later work on Breaking Bad: the largest part (largest RMS radius of its points about their
centroid) is the anchor; the whole predicted assembly is moved rigidly so that the anchor
sits exactly at its ground-truth pose, and the *other* valid parts are scored against their
ground truth. They measure how well the parts are placed relative to each other, which a
per-part model can get right even when the object's own symmetry (a surface of revolution
has no defined azimuth) makes its absolute pose unknowable. The paper's protocol stays the
main one; these are additional columns.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from . import geometry as g

__all__ = ["PA_THRESHOLD", "euler_deg_diff", "anchor_index", "anchored_poses", "part_correct", "object_metrics",
           "METRIC_NAMES"]

PA_THRESHOLD = 0.01
METRIC_NAMES = ("rmse_r", "mae_r", "gd", "rmse_t", "mae_t", "pa", "cd", "pa_anchored", "gd_anchored",
                "rmse_t_anchored")
_FAR = 1e4


def euler_deg_diff(R_pred, R_gt):
    """Per-angle absolute Euler differences in degrees, wrapped to [0, 180]: ``[..., 3]``."""
    a = jnp.degrees(g.matrix_to_euler(R_pred))
    b = jnp.degrees(g.matrix_to_euler(R_gt))
    d = jnp.abs(a - b)
    return jnp.minimum(d, 360.0 - d)


def _nearest_chunked(a_Mx3, b_Kx3, chunk=1024):
    """Nearest squared distance from every row of ``a`` to ``b``, ``chunk`` queries at a
    time so memory stays ``chunk x K`` (a whole 20-part object has 20k points)."""
    m = a_Mx3.shape[0]
    chunk = min(chunk, m)
    pad = (-m) % chunk
    a = jnp.concatenate([a_Mx3, jnp.zeros((pad, 3), a_Mx3.dtype)]) if pad else a_Mx3
    out = jax.lax.map(lambda q: g.nearest_sq_dists(q, b_Kx3), a.reshape(-1, chunk, 3))
    return out.reshape(-1)[:m]


def _per_object(x_BxP, mask_BxP):
    return g.masked_mean(x_BxP, mask_BxP, axis=-1)


def anchor_index(points_BxPxNx3, mask_BxP):
    """Index ``[B]`` of each object's anchor: its largest valid part
    (:func:`jax_assembly.geometry.largest_part`)."""
    return g.largest_part(points_BxPxNx3, mask_BxP)


def anchored_poses(rot_pred, trans_pred, rot_gt, trans_gt, anchor_B):
    """The predicted poses moved by the one rigid motion that puts the anchor part exactly at
    its ground-truth pose: ``(R_c R_i, R_c t_i + t_c)`` with ``R_c = R_gt,a R_pred,a^T`` and
    ``t_c = t_gt,a - R_c t_pred,a``."""
    take = lambda x: jnp.take_along_axis(x, anchor_B.reshape((-1,) + (1,) * (x.ndim - 1)), axis=1)[:, 0]
    Rc = take(rot_gt) @ jnp.swapaxes(take(rot_pred), -1, -2)                        # B x 3 x 3
    tc = take(trans_gt) - jnp.einsum("bij,bj->bi", Rc, take(trans_pred))
    return g.compose_poses(Rc[:, None], tc[:, None], rot_pred, trans_pred)


def _correct(posed_pred, posed_gt, pa_threshold):
    return (g.chamfer_distance(posed_pred, posed_gt) < pa_threshold).astype(jnp.float32)


def part_correct(points_BxPxNx3, rot_pred, trans_pred, rot_gt, trans_gt, pa_threshold=PA_THRESHOLD):
    """``[B, P]`` float: 1 where a part counts as placed for PA (its input points posed with the
    predicted and with the GT pose are within chamfer ``pa_threshold``), else 0; padded parts
    are not masked here (``object_metrics``' ``pa`` is the masked mean)."""
    return _correct(g.apply_pose(rot_pred, trans_pred, points_BxPxNx3), g.apply_pose(rot_gt, trans_gt, points_BxPxNx3),
                    pa_threshold)


def object_metrics(points_BxPxNx3, mask_BxP, rot_pred, trans_pred, rot_gt, trans_gt, pa_threshold=PA_THRESHOLD):
    """All metrics per object: dict of ``[B]`` float32 arrays (keys :data:`METRIC_NAMES`)."""
    mask = mask_BxP.astype(bool)
    ed = euler_deg_diff(rot_pred, rot_gt)                               # B x P x 3
    rmse_r = jnp.sqrt(jnp.mean(ed**2, axis=-1))
    mae_r = jnp.mean(ed, axis=-1)
    gd = g.geodesic_distance(rot_pred, rot_gt)
    dt = trans_pred - trans_gt
    rmse_t = jnp.sqrt(jnp.mean(dt**2, axis=-1))
    mae_t = jnp.mean(jnp.abs(dt), axis=-1)
    pred = g.apply_pose(rot_pred, trans_pred, points_BxPxNx3)                 # B x P x N x 3
    gt = g.apply_pose(rot_gt, trans_gt, points_BxPxNx3)
    correct = _correct(pred, gt, pa_threshold)
    # shape chamfer: padded parts pushed far away so they never match
    B, P, N, _ = pred.shape
    far = jnp.where(mask[:, :, None, None], 0.0, _FAR)
    pw = (pred + far).reshape(B, P * N, 3)
    gw = (gt - far).reshape(B, P * N, 3)
    def both(pg):
        p_, g_ = pg
        return _nearest_chunked(p_, g_) + _nearest_chunked(g_, p_)      # d1 + d2 per point

    shape_cd = jnp.mean(jax.lax.map(both, (pw, gw)).reshape(B, P, N), axis=-1)
    per_part = {"rmse_r": rmse_r, "mae_r": mae_r, "gd": gd, "rmse_t": rmse_t, "mae_t": mae_t,
                "pa": correct, "cd": shape_cd}
    out = {k: _per_object(v, mask) for k, v in per_part.items()}
    # anchored: the largest part at its GT pose, the other valid parts scored
    anchor = anchor_index(points_BxPxNx3, mask)
    Ra, ta = anchored_poses(rot_pred, trans_pred, rot_gt, trans_gt, anchor)
    others = mask & (jnp.arange(P)[None, :] != anchor[:, None])
    part_cd_a = g.chamfer_distance(g.apply_pose(Ra, ta, points_BxPxNx3), gt)
    anchored = {"pa_anchored": (part_cd_a < pa_threshold).astype(jnp.float32),
                "gd_anchored": g.geodesic_distance(Ra, rot_gt),
                "rmse_t_anchored": jnp.sqrt(jnp.mean((ta - trans_gt) ** 2, axis=-1))}
    out.update({k: _per_object(v, others) for k, v in anchored.items()})
    return out
