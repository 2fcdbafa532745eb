"""The pure loss terms on hand-computed cases (no network involved)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jax_assembly import geometry as g
from jax_assembly import losses


def _rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], np.float32)


def test_rotation_and_translation_terms_average_valid_parts_only():
    R = jnp.asarray(np.stack([_rz(0.3), _rz(1.1), _rz(2.0)])[None])      # 1 x 3 parts
    R_gt = jnp.broadcast_to(jnp.eye(3), R.shape)
    mask = jnp.array([[True, True, False]])
    assert float(losses.rotation_loss(R, R_gt, mask)) == pytest.approx((0.3 + 1.1) / 2, abs=1e-4)
    t = jnp.array([[[1.0, 0.0, 0.0], [0.0, 2.0, 0.0], [9.0, 9.0, 9.0]]])
    assert float(losses.translation_loss(t, jnp.zeros_like(t), mask)) == pytest.approx((1.0 + 4.0) / 2)
    assert float(losses.translation_distance_loss(t, jnp.zeros_like(t), mask)) == pytest.approx((1.0 + 2.0) / 2)
    # the distance term's gradient has unit size whatever the error's size
    for scale in (1.0, 1e-3):
        grad = jax.grad(lambda x: losses.translation_distance_loss(x, jnp.zeros_like(x), mask))(t * scale)
        np.testing.assert_allclose(np.linalg.norm(np.asarray(grad)[0, :2], axis=-1), [0.5, 0.5], rtol=1e-3)


def test_point_term_is_the_chamfer_of_posed_parts():
    pts = jnp.asarray(np.random.default_rng(0).normal(size=(1, 2, 16, 3)), jnp.float32)
    mask = jnp.array([[True, True]])
    assert float(losses.point_loss(pts, pts, mask)) == pytest.approx(0.0, abs=1e-6)
    # two points per part, shifted by 2 along z: every nearest squared distance is 4, both ways
    a = jnp.array([[[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]], [[0.0, 5.0, 0.0], [0.0, 6.0, 0.0]]]])
    b = a + jnp.array([0.0, 0.0, 2.0])
    assert float(losses.point_loss(a, b, mask)) == pytest.approx(8.0)
    assert float(losses.point_loss(a, b.at[:, 1].set(a[:, 1]), mask)) == pytest.approx(4.0)


def test_embedding_term_in_both_frames():
    key = jax.random.PRNGKey(0)
    H = jax.random.normal(key, (1, 2, 4, 3))
    R = g.random_rotation(jax.random.PRNGKey(1), (1, 2))
    mask = jnp.array([[True, True]])
    F_assembled = jnp.einsum("bpfj,bpij->bfi", H, R)                     # sum_i H_i R_i^T
    assert float(losses.embedding_loss(H, F_assembled, mask, R)) == pytest.approx(0.0, abs=1e-6)
    assert float(losses.embedding_loss(H, jnp.sum(H, 1), mask)) == pytest.approx(0.0, abs=1e-6)
    # a padded part does not enter the sum
    assert float(losses.embedding_loss(H, H[:, 0], jnp.array([[True, False]]))) == pytest.approx(0.0, abs=1e-6)
    # by hand: H_0 = (1, 0, 0), H_1 = (0, 2, 0), F = (1, 1, 1), one feature vector each
    H = jnp.array([[[[1.0, 0.0, 0.0]], [[0.0, 2.0, 0.0]]]])
    F = jnp.array([[[1.0, 1.0, 1.0]]])
    both, first = jnp.array([[True, True]]), jnp.array([[True, False]])
    # sum (1, 2, 0) - F = (0, 1, -1): mean of squares 2 / 3; part 0 alone: (0, -1, -1), 2 / 3
    assert float(losses.embedding_loss(H, F, both)) == pytest.approx(2 / 3, rel=1e-6)
    assert float(losses.embedding_loss(H, F + jnp.array([0.0, 0.0, 1.0]), first)) == pytest.approx(5 / 3, rel=1e-6)
    # with R_0 a quarter turn about z (x -> y) and R_1 = I: sum (0, 3, 0) - F = (-1, 2, -1): 6 / 3
    R = jnp.asarray(np.stack([_rz(np.pi / 2), np.eye(3, dtype=np.float32)])[None])
    assert float(losses.embedding_loss(H, F, both, R)) == pytest.approx(2.0, rel=1e-6)


def test_adversarial_terms():
    s_fake, s_real = jnp.array([0.0, 0.5]), jnp.array([1.0, 0.0])
    assert float(losses.generator_adversarial_loss(s_fake)) == pytest.approx((1.0 + 0.5) / 2)
    assert float(losses.discriminator_adversarial_loss(s_fake, s_real)) == pytest.approx(0.25 + 0.5)


def test_symmetry_turns_are_a_group_of_eight_rotations():
    G = losses.SYMMETRY_TURNS
    assert G.shape == (8, 3, 3)
    np.testing.assert_array_equal(G[0], np.eye(3))
    for a in G:
        np.testing.assert_allclose(a @ a.T, np.eye(3), atol=1e-6)
        assert np.linalg.det(a) == pytest.approx(1.0)
    flat = {tuple(np.rint(a).astype(int).ravel()) for a in G}
    assert len(flat) == 8
    assert {tuple(np.rint(a @ b).astype(int).ravel()) for a in G for b in G} == flat  # closed


def _symmetric_object(turn, seed=0, n=200):
    """A random point cloud made symmetric under ``turn`` (both copies), split into two
    parts by a tilted plane (neither part is symmetric by itself), with random GT poses."""
    from scipy.spatial.transform import Rotation
    rng = np.random.default_rng(seed)
    half = rng.normal(size=(n, 3)) * [0.5, 0.3, 0.2]
    if turn is None:  # a blob with a smaller one off to the side: no turn maps it onto itself
        obj = np.concatenate([half, 0.4 * half + [0.6, 0.25, 0.1]])
    else:  # the orbit of the points under the turn's powers
        copies, a = [half], turn
        while not np.allclose(a, np.eye(3)):
            copies.append(half @ a.T)
            a = a @ turn
        obj = np.concatenate(copies)
    obj -= obj.mean(0) if turn is None else 0.0
    side = obj @ np.array([0.3, 0.8, 0.5]) > 0.05
    parts = [obj[side], obj[~side]]
    R_gt = Rotation.random(2, random_state=seed).as_matrix().astype(np.float32)
    t_gt = np.stack([p.mean(0) for p in parts]).astype(np.float32)
    W = jnp.asarray(obj[None], jnp.float32)
    return W, jnp.asarray(R_gt[None]), jnp.asarray(t_gt[None])


@pytest.mark.parametrize("k", [1, 2, 3, 5, 6])
def test_best_symmetry_undoes_a_symmetric_turn_per_part(k):
    turn = losses.SYMMETRY_TURNS[k].astype(np.float64)
    W, R_gt, t_gt = _symmetric_object(turn, seed=k)
    valid, mask = jnp.ones(W.shape[:2], bool), jnp.ones((1, 2), bool)
    Gt = jnp.asarray(turn, jnp.float32)
    # part 0 predicted in the turned (equally valid) pose, part 1 right
    R = R_gt.at[0, 0].set(Gt @ R_gt[0, 0])
    t = t_gt.at[0, 0].set(Gt @ t_gt[0, 0])
    assert float(losses.rotation_loss(R, R_gt, mask)) > 0.7
    R2, t2 = losses.best_symmetry(R, t, R_gt, t_gt, W, valid, mask, tolerance=1.25)
    np.testing.assert_allclose(np.asarray(R2), np.asarray(R_gt), atol=1e-5)
    np.testing.assert_allclose(np.asarray(t2), np.asarray(t_gt), atol=1e-5)
    # one turn per object: both parts turned is undone, one part turned is not (half the
    # object would then be wrong either way)
    Rb, tb = jnp.einsum("ij,bpjk->bpik", Gt, R_gt), jnp.einsum("ij,bpj->bpi", Gt, t_gt)
    R3, t3 = losses.best_symmetry(Rb, tb, R_gt, t_gt, W, valid, mask, tolerance=1.25, per_part=False)
    np.testing.assert_allclose(np.asarray(R3), np.asarray(R_gt), atol=1e-5)
    R4, _ = losses.best_symmetry(R, t, R_gt, t_gt, W, valid, mask, tolerance=1.25, per_part=False)
    assert float(losses.rotation_loss(R4, R_gt, mask)) > 0.7


def test_best_symmetry_leaves_objects_without_the_symmetry_alone():
    from scipy.spatial.transform import Rotation
    turn = losses.SYMMETRY_TURNS[2].astype(np.float64)                       # half turn about z
    W, R_gt, t_gt = _symmetric_object(None, seed=3)                          # not symmetric
    valid, mask = jnp.ones(W.shape[:2], bool), jnp.ones((1, 2), bool)
    Gt = jnp.asarray(turn, jnp.float32)
    R, t = jnp.einsum("ij,bpjk->bpik", Gt, R_gt), jnp.einsum("ij,bpj->bpi", Gt, t_gt)
    R2, t2 = losses.best_symmetry(R, t, R_gt, t_gt, W, valid, mask, tolerance=1.25)
    np.testing.assert_allclose(np.asarray(R2), np.asarray(R), atol=1e-6)
    np.testing.assert_allclose(np.asarray(t2), np.asarray(t), atol=1e-6)
    # a symmetric object turned by a rotation that is no candidate: unchanged as well
    W, R_gt, t_gt = _symmetric_object(turn, seed=4)
    Q = jnp.asarray(Rotation.from_rotvec([0.4, -0.7, 0.2]).as_matrix(), jnp.float32)
    R = jnp.einsum("ij,bpjk->bpik", Q, R_gt)
    R2, _ = losses.best_symmetry(R, t_gt, R_gt, t_gt, W, valid, mask, tolerance=1.25)
    np.testing.assert_allclose(np.asarray(R2), np.asarray(R), atol=1e-6)


def test_best_symmetry_ignores_padded_points_and_parts():
    turn = losses.SYMMETRY_TURNS[2].astype(np.float64)
    W, R_gt, t_gt = _symmetric_object(turn, seed=7)
    Wp = jnp.concatenate([W, jnp.full((1, 50, 3), 3.0)], axis=1)            # padded points far away
    valid = jnp.arange(Wp.shape[1])[None] < W.shape[1]
    R_gt = jnp.concatenate([R_gt, jnp.eye(3)[None, None]], axis=1)           # a padded third part
    t_gt = jnp.concatenate([t_gt, jnp.zeros((1, 1, 3))], axis=1)
    mask = jnp.array([[True, True, False]])
    Gt = jnp.asarray(turn, jnp.float32)
    R, t = jnp.einsum("ij,bpjk->bpik", Gt, R_gt), jnp.einsum("ij,bpj->bpi", Gt, t_gt)
    R2, _ = losses.best_symmetry(R, t, R_gt, t_gt, Wp, valid, mask, tolerance=1.25, per_part=False)
    np.testing.assert_allclose(np.asarray(R2)[0, :2], np.asarray(R_gt)[0, :2], atol=1e-5)
    R3, _ = losses.best_symmetry(R, t, R_gt, t_gt, Wp, jnp.ones_like(valid), mask, tolerance=1.25)
    np.testing.assert_allclose(np.asarray(R3), np.asarray(R), atol=1e-6)   # with the padding counted: no symmetry


def _box_surface(rng, n, size, bump=False):
    # uniform on the surface of an axis-aligned box centred at the origin
    areas = np.array([size[1] * size[2], size[0] * size[2], size[0] * size[1]]).repeat(2)
    face = rng.choice(6, n, p=areas / areas.sum())
    p = (rng.random((n, 3)) - 0.5) * size
    ax, sign = face // 2, np.where(face % 2, 1.0, -1.0)
    p[np.arange(n), ax] = sign * size[ax] / 2
    if bump:
        s = size[0]  # a blob standing off one face, a tenth of the box's length out
        p[: n // 8] = rng.normal(size=(n // 8, 3)) * 0.04 * s + [0.6 * s, size[1] / 4, 0]
    return p



def test_self_symmetric_tells_turns_from_resampling():
    """The tolerance is relative to the cloud's own sampling floor, so one value works for a
    small and a large object: uniform samples of a box (D2-symmetric) accept the identity and
    the half turns about z, x and y at any scale, and refuse the quarter turns (its sides
    differ); a box with a bump on one side accepts only the identity. Checked against scipy's
    KD-tree chamfer for the floor."""
    from scipy.spatial import cKDTree
    rng = np.random.default_rng(0)
    G = losses.SYMMETRY_TURNS
    names = ["id", "z90", "z180", "z270", "x180", "x180.z90", "x180.z180", "x180.z270"]
    for scale in (0.3, 1.0):
        clouds = [_box_surface(rng, 1024, scale * np.array([1.0, 0.7, 0.4])), _box_surface(rng, 1024, scale * np.array([1.0, 0.7, 0.4]), True)]
        W = jnp.asarray(np.stack(clouds), jnp.float32)
        ok = np.asarray(losses.self_symmetric(G, W, jnp.ones(W.shape[:2], bool), 1.25))
        assert [n for n, o in zip(names, ok[:, 0]) if o] == ["id", "z180", "x180", "x180.z180"]
        assert [n for n, o in zip(names, ok[:, 1]) if o] == ["id"]
        for c, cloud in enumerate(clouds):  # the same decisions from scipy's KD-tree chamfer
            a, b = cloud[0::2], cloud[1::2]
            cd = lambda x, y: np.mean(cKDTree(y).query(x)[0] ** 2) + np.mean(cKDTree(x).query(y)[0] ** 2)
            want = [cd(a @ np.asarray(t, np.float64).T, b) <= 1.25 * cd(a, b) for t in G]
            np.testing.assert_array_equal(ok[:, c], want)


def test_cut_faces_are_left_out_of_the_symmetry():
    """A D2-symmetric box cut in two by an oblique plane, each part's points sampled on its
    share of the box surface and on the cut face (as the data does): the cut face is no
    symmetry of the box, so with all points the half turns look like other objects, and with
    the parts given, :func:`shared_points` finds the cut face (and little else) and the half
    turns qualify again."""
    rng = np.random.default_rng(3)
    size = np.array([1.0, 0.7, 0.4])
    nrm = np.array([0.3, 0.8, 0.5]) / np.linalg.norm([0.3, 0.8, 0.5])
    outer = _box_surface(rng, 1400, size)
    inside = (rng.random((6000, 3)) - 0.5) * size
    face = inside - (inside @ nrm - 0.05)[:, None] * nrm                  # onto the plane n.x = 0.05
    face = face[np.all(np.abs(face) <= size / 2, axis=1)][:600]
    side = outer @ nrm > 0.05
    parts = [np.concatenate([outer[side], face[:300]]), np.concatenate([outer[~side], face[300:]])]
    W = np.concatenate(parts)
    on_face = np.r_[np.zeros(side.sum()), np.ones(300), np.zeros((~side).sum()), np.ones(300)].astype(bool)
    pid = np.r_[np.zeros(len(parts[0])), np.ones(len(parts[1]))].astype(np.int32)
    perm = rng.permutation(len(W))                                        # no order to lean on
    W, on_face, pid = W[perm], on_face[perm], pid[perm]
    Wj, valid, pj = jnp.asarray(W[None], jnp.float32), jnp.ones((1, len(W)), bool), jnp.asarray(pid[None])
    shared = np.asarray(losses.shared_points(Wj, valid, pj))[0]
    assert shared[on_face].mean() > 0.85 and shared[~on_face].mean() < 0.1
    half_turns = [2, 4, 6]                                                # z180, x180, x180.z180
    with_faces = np.asarray(losses.self_symmetric(losses.SYMMETRY_TURNS, Wj, valid, 1.25))[:, 0]
    without = np.asarray(losses.self_symmetric(losses.SYMMETRY_TURNS, Wj, valid, 1.25, pj))[:, 0]
    assert not with_faces[half_turns].any()
    assert without[half_turns].all() and without[0] and not without[[1, 3, 5, 7]].any()
