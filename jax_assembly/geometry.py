"""Rotations, poses and point-set distances.

Conventions used throughout the package:

* A point is a column vector; a pose ``(R, t)`` maps a point ``x`` to ``R @ x + t``.
  Point sets are stored as rows (``pts_Nx3``), so posing a set is
  ``pts_Nx3 @ R.T + t``; :func:`apply_pose` does exactly that.
* Rotation matrices are ``[..., 3, 3]`` float32, quaternions are scalar-first
  ``(w, x, y, z)``.
* Euler angles follow the Breaking Bad benchmark: ``R = Rz(z) @ Ry(y) @ Rx(x)``
  (scipy's intrinsic ``'ZYX'``), returned in the order ``(x, y, z)``.

Every function is pure, works on arbitrary leading batch axes and can be used
under ``jax.jit`` and ``jax.vmap``. :func:`apply_pose`, :func:`invert_pose`,
:func:`compose_poses` and :func:`masked_mean` also take plain numpy arrays and then compute
in numpy (float64 stays float64), so the data, export and rendering code share them.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "check_last_dims",
    "random_rotation",
    "random_rotation_z",
    "rotation_6d_to_matrix",
    "matrix_to_rotation_6d",
    "gram_schmidt",
    "nearest_rotation",
    "pca_frame",
    "SIGN_FLIPS",
    "quaternion_to_matrix",
    "matrix_to_quaternion",
    "matrix_to_euler",
    "euler_to_matrix",
    "geodesic_distance",
    "apply_pose",
    "masked_mean",
    "invert_pose",
    "compose_poses",
    "pairwise_sq_dists",
    "nearest_sq_dists",
    "chamfer_distance",
    "safe_norm",
]


def _xp(*arrays):
    """numpy when every argument is a numpy array (or scalar), else jax.numpy."""
    return np if all(isinstance(a, (np.ndarray, np.generic, float, int)) for a in arrays) else jnp


def check_last_dims(x, dims, name="input"):
    """Raise ``ValueError`` unless the trailing axes of ``x`` equal ``dims``."""
    dims = tuple(dims)
    shape = tuple(jnp.shape(x))
    if len(shape) < len(dims) or shape[len(shape) - len(dims):] != dims:
        want = "[..., " + ", ".join(str(d) for d in dims) + "]"
        raise ValueError(f"{name} must have shape {want}, got {list(shape)}")


def safe_norm(x, axis=-1, keepdims=False, eps=1e-12):
    """Euclidean norm whose gradient is finite at zero (``sqrt(|x|^2 + eps)``)."""
    return jnp.sqrt(jnp.sum(x * x, axis=axis, keepdims=keepdims) + eps)


def _normalize(v, eps=1e-12):
    return v / safe_norm(v, keepdims=True, eps=eps)


def quaternion_to_matrix(q_x4):
    """Scalar-first quaternion ``(w, x, y, z)`` -> rotation matrix; normalises ``q``."""
    check_last_dims(q_x4, (4,), "quaternion")
    q = _normalize(q_x4)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def matrix_to_quaternion(R_x3x3):
    """Rotation matrix -> unit quaternion ``(w, x, y, z)`` with ``w >= 0``.

    Uses the numerically stable branch (largest of ``w, x, y, z``) without
    Python control flow, so it is jit/vmap friendly.
    """
    check_last_dims(R_x3x3, (3, 3), "rotation")
    m = R_x3x3
    m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    # Four candidate (unnormalised) quaternions, each accurate when its
    # leading component is the largest.
    cands = jnp.stack(
        [
            jnp.stack([1 + m00 + m11 + m22, m21 - m12, m02 - m20, m10 - m01], -1),
            jnp.stack([m21 - m12, 1 + m00 - m11 - m22, m01 + m10, m02 + m20], -1),
            jnp.stack([m02 - m20, m01 + m10, 1 - m00 + m11 - m22, m12 + m21], -1),
            jnp.stack([m10 - m01, m02 + m20, m12 + m21, 1 - m00 - m11 + m22], -1),
        ],
        axis=-2,
    )
    diag = jnp.stack(
        [1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1
    )
    best = jnp.argmax(diag, axis=-1)
    q = jnp.take_along_axis(cands, best[..., None, None], axis=-2)[..., 0, :]
    q = _normalize(q)
    return jnp.where(q[..., :1] < 0, -q, q)


def random_rotation(key, shape=()):
    """Rotations drawn uniformly (Haar measure) from SO(3), shape ``shape + (3, 3)``.

    A standard normal 4-vector normalised to unit length is uniform on S^3, and
    the quaternion double cover maps that to the Haar measure on SO(3).
    """
    q = jax.random.normal(key, tuple(shape) + (4,), dtype=jnp.float32)
    return quaternion_to_matrix(q)


def random_rotation_z(key, shape=()):
    """Rotations about the vertical (z) axis with a uniform angle, ``shape + (3, 3)``."""
    a = jax.random.uniform(key, tuple(shape), minval=0.0, maxval=2 * jnp.pi)
    c, s = jnp.cos(a), jnp.sin(a)
    o, z = jnp.ones_like(a), jnp.zeros_like(a)
    return jnp.stack(
        [jnp.stack([c, -s, z], -1), jnp.stack([s, c, z], -1), jnp.stack([z, z, o], -1)], -2
    )


def gram_schmidt(a_x3, b_x3):
    """Orthonormal frame from two vectors: returns ``[..., 3, 3]`` whose columns are
    ``normalize(a)``, the normalised part of ``b`` orthogonal to it, and their cross product.

    Equivariant: ``gram_schmidt(Q a, Q b) == Q @ gram_schmidt(a, b)`` for ``Q`` in SO(3).
    """
    check_last_dims(a_x3, (3,), "a")
    check_last_dims(b_x3, (3,), "b")
    c1 = _normalize(a_x3)
    b = b_x3 - jnp.sum(c1 * b_x3, axis=-1, keepdims=True) * c1
    c2 = _normalize(b)
    c3 = jnp.cross(c1, c2)
    return jnp.stack([c1, c2, c3], axis=-1)


def nearest_rotation(M_x3x3):
    """The rotation closest to ``M`` in the Frobenius norm (special orthogonal Procrustes).

    With ``M = U S V^T``, returns ``U diag(1, 1, det(U V^T)) V^T``: the sign correction keeps
    the determinant at +1 even when ``M`` has rank 2, so three vectors lying in one plane
    still define a full rotation. Equivariant on both sides:
    ``nearest_rotation(Q @ M @ P) == Q @ nearest_rotation(M) @ P`` for rotations ``Q, P``.
    The gradient is finite while the singular values of ``M`` are distinct.

    Examples:
        >>> import jax.numpy as jnp
        >>> R = nearest_rotation(2.0 * jnp.eye(3) + 0.01)  # symmetric positive definite: the identity
        >>> bool(jnp.allclose(R, jnp.eye(3), atol=1e-5))
        True
    """
    check_last_dims(M_x3x3, (3, 3), "matrix")
    U, _, Vt = jnp.linalg.svd(M_x3x3, full_matrices=False)
    d = jnp.sign(jnp.linalg.det(U @ Vt))
    d = jnp.where(d == 0, 1.0, d)
    U = U.at[..., :, 2].multiply(d[..., None])
    return U @ Vt


SIGN_FLIPS = ((1.0, 1.0, 1.0), (1.0, -1.0, -1.0), (-1.0, 1.0, -1.0), (-1.0, -1.0, 1.0))
"""The four sign changes of a frame's axes that keep it right-handed (a group under products)."""


