import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jax_assembly import geometry as g


def _rots(seed, n):
    return np.asarray(g.random_rotation(jax.random.PRNGKey(seed), (n,)))


def test_random_rotation_is_orthonormal_and_proper():
    R = _rots(0, 256)
    eye = np.broadcast_to(np.eye(3), R.shape)
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), eye, atol=1e-5)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-5)


def test_random_rotation_is_haar():
    # Under the Haar measure the rotation angle theta has density (1 - cos theta) / pi,
    # so E[cos theta] = -1/2 and E[trace] = 0, and each entry has mean 0 and variance 1/3.
    # n = 100000 samples: the standard error of mean(trace) is 1/sqrt(n) ~ 0.0032,
    # so the tolerances below are ~6 standard errors.
    R = _rots(11, 100000)
    tr = np.trace(R, axis1=-2, axis2=-1)
    assert abs(tr.mean()) < 0.02
    np.testing.assert_allclose(R.mean(0), 0.0, atol=0.015)
    np.testing.assert_allclose((R**2).mean(0), 1.0 / 3.0, atol=0.01)
    # angle distribution: P(theta < pi/2) = (pi/2 - 1) / pi
    theta = np.arccos(np.clip((tr - 1) / 2, -1, 1))
    assert abs((theta < np.pi / 2).mean() - (np.pi / 2 - 1) / np.pi) < 0.01


def test_random_rotation_z_fixes_vertical_axis():
    R = np.asarray(g.random_rotation_z(jax.random.PRNGKey(0), (10,)))
    np.testing.assert_allclose(R @ np.array([0, 0, 1.0]), np.tile([0, 0, 1.0], (10, 1)), atol=1e-6)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-5)


def test_quaternion_matches_scipy_and_round_trips():
    R = _rots(2, 500)
    q = np.asarray(g.matrix_to_quaternion(R))
    q_sp = Rotation.from_matrix(R.astype(np.float64)).as_quat(scalar_first=True)
    q_sp = q_sp * np.sign(q_sp[:, :1])
    np.testing.assert_allclose(q, q_sp, atol=2e-5)
    np.testing.assert_allclose(np.asarray(g.quaternion_to_matrix(q)), R, atol=2e-5)
    np.testing.assert_allclose(
        np.asarray(g.quaternion_to_matrix(q_sp.astype(np.float32))), Rotation.from_quat(q_sp, scalar_first=True).as_matrix(), atol=1e-5
    )


def test_quaternion_near_180_degrees():
    # trace close to -1: the naive w-branch is unstable there
    axes = np.random.default_rng(0).normal(size=(50, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    R = Rotation.from_rotvec(axes * (np.pi - 1e-4)).as_matrix().astype(np.float32)
    R2 = np.asarray(g.quaternion_to_matrix(g.matrix_to_quaternion(R)))
    np.testing.assert_allclose(R2, R, atol=1e-5)


def test_euler_matches_scipy_zyx():
    R = _rots(3, 500)
    xyz = np.asarray(g.matrix_to_euler(R))
    zyx = Rotation.from_matrix(R.astype(np.float64)).as_euler("ZYX")
    np.testing.assert_allclose(xyz, zyx[:, ::-1], atol=1e-4)
    np.testing.assert_allclose(np.asarray(g.euler_to_matrix(xyz)), R, atol=1e-5)


def test_euler_hand_computed():
    # 90 degrees about z: (x, y, z) = (0, 0, pi/2)
    Rz = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]], np.float32)
    np.testing.assert_allclose(np.asarray(g.matrix_to_euler(Rz)), [0, 0, np.pi / 2], atol=1e-6)
    Rx = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], np.float32)
    np.testing.assert_allclose(np.asarray(g.matrix_to_euler(Rx)), [np.pi / 2, 0, 0], atol=1e-6)


def test_6d_gram_schmidt():
    rng = np.random.default_rng(0)
    x6 = rng.normal(size=(100, 6)).astype(np.float32)
    R = np.asarray(g.rotation_6d_to_matrix(x6))
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-5)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-5)
    # first column is the normalised first vector, second lies in span(a1, a2)
    a1 = x6[:, :3] / np.linalg.norm(x6[:, :3], axis=1, keepdims=True)
    np.testing.assert_allclose(R[:, :, 0], a1, atol=1e-6)
    n = np.cross(x6[:, :3], x6[:, 3:])
    np.testing.assert_allclose(np.einsum("bi,bi->b", R[:, :, 1], n), 0.0, atol=1e-4)
    # round trip on rotations
    Rr = _rots(4, 50)
    np.testing.assert_allclose(np.asarray(g.rotation_6d_to_matrix(g.matrix_to_rotation_6d(Rr))), Rr, atol=1e-5)


def test_gram_schmidt_equivariant():
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=(2, 20, 3)).astype(np.float32)
    Q = _rots(5, 20)
    lhs = np.asarray(g.gram_schmidt(np.einsum("bij,bj->bi", Q, a), np.einsum("bij,bj->bi", Q, b)))
    rhs = Q @ np.asarray(g.gram_schmidt(a, b))
    np.testing.assert_allclose(lhs, rhs, atol=1e-5)


