"""Training loss terms (paper section 4.5) as pure functions of arrays.

Every term takes predictions and targets (and the part mask) and returns a scalar; none
runs the network. :mod:`jax_assembly.train.objective` runs the model and sums the weighted
terms of :data:`jax_assembly.train.objective.GENERATOR_TERMS`. Masked means are over the
valid parts of the whole batch.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from . import geometry as g

__all__ = ["rotation_loss", "translation_loss", "translation_distance_loss", "point_loss", "reconstruction_loss", "embedding_loss",
           "generator_adversarial_loss", "discriminator_adversarial_loss", "best_azimuth", "best_rotation",
           "contact_labels", "pair_contact_labels", "contact_loss",
           "SYMMETRY_TURNS", "SHARED_RADIUS", "shared_points", "turn_ratios", "self_symmetric", "best_symmetry"]


def rotation_loss(R_BxPx3x3, R_gt, mask_BxP):
    """Mean geodesic distance (radians) between predicted and ground-truth rotations."""
    return g.masked_mean(g.geodesic_distance(R_BxPx3x3, R_gt, eps=1e-6), mask_BxP)


def translation_loss(t_BxPx3, t_gt, mask_BxP):
    """Mean squared L2 distance between predicted and ground-truth translations."""
    return g.masked_mean(jnp.sum((t_BxPx3 - t_gt) ** 2, axis=-1), mask_BxP)


def translation_distance_loss(t_BxPx3, t_gt, mask_BxP, eps=1e-6):
    """Mean L2 distance (not squared) between predicted and ground-truth translations: its
    gradient keeps unit size as the error shrinks, like the geodesic rotation loss's."""
    return g.masked_mean(jnp.sqrt(jnp.sum((t_BxPx3 - t_gt) ** 2, axis=-1) + eps * eps), mask_BxP)


def point_loss(pred_BxPxNx3, gt_BxPxNx3, mask_BxP):
    """Mean per-part chamfer distance between the parts posed with the predicted and the
    ground-truth poses."""
    return g.masked_mean(g.chamfer_distance(pred_BxPxNx3, gt_BxPxNx3), mask_BxP)


def reconstruction_loss(recon_BxPxMx3, gt_BxPxNx3, mask_BxP):
    """Mean chamfer distance between each part's canonical reconstruction and the part in its
    assembled pose."""
    return g.masked_mean(g.chamfer_distance(recon_BxPxMx3, gt_BxPxNx3), mask_BxP)


def embedding_loss(H_BxPxfx3, F_whole_Bxfx3, mask_BxP, R_BxPx3x3=None):
    """Translation embedding: ``mean (sum_i H_i - F_whole)^2`` over the valid parts.

    With ``R`` (the predicted rotations) each ``H_i`` is first brought into the assembled
    frame (its rows ``v -> R_i v``, i.e. ``H_i R_i^T``); without, the ``H_i`` are summed in
    their own input frames, as the paper writes the loss.
    """
    H = H_BxPxfx3 if R_BxPx3x3 is None else jnp.einsum("bpfj,bpij->bpfi", H_BxPxfx3, R_BxPx3x3)
    sum_H = jnp.sum(H * mask_BxP[:, :, None, None], axis=1)
    return jnp.mean((sum_H - F_whole_Bxfx3) ** 2)


def contact_labels(gt_BxPxNx3, mask_BxP, radius):
    """``bool [B, P, N]``: the points of each valid part that lie within ``radius`` of a point
    of another valid part in the ground-truth assembly (``gt`` = the assembled points), i.e.
    the fracture surface as the sampled points show it. Parts are compared one at a time
    (``lax.map``), so memory is ``B x N x P x N``, not its square."""
    B, P, N, _ = gt_BxPxNx3.shape
    gt = jax.lax.stop_gradient(gt_BxPxNx3)
    flat = gt.reshape(B, P * N, 3)
    owner = jnp.repeat(jnp.arange(P), N)                                   # P*N
    valid = jnp.repeat(mask_BxP.astype(bool), N, axis=1)                   # B x P*N

    def one(p):
        return g.nearest_sq_dists(gt[:, p], flat, valid & (owner != p)[None]) < radius * radius   # B x N

    labels = jnp.moveaxis(jax.lax.map(one, jnp.arange(P)), 0, 1)           # B x P x N
    return labels & mask_BxP.astype(bool)[..., None]