def pca_frame(pts_xNx3):
    """Principal axes of a centred point set: ``(E [..., 3, 3], eigenvalues [..., 3])``.

    The columns of ``E`` are the eigenvectors of the second-moment matrix ``pts^T pts / N``
    in increasing order of eigenvalue, with ``det E = +1``. Each axis is defined up to its
    sign, so ``E`` is unique up to ``E @ diag(s)`` for ``s`` in :data:`SIGN_FLIPS`: for a
    rotation ``Q``, ``pca_frame(pts @ Q.T)[0] == Q @ E @ diag(s)`` for one such ``s``
    (when the eigenvalues are distinct). No gradient flows through ``E`` (it is a
    function of the input data only).
    """
    check_last_dims(pts_xNx3, (3,), "points")
    pts = jax.lax.stop_gradient(pts_xNx3)
    C = jnp.einsum("...ni,...nj->...ij", pts, pts) / pts.shape[-2]
    w, E = jnp.linalg.eigh(C)
    E = E * jnp.sign(jnp.linalg.det(E))[..., None, None]
    return E, w


def rotation_6d_to_matrix(x6):
    """6D representation ``(a1, a2)`` -> rotation whose first two columns are
    the Gram-Schmidt orthonormalisation of ``a1 = x6[..., :3]`` and ``a2 = x6[..., 3:]``."""
    check_last_dims(x6, (6,), "6D rotation")
    return gram_schmidt(x6[..., :3], x6[..., 3:])