def test_geodesic_matches_relative_angle():
    R1, R2 = _rots(6, 300), _rots(7, 300)
    d = np.asarray(g.geodesic_distance(R1, R2))
    rel = Rotation.from_matrix(np.swapaxes(R1, -1, -2).astype(np.float64) @ R2.astype(np.float64))
    np.testing.assert_allclose(d, rel.magnitude(), atol=2e-3)  # arccos is ill-conditioned near 0/pi
    mid = (d > 0.1) & (d < np.pi - 0.1)
    np.testing.assert_allclose(d[mid], rel.magnitude()[mid], atol=1e-5)
    # hand-computed: rotation by 0.7 rad about x
    Rx = Rotation.from_rotvec([0.7, 0, 0]).as_matrix().astype(np.float32)
    assert abs(float(g.geodesic_distance(np.eye(3, dtype=np.float32), Rx)) - 0.7) < 1e-5
    # gradient finite with eps, even at identical rotations
    gr = jax.grad(lambda r: g.geodesic_distance(r, R1[0], eps=1e-6))(jnp.asarray(R1[0]))
    assert np.all(np.isfinite(np.asarray(gr)))


def test_apply_and_invert_pose():
    rng = np.random.default_rng(2)
    R = _rots(8, 4)
    t = rng.normal(size=(4, 3)).astype(np.float32)
    pts = rng.normal(size=(4, 10, 3)).astype(np.float32)
    out = np.asarray(g.apply_pose(R, t, pts))
    ref = np.einsum("bij,bnj->bni", R, pts) + t[:, None]
    np.testing.assert_allclose(out, ref, atol=1e-5)
    Ri, ti = g.invert_pose(R, t)
    np.testing.assert_allclose(np.asarray(g.apply_pose(Ri, ti, out)), pts, atol=1e-5)
    Rc, tc = g.compose_poses(Ri, ti, R, t)
    np.testing.assert_allclose(np.asarray(Rc), np.broadcast_to(np.eye(3), (4, 3, 3)), atol=1e-5)
    np.testing.assert_allclose(np.asarray(tc), 0.0, atol=1e-5)


def _chamfer_np(a, b):
    d = ((a[:, None] - b[None]) ** 2).sum(-1)
    return d.min(1).mean() + d.min(0).mean()


def test_chamfer_matches_bruteforce_with_masks():
    rng = np.random.default_rng(3)
    a = rng.normal(size=(3, 40, 3)).astype(np.float32)
    b = rng.normal(size=(3, 30, 3)).astype(np.float32)
    ma = np.ones((3, 40), bool)
    mb = np.ones((3, 30), bool)
    ma[0, 25:] = False
    mb[1, 10:] = False
    mb[2, ::2] = False
    # masked-out points are far away garbage that must not matter
    a[~ma] = 1e3
    b[~mb] = -1e3
    out = np.asarray(g.chamfer_distance(a, b, ma, mb))
    ref = [_chamfer_np(a[i][ma[i]], b[i][mb[i]]) for i in range(3)]
    np.testing.assert_allclose(out, ref, rtol=1e-4, atol=1e-6)
    unmasked = np.asarray(g.chamfer_distance(a[:1, :25], b[:1]))
    np.testing.assert_allclose(unmasked, ref[:1], rtol=1e-4)


def test_chamfer_hand_computed():
    a = np.array([[0, 0, 0], [1, 0, 0]], np.float32)
    b = np.array([[0, 0, 0]], np.float32)
    # a->b: (0 + 1)/2 ; b->a: 0
    assert abs(float(g.chamfer_distance(a, b)) - 0.5) < 1e-7


def test_shape_errors_are_clear():
    with pytest.raises(ValueError, match=r"shape \[\.\.\., 3, 3\]"):
        g.geodesic_distance(np.zeros((3, 4)), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="points"):
        g.apply_pose(np.eye(3), np.zeros(3), np.zeros((5, 2)))


def test_jit_and_vmap():
    R = _rots(9, 8)
    f = jax.jit(jax.vmap(g.matrix_to_euler))
    np.testing.assert_allclose(np.asarray(f(R)), np.asarray(g.matrix_to_euler(R)), atol=1e-6)
    c = jax.jit(jax.vmap(g.chamfer_distance))(np.ones((2, 5, 3), np.float32), np.zeros((2, 4, 3), np.float32))
    np.testing.assert_allclose(np.asarray(c), 6.0, atol=1e-6)


def test_pose_helpers_and_masked_mean_accept_numpy_and_keep_float64():
    rng = np.random.default_rng(3)
    R = Rotation.random(2, random_state=4).as_matrix()
    t, pts = rng.normal(size=(2, 3)), rng.normal(size=(2, 5, 3))
    out = g.apply_pose(R, t, pts)
    assert isinstance(out, np.ndarray) and out.dtype == np.float64
    np.testing.assert_allclose(out, np.einsum("pij,pnj->pni", R, pts) + t[:, None], atol=1e-12)
    np.testing.assert_allclose(np.asarray(g.apply_pose(jnp.asarray(R), jnp.asarray(t), jnp.asarray(pts))), out,
                               atol=1e-5)
    Ri, ti = g.invert_pose(R, t)
    np.testing.assert_allclose(g.apply_pose(Ri, ti, out), pts, atol=1e-12)
    Rc, tc = g.compose_poses(Ri, ti, R, t)
    np.testing.assert_allclose(Rc, np.broadcast_to(np.eye(3), Rc.shape), atol=1e-12)
    np.testing.assert_allclose(tc, 0.0, atol=1e-12)
    x, mask = rng.normal(size=(2, 3, 4)), np.array([[True, False, True], [False, False, False]])
    want = np.array([x[0, [0, 2]].mean(), 0.0])
    np.testing.assert_allclose(g.masked_mean(x, mask, axis=(1, 2)), want, atol=1e-12)
    np.testing.assert_allclose(np.asarray(g.masked_mean(jnp.asarray(x), jnp.asarray(mask), axis=(1, 2))), want,
                               atol=1e-6)
    assert float(g.masked_mean(x, mask)) == pytest.approx(x[0, [0, 2]].mean())