def pair_contact_labels(gt_BxPxNx3, mask_BxP, radius):
    """``bool [B, P, P, N]``: ``[b, i, j, n]`` says whether point n of valid part i lies within
    ``radius`` of a point of valid part j (j != i) in the ground-truth assembly: which part each
    fracture point meets (:func:`contact_labels` is their ``any`` over j)."""
    B, P, N, _ = gt_BxPxNx3.shape
    gt = jax.lax.stop_gradient(gt_BxPxNx3)
    valid = mask_BxP.astype(bool)

    def one(j):                                                            # every part against part j
        return g.nearest_sq_dists(gt, gt[:, j][:, None]) < radius * radius  # B x P(i) x N

    labels = jnp.moveaxis(jax.lax.map(one, jnp.arange(P)), 0, 2)           # B x P(i) x P(j) x N
    pair = valid[:, :, None] & valid[:, None, :] & ~jnp.eye(P, dtype=bool)[None]
    return labels & pair[..., None]


def contact_loss(logits_BxPxN, labels_BxPxN, mask_BxP):
    """Class-balanced binary cross-entropy of the per-point contact logits: the mean of the
    loss over the contact points and the mean over the other points of the valid parts (so
    the few fracture points weigh as much as the rest)."""
    m = jnp.broadcast_to(mask_BxP.astype(bool)[..., None], logits_BxPxN.shape)
    pos = labels_BxPxN & m
    neg = ~labels_BxPxN & m
    l_pos = jax.nn.softplus(-logits_BxPxN)   # -log sigmoid(x)
    l_neg = jax.nn.softplus(logits_BxPxN)    # -log (1 - sigmoid(x))
    mean = lambda x, w: jnp.sum(jnp.where(w, x, 0.0)) / jnp.maximum(jnp.sum(w), 1)
    return 0.5 * (mean(l_pos, pos) + mean(l_neg, neg))


def generator_adversarial_loss(score_fake_B):
    """``L_G = E|M(P') - 1|``: the generator wants its assemblies scored as real."""
    return jnp.mean(jnp.abs(score_fake_B - 1.0))


def discriminator_adversarial_loss(score_fake_B, score_real_B):
    """``L_D = E|M(P')| + E|M(P) - 1|``."""
    return jnp.mean(jnp.abs(score_fake_B)) + jnp.mean(jnp.abs(score_real_B - 1.0))


def best_azimuth(R_BxPx3x3, t_BxPx3, R_gt, t_gt, mask_BxP, free_B):
    """For the objects flagged in ``free_B``, the predicted assembly turned as a whole about z
    by the angle that brings it closest to the ground truth; other objects unchanged.

    The angle maximises ``sum_i tr(R_gt,i^T Rz R_i) + t_gt,i . Rz t_i`` over the valid parts
    (the chordal distance of all poses at once), a 2-D Procrustes problem with the closed
    form ``atan2(M_yx - M_xy, M_xx + M_yy)`` for ``M = sum_i R_i R_gt,i^T + t_i t_gt,i^T``.
    The angle carries no gradient (at the optimum the objective's derivative in it is 0).
    """
    m = mask_BxP.astype(R_BxPx3x3.dtype)[..., None, None]
    M = jnp.sum((R_BxPx3x3 @ jnp.swapaxes(R_gt, -1, -2) + t_BxPx3[..., :, None] * t_gt[..., None, :]) * m, axis=1)
    M = jax.lax.stop_gradient(M)                                         # B x 3 x 3, M[a, b] = sum pred_a gt_b
    phi = jnp.arctan2(M[:, 0, 1] - M[:, 1, 0], M[:, 0, 0] + M[:, 1, 1])  # Rz(phi) pred closest to gt
    phi = jnp.where(free_B, phi, 0.0)
    c, s = jnp.cos(phi), jnp.sin(phi)
    z, o = jnp.zeros_like(c), jnp.ones_like(c)
    Rz = jnp.stack([jnp.stack([c, -s, z], -1), jnp.stack([s, c, z], -1), jnp.stack([z, z, o], -1)], -2)
    return Rz[:, None] @ R_BxPx3x3, jnp.einsum("bij,bpj->bpi", Rz, t_BxPx3)