def matrix_to_rotation_6d(R_x3x3):
    """Inverse of :func:`rotation_6d_to_matrix` on rotations: the first two columns."""
    check_last_dims(R_x3x3, (3, 3), "rotation")
    return jnp.concatenate([R_x3x3[..., :, 0], R_x3x3[..., :, 1]], axis=-1)


def matrix_to_euler(R_x3x3):
    """Euler angles ``(x, y, z)`` in radians with ``R = Rz(z) @ Ry(y) @ Rx(x)``.

    Computed through the scalar-first quaternion exactly as the Breaking Bad
    benchmark does: ``x = atan2(2(q0 q1 + q2 q3), 1 - 2(q1^2 + q2^2))``,
    ``y = asin(clip(2(q0 q2 - q1 q3), -1, 1))``,
    ``z = atan2(2(q0 q3 + q1 q2), 1 - 2(q2^2 + q3^2))``.
    """
    q = matrix_to_quaternion(R_x3x3)
    q0, q1, q2, q3 = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    x = jnp.arctan2(2 * (q0 * q1 + q2 * q3), 1 - 2 * (q1 * q1 + q2 * q2))
    y = jnp.arcsin(jnp.clip(2 * (q0 * q2 - q1 * q3), -1.0, 1.0))
    z = jnp.arctan2(2 * (q0 * q3 + q1 * q2), 1 - 2 * (q2 * q2 + q3 * q3))
    return jnp.stack([x, y, z], axis=-1)


def euler_to_matrix(xyz_x3):
    """Inverse of :func:`matrix_to_euler`: ``Rz(z) @ Ry(y) @ Rx(x)``."""
    check_last_dims(xyz_x3, (3,), "euler angles")
    x, y, z = xyz_x3[..., 0], xyz_x3[..., 1], xyz_x3[..., 2]
    o, n = jnp.ones_like(x), jnp.zeros_like(x)

    def mat(rows):
        return jnp.stack([jnp.stack(r, -1) for r in rows], -2)

    rx = mat([[o, n, n], [n, jnp.cos(x), -jnp.sin(x)], [n, jnp.sin(x), jnp.cos(x)]])
    ry = mat([[jnp.cos(y), n, jnp.sin(y)], [n, o, n], [-jnp.sin(y), n, jnp.cos(y)]])
    rz = mat([[jnp.cos(z), -jnp.sin(z), n], [jnp.sin(z), jnp.cos(z), n], [n, n, o]])
    return rz @ ry @ rx


def geodesic_distance(R1_x3x3, R2_x3x3, eps=0.0):
    """Angle (radians) of the relative rotation: ``arccos((tr(R1^T R2) - 1) / 2)``.

    ``eps > 0`` clips the cosine to ``[-1 + eps, 1 - eps]`` so that the gradient
    stays finite (use it in losses); ``eps = 0`` is the exact metric.

    Examples:
        >>> import jax.numpy as jnp
        >>> c, s = jnp.cos(0.5), jnp.sin(0.5)
        >>> Rz = jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        >>> round(float(geodesic_distance(Rz, jnp.eye(3))), 4)
        0.5
    """
    check_last_dims(R1_x3x3, (3, 3), "R1")
    check_last_dims(R2_x3x3, (3, 3), "R2")
    tr = jnp.sum(R1_x3x3 * R2_x3x3, axis=(-2, -1))  # tr(R1^T R2)
    cos = jnp.clip((tr - 1.0) / 2.0, -1.0 + eps, 1.0 - eps)
    return jnp.arccos(cos)


def apply_pose(R_x3x3, t_x3, pts_xNx3):
    """Pose a point set: ``pts @ R^T + t`` (each row ``x`` becomes ``R x + t``).

    ``R`` is ``[..., 3, 3]``, ``t`` ``[..., 3]`` and ``pts`` ``[..., N, 3]`` with
    matching (broadcastable) leading axes.

    Examples:
        A quarter turn about z, then a shift along z:

        >>> import jax.numpy as jnp
        >>> Rz = jnp.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
        >>> apply_pose(Rz, jnp.array([0.0, 0.0, 2.0]), jnp.array([[1.0, 0.0, 0.0]])).tolist()
        [[0.0, 1.0, 2.0]]
    """
    check_last_dims(R_x3x3, (3, 3), "R")
    check_last_dims(t_x3, (3,), "t")
    check_last_dims(pts_xNx3, (3,), "points")
    xp = _xp(R_x3x3, t_x3, pts_xNx3)
    return xp.einsum("...ij,...nj->...ni", R_x3x3, pts_xNx3) + t_x3[..., None, :]


def invert_pose(R_x3x3, t_x3):
    """Inverse pose: ``(R^T, -R^T t)``."""
    xp = _xp(R_x3x3, t_x3)
    Rt = xp.swapaxes(R_x3x3, -1, -2)
    return Rt, -xp.einsum("...ij,...j->...i", Rt, t_x3)


def compose_poses(R1, t1, R2, t2):
    """Pose ``(R1, t1) o (R2, t2)``: first apply pose 2, then pose 1 (``R1 R2``, ``R1 t2 + t1``)."""
    xp = _xp(R1, t1, R2, t2)
    return xp.matmul(R1, R2), xp.einsum("...ij,...j->...i", R1, t2) + t1


def masked_mean(x, mask=None, axis=None):
    """Mean of ``x`` over ``axis`` (``None``: all axes) counting only entries where ``mask`` is
    True; ``mask`` broadcasts against ``x`` from the left (``[B, P]`` masks ``[B, P, ...]``).
    An empty selection gives 0, not NaN.

    Examples:
        >>> import numpy as np
        >>> masked_mean(np.array([[1.0, 3.0, 8.0]]), np.array([[True, True, False]]), axis=-1).tolist()
        [2.0]
    """
    xp = _xp(x) if mask is None else _xp(x, mask)
    if mask is None:
        return xp.mean(x, axis=axis)
    m = xp.reshape(mask, tuple(mask.shape) + (1,) * (x.ndim - mask.ndim)).astype(x.dtype)
    m = xp.broadcast_to(m, x.shape)
    return xp.sum(x * m, axis=axis) / xp.maximum(xp.sum(m, axis=axis), 1.0)


def part_sizes(points_BxPxNx3, mask_BxP):
    """``[B, P]``: every valid part's mean squared radius about its centroid (independent of its
    pose); -1 for padded slots."""
    c = jnp.mean(points_BxPxNx3, axis=-2, keepdims=True)
    r2 = jnp.mean(jnp.sum((points_BxPxNx3 - c) ** 2, axis=-1), axis=-1)            # B x P
    return jnp.where(mask_BxP, r2, -1.0)


def largest_part(points_BxPxNx3, mask_BxP):
    """Index ``[B]`` of every object's largest valid part: the largest RMS radius of its points
    about their centroid (independent of the part's pose; :func:`part_sizes`)."""
    return jnp.argmax(part_sizes(points_BxPxNx3, mask_BxP), axis=-1)


def pairwise_sq_dists(a_xNx3, b_xMx3):
    """Squared Euclidean distances ``[..., N, M]``, clamped at 0.

    Uses ``|a|^2 - 2 a.b + |b|^2`` (one matmul), so works for any trailing
    feature size, not only 3.
    """
    aa = jnp.sum(a_xNx3 * a_xNx3, axis=-1)[..., :, None]
    bb = jnp.sum(b_xMx3 * b_xMx3, axis=-1)[..., None, :]
    ab = jnp.einsum("...nd,...md->...nm", a_xNx3, b_xMx3)
    return jnp.maximum(aa - 2.0 * ab + bb, 0.0)


_FAR = 1e10


def nearest_sq_dists(a_xNx3, b_xMx3, mask_b_xM=None):
    """For every point of ``a``, the squared distance to its nearest *valid* point of ``b``."""
    d = pairwise_sq_dists(a_xNx3, b_xMx3)
    if mask_b_xM is not None:
        d = jnp.where(mask_b_xM[..., None, :], d, _FAR)
    return jnp.min(d, axis=-1)


def chamfer_distance(a_xNx3, b_xMx3, mask_a_xN=None, mask_b_xM=None):
    """Squared chamfer distance between point sets of (possibly padded) sizes.

    ``mean_{a valid} min_{b valid} |a - b|^2 + mean_{b valid} min_{a valid} |a - b|^2``.
    Masks are boolean ``[..., N]`` / ``[..., M]``; invalid points neither query nor
    match. Returns ``[...]``.
    """
    check_last_dims(a_xNx3, (3,), "a")
    check_last_dims(b_xMx3, (3,), "b")
    d = pairwise_sq_dists(a_xNx3, b_xMx3)
    if mask_a_xN is not None:
        d = jnp.where(mask_a_xN[..., :, None], d, _FAR)
    if mask_b_xM is not None:
        d = jnp.where(mask_b_xM[..., None, :], d, _FAR)
    a2b = jnp.min(d, axis=-1)
    b2a = jnp.min(d, axis=-2)
    return masked_mean(a2b, mask_a_xN, axis=-1) + masked_mean(b2a, mask_b_xM, axis=-1)