def best_rotation(R_BxPx3x3, t_BxPx3, R_gt, t_gt, mask_BxP, free_B):
    """For the objects flagged in ``free_B``, the predicted assembly turned as a whole (about the
    object's origin) by the rotation that brings it closest to the ground truth; other objects
    unchanged. For shapes with no canonical pose, whose stored frame is a random rotation: what
    is left to compare is the parts' placement relative to each other.

    The rotation ``Q`` maximises ``sum_i tr(R_gt,i^T Q R_i) + t_gt,i . Q t_i`` over the valid parts
    (the chordal distance of all poses at once, as :func:`best_azimuth` about z only): the
    orthogonal Procrustes solution ``Q = nearest_rotation(M^T)`` for ``M = sum_i R_i R_gt,i^T +
    t_i t_gt,i^T``. ``Q`` carries no gradient (at the optimum the objective's derivative in it is 0).
    """
    m = mask_BxP.astype(R_BxPx3x3.dtype)[..., None, None]
    M = jnp.sum((R_BxPx3x3 @ jnp.swapaxes(R_gt, -1, -2) + t_BxPx3[..., :, None] * t_gt[..., None, :]) * m, axis=1)
    Q = g.nearest_rotation(jnp.swapaxes(jax.lax.stop_gradient(M), -1, -2))       # B x 3 x 3
    Q = jnp.where(free_B[:, None, None], Q, jnp.eye(3, dtype=Q.dtype))
    return Q[:, None] @ R_BxPx3x3, jnp.einsum("bij,bpj->bpi", Q, t_BxPx3)


def _turns():
    c = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]], np.float64)        # a quarter turn about z
    flip = np.diag([1.0, -1.0, -1.0])                                    # a half turn about x
    quarter = [np.linalg.matrix_power(c, k) for k in range(4)]
    return np.stack(quarter + [flip @ q for q in quarter]).astype(np.float32)


SYMMETRY_TURNS = _turns()
"""The candidate turns of :func:`best_symmetry`, ``[8, 3, 3]``: the quarter turns about z and
the same after a half turn about x (the symmetries a box, a table or a stool can have in the
canonical z-up frame); the identity first."""


SHARED_RADIUS = 2.0
"""A point of one part with a point of another part closer than this many median
nearest-neighbour spacings lies on their common cut face (see :func:`shared_points`)."""


def shared_points(whole_BxMx3, valid_BxM, part_BxM):
    """``[B, M]`` bool: the points of the assembled object that lie on a cut face, i.e. have a
    point of another part within :data:`SHARED_RADIUS` times the cloud's median
    nearest-neighbour distance. The cut is drawn at random, so these points are not part of
    the object's own (symmetric or not) surface."""
    d = g.pairwise_sq_dists(whole_BxMx3, whole_BxMx3)                     # B x M x M
    pair = valid_BxM[:, :, None] & valid_BxM[:, None, :]
    same = part_BxM[:, :, None] == part_BxM[:, None, :]
    eye = jnp.eye(d.shape[-1], dtype=bool)[None]
    nn = jnp.min(jnp.where(pair & ~eye, d, jnp.inf), axis=-1)           # own nearest neighbour
    h2 = jnp.nanmedian(jnp.where(valid_BxM & jnp.isfinite(nn), nn, jnp.nan), axis=-1)
    other = jnp.min(jnp.where(pair & ~same, d, jnp.inf), axis=-1)
    return valid_BxM & (other < SHARED_RADIUS**2 * h2[:, None])


def turn_ratios(turns_Gx3x3, whole_BxMx3, valid_BxM, part_BxM=None):
    """``[G, B]``: how far each turn (about the origin) moves each point cloud, in units of
    its own sampling floor. The cloud's even and odd points are two samplings of the same
    surface; the ratio is ``chamfer(g W_even, W_odd) / chamfer(W_even, W_odd)``, about 1 for
    a turn that maps the object onto itself and 1 for the identity. With ``part_BxM`` (each
    point's part index) the points on the cut faces between parts (:func:`shared_points`)
    are left out first: a symmetric object's parts are cut at random, so their cut faces do
    not share the object's symmetry."""
    if part_BxM is not None:
        valid_BxM = valid_BxM & ~shared_points(whole_BxMx3, valid_BxM, part_BxM)
    a, b = whole_BxMx3[:, 0::2], whole_BxMx3[:, 1::2]
    va, vb = valid_BxM[:, 0::2], valid_BxM[:, 1::2]
    floor = g.chamfer_distance(a, b, va, vb)
    turned = jax.lax.map(lambda turn: g.chamfer_distance(a @ turn.T, b, va, vb), jnp.asarray(turns_Gx3x3, a.dtype))
    return turned / jnp.maximum(floor, jnp.finfo(a.dtype).tiny)[None]


def self_symmetric(turns_Gx3x3, whole_BxMx3, valid_BxM, tolerance, part_BxM=None):
    """``[G, B]`` bool: which turns map each point cloud onto itself, as far as its sampling
    can tell: :func:`turn_ratios` ``<= tolerance``, i.e. turning the object moves its points
    no further than resampling them does. (An absolute chamfer threshold cannot work across
    objects: the sampling floor grows with the surface area, from ~0.001 for a bottle to
    ~0.003 for a box at 1024 points.) The identity always qualifies."""
    return turn_ratios(turns_Gx3x3, whole_BxMx3, valid_BxM, part_BxM) <= tolerance


def best_symmetry(R_BxPx3x3, t_BxPx3, R_gt, t_gt, whole_BxMx3, valid_BxM, mask_BxP, tolerance, per_part=True,
                  part_BxM=None):
    """The predicted poses turned by the inverse of the candidate turn ``g`` (about the
    origin, the object's centroid; one of :data:`SYMMETRY_TURNS`) that brings them closest
    to the ground truth, among the turns that map the GT-assembled object onto itself
    (:func:`self_symmetric` with ``tolerance``, on the whole object's GT points ``W``
    (``[B, M, 3]``, valid where ``valid_BxM``; ``part_BxM``, their parts, leaves the cut
    faces out). Such a turn makes every part's target
    ``(g R_gt, g t_gt)`` an equally good answer that no network can tell from the true one
    (the cut of a symmetric object is drawn in a uniformly random direction), so the pose
    losses stop asking for one of them. The identity always qualifies; an object without
    such a symmetry keeps its poses. ``per_part``: each part takes its own closest turn (a
    network whose parts see nothing of each other); otherwise one turn per object.

    "Closest" maximises ``tr(R^T g R_gt) + t . g t_gt`` (summed over the object's valid parts
    when ``per_part`` is False), the chordal distance as in :func:`best_azimuth`. The choice
    (an index) carries no gradient. Returns ``(g^T R, g^T t)``.
    """
    G = jnp.asarray(SYMMETRY_TURNS, R_BxPx3x3.dtype)
    ok_GxB = self_symmetric(G, whole_BxMx3, valid_BxM, tolerance, part_BxM)
    M = R_BxPx3x3 @ jnp.swapaxes(R_gt, -1, -2) + t_BxPx3[..., :, None] * t_gt[..., None, :]   # B x P x 3 x 3
    if not per_part:
        M = jnp.sum(M * mask_BxP.astype(M.dtype)[..., None, None], axis=1, keepdims=True)
    score_GxBxP = jnp.where(ok_GxB[:, :, None], jnp.einsum("gab,xpab->gxp", G, M), -jnp.inf)
    gT = jnp.swapaxes(G[jnp.argmax(score_GxBxP, axis=0)], -1, -2)       # B x (P or 1) x 3 x 3
    return gT @ R_BxPx3x3, (gT @ t_BxPx3[..., None])[..., 0]
