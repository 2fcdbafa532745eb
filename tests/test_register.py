"""Pairwise motions without matches (jax_assembly.solve.register) and the pipeline built on them
(solve.assemble_contacts): the seeds by hand, the trimmed ICP and the dense finish on a known
motion, a two-piece cut registered from its contact labels, the hypotheses equivariant to
uniformly random rotations of every input piece, padded slots ignored."""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jax_assembly import bench, metrics, solve
from jax_assembly import geometry as g
from jax_assembly.solve import register as rg


def _cut(P, N=256, seed=0):
    """The unit cube cut into ``P`` Voronoi pieces (``bench.cut_cloud``), every piece centred and
    turned uniformly at random: ``(input points, mask, rot, trans, contact labels)``, ``rot @ x +
    trans`` the assembled frame, the labels the points within ``solve.EPS`` of another piece."""
    x = bench.cut_cloud(P, N, seed=seed)
    rng = np.random.default_rng(seed + 100)
    pts, rot, trans = np.zeros_like(x), np.zeros((P, 3, 3), np.float32), np.zeros((P, 3), np.float32)
    for p in range(P):
        c = x[p].mean(0)
        Q = Rotation.random(random_state=rng).as_matrix()
        pts[p], rot[p], trans[p] = (x[p] - c) @ Q.T, Q.T, c
    pts, mask, rot, trans = jnp.asarray(pts), jnp.ones(P, bool), jnp.asarray(rot), jnp.asarray(trans)
    tm = solve.true_matches(pts, mask, rot, trans)
    contact = (jnp.sum(tm.weight, 1) > 0).astype(jnp.float32)
    return pts, mask, rot, trans, contact


def _right(pts, rot, trans, R_ij, t_ij, i, j):
    """Piece i posed by ``G_j M_ij`` lies within the PA threshold of its true place."""
    Rp, tp = g.compose_poses(rot[j], trans[j], R_ij, t_ij)
    pred = g.apply_pose(Rp, tp, pts[i])
    gt = g.apply_pose(rot[i], trans[i], pts[i])
    return float(g.chamfer_distance(pred, gt)) < metrics.PA_THRESHOLD


def test_seeds_put_the_anchor_on_its_partner_with_opposed_or_parallel_normals():
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=(2, 40, 3)), jnp.float32)
    w = jnp.ones((2, 40))
    ca = rg.candidate_frames(x[0], w[0], jax.random.PRNGKey(1), candidates=40)
    cb = rg.candidate_frames(x[1], w[1], jax.random.PRNGKey(2), candidates=40)
    for c in (ca, cb):   # unit normals, unit reference directions orthogonal to them
        np.testing.assert_allclose(np.linalg.norm(c[3], axis=-1), 1, atol=1e-5)
        np.testing.assert_allclose(np.linalg.norm(c[4], axis=-1), 1, atol=1e-5)
        np.testing.assert_allclose(np.sum(np.asarray(c[3]) * np.asarray(c[4]), -1), 0, atol=1e-5)
    anchors, turns = 3, 4
    R, t = rg._seeds(ca, cb, anchors, turns)
    R, t = np.asarray(R), np.asarray(t)
    assert R.shape == (anchors * 2 * turns, 3, 3)
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-5)
    np.testing.assert_allclose(np.linalg.det(R), 1, atol=1e-5)
    xa, na, xb, nb = (np.asarray(v) for v in (ca[2], ca[3], cb[2], cb[3]))
    for s in range(len(R)):
        # the seed's anchor pair (a, b): a lands on b, a's normal on -b's or +b's
        ra, rb = rg.anchor_pairs(40, anchors)
        a, b = ra[s // (2 * turns)], rb[s // (2 * turns)]
        np.testing.assert_allclose(R[s] @ xa[a] + t[s], xb[b], atol=1e-4)
        sign = -1.0 if (s // turns) % 2 == 0 else 1.0
        np.testing.assert_allclose(R[s] @ na[a], sign * nb[b], atol=1e-4)
    # the turns of one anchor pair differ by 2 pi / turns about b's normal
    a_turn = R[1] @ R[0].T
    angle = np.arccos(np.clip((np.trace(a_turn) - 1) / 2, -1, 1))
    np.testing.assert_allclose(angle, 2 * np.pi / turns, atol=1e-4)


@pytest.mark.parametrize("A", [1, 2, 4, 8, 12, 16, 32])
def test_anchor_pairs_are_an_involution_over_spread_ranks(A):
    ra, rb = rg.anchor_pairs(64, A)
    assert len(ra) == A and len(set(ra.tolist())) == A and ra.min() == 0 and ra.max() < 64
    pairs = set(zip(ra.tolist(), rb.tolist()))
    assert pairs == set(zip(rb.tolist(), ra.tolist()))        # (b, a) draws the pairs (a, b) does
    assert sorted(rb.tolist()) == sorted(ra.tolist())


def test_icp_and_dense_finish_recover_a_known_motion():
    """Two samplings of one wavy patch, the second moved by a known small motion: the trimmed
    ICP from the identity and then the dense finish bring it back (hand-made case)."""
    rng = np.random.default_rng(1)
    uv = rng.uniform(-0.3, 0.3, size=(300, 2))
    surf = np.concatenate([uv, 0.05 * np.sin(6 * uv[:, :1]) * np.cos(5 * uv[:, 1:])], 1).astype(np.float32)
    M = Rotation.from_rotvec([0.08, -0.05, 0.1]).as_matrix().astype(np.float32)
    shift = np.array([0.03, -0.02, 0.01], np.float32)
    a = surf[:64]
    b = surf @ M.T + shift                       # all 300 points of the patch, moved
    wa = jnp.ones(64)
    R, t, inl = rg._icp(jnp.eye(3), jnp.zeros(3), jnp.asarray(a), wa, jnp.asarray(b[:64]), wa, 10, 0.15, 0.05)
    np.testing.assert_allclose(np.asarray(R), M, atol=2e-3)
    np.testing.assert_allclose(np.asarray(t), shift, atol=2e-3)
    assert float(inl) == 128.0
    on = jnp.ones(300, bool)
    # finish from a perturbed start against the dense points of both sides
    R0 = jnp.asarray(Rotation.from_rotvec([0.02, 0.0, -0.02]).as_matrix(), jnp.float32) @ jnp.asarray(M)
    Rf, tf, inl_f = rg._finish(R0, jnp.asarray(shift), jnp.asarray(a), wa, jnp.asarray(surf), on, jnp.asarray(b[:64]), wa,
                               jnp.asarray(b), on, 4, 0.05, 0.02)
    np.testing.assert_allclose(np.asarray(Rf), M, atol=2e-3)
    np.testing.assert_allclose(np.asarray(tf), shift, atol=2e-3)
    assert float(inl_f) == 128.0


@functools.lru_cache(maxsize=None)
def _hyps(finish):
    fn = functools.partial(rg.contact_hypotheses, candidates=64, anchors=16, turns=8, overlap=2.0, finish=finish)
    return jax.jit(fn)


@pytest.mark.parametrize("finish", [0, 3])
def test_two_layers_are_registered_from_their_contact_labels(finish):
    pts, mask, rot, trans, contact, _ = _layers(2, N=1024, seed=4)
    h = _hyps(finish)(pts, mask, contact, jax.random.PRNGKey(0))
    assert float(h.score[0, 1, 0]) > 6
    assert _right(pts, rot, trans, h.rot[0, 1, 0], h.trans[0, 1, 0], 0, 1)
    # (1, 0) holds the inverse motion with the same score
    Ri, ti = g.invert_pose(h.rot[0, 1], h.trans[0, 1])
    np.testing.assert_allclose(np.asarray(h.rot[1, 0]), np.asarray(Ri), atol=1e-5)
    np.testing.assert_allclose(np.asarray(h.trans[1, 0]), np.asarray(ti), atol=1e-5)
    np.testing.assert_array_equal(np.asarray(h.score[1, 0]), np.asarray(h.score[0, 1]))


def test_hypotheses_move_with_uniformly_random_poses_of_the_inputs():
    """Posing every piece's input by its own Haar-random rotation and a shift changes each
    pair's motions ``M_ij`` into ``Q_j M_ij Q_i^T`` (with the shifts): the seeds are built from
    the points, so nothing but roundings differs. Held on the best hypothesis of every pair
    whose two best scores differ (where a rounding cannot swap them), to 1e-3 RMS on the points."""
    pts, mask, rot, trans, contact = _cut(3, seed=5)
    fn = _hyps(3)
    key = jax.random.PRNGKey(2)
    h = fn(pts, mask, contact, key)
    Q = g.random_rotation(jax.random.PRNGKey(11), (3,))
    s = jax.random.normal(jax.random.PRNGKey(12), (3, 3))
    moved = g.apply_pose(Q, s, pts)
    h2 = fn(moved, mask, contact, key)
    checked = 0
    for i in range(3):
        for j in range(3):
            if i == j or float(h.score[i, j, 0]) <= float(h.score[i, j, 1]) or float(h.score[i, j, 0]) < 6:
                continue
            # expected: x' = Q_i x + s_i; M'_ij = (Q_j, s_j) o M_ij o (Q_i, s_i)^-1
            Qi_inv, si_inv = g.invert_pose(Q[i], s[i])
            Re, te = g.compose_poses(*g.compose_poses(Q[j], s[j], h.rot[i, j, 0], h.trans[i, j, 0]), Qi_inv, si_inv)
            a = g.apply_pose(Re, te, moved[i])
            b = g.apply_pose(h2.rot[i, j, 0], h2.trans[i, j, 0], moved[i])
            assert float(jnp.sqrt(jnp.mean(jnp.sum((a - b) ** 2, -1)))) < 1e-3, (i, j)
            np.testing.assert_allclose(float(h2.score[i, j, 0]), float(h.score[i, j, 0]), rtol=1e-4)
            checked += 1
    assert checked >= 2


def test_permuting_the_pieces_permutes_the_hypotheses():
    """The anchors are fixed ranks paired by an involution, the candidates' jitter is one for
    every piece and the suppression compares both pieces: a pair registered the other way round
    gives the inverse motions, so the pieces' order does not matter (to float32 roundings; held on
    the pairs whose two best scores differ, where a rounding cannot swap them)."""
    pts, mask, rot, trans, contact = _cut(3, seed=5)
    fn = _hyps(3)
    key = jax.random.PRNGKey(2)
    h = fn(pts, mask, contact, key)
    perm = np.array([2, 0, 1])
    hp = fn(pts[perm], mask[perm], contact[perm], key)
    checked = 0
    for a in range(3):
        for b in range(3):
            i, j = perm[a], perm[b]
            if i == j or float(h.score[i, j, 0]) <= float(h.score[i, j, 1]) + 0.5 or float(h.score[i, j, 0]) < 6:
                continue
            x = pts[i]
            want = g.apply_pose(h.rot[i, j, 0], h.trans[i, j, 0], x)
            got = g.apply_pose(hp.rot[a, b, 0], hp.trans[a, b, 0], x)
            assert float(jnp.sqrt(jnp.mean(jnp.sum((want - got) ** 2, -1)))) < 1e-3, (i, j)
            np.testing.assert_allclose(float(hp.score[a, b, 0]), float(h.score[i, j, 0]), rtol=1e-4)
            checked += 1
    assert checked >= 2


def test_padded_slots_are_ignored():
    pts, mask, rot, trans, contact = _cut(3, seed=7)
    fn = _hyps(0)
    key = jax.random.PRNGKey(4)
    h = fn(pts, mask, contact, key)
    junk = jnp.concatenate([pts, 5.0 + jnp.zeros((2,) + pts.shape[1:])])
    hp = fn(junk, jnp.concatenate([mask, jnp.zeros(2, bool)]), jnp.concatenate([contact, jnp.ones((2, pts.shape[1]))]),
            key)
    assert float(jnp.max(hp.score[3:])) == 0 and float(jnp.max(hp.score[:, 3:])) == 0
    np.testing.assert_allclose(np.asarray(hp.score[:3, :3]), np.asarray(h.score), atol=1e-4)
    np.testing.assert_allclose(np.asarray(hp.rot[:3, :3]), np.asarray(h.rot), atol=1e-4)


def test_assemble_contacts_places_two_layers_beside_a_padded_slot():
    pts, mask, rot, trans, contact, _ = _layers(2, N=1024, seed=4)
    pts = jnp.concatenate([pts, jnp.zeros((1,) + pts.shape[1:])])
    mask = jnp.concatenate([mask, jnp.zeros(1, bool)])
    contact = jnp.concatenate([contact, jnp.zeros((1, contact.shape[1]))])
    rot = jnp.concatenate([rot, jnp.eye(3)[None]])
    trans = jnp.concatenate([trans, jnp.zeros((1, 3))])
    sol, hyps = jax.jit(functools.partial(solve.assemble_contacts, exclusive=2.0))(pts, mask, contact,
                                                                                   jax.random.PRNGKey(0))
    m = metrics.object_metrics(pts[None], mask[None], sol.rot[None], sol.trans[None], rot[None], trans[None])
    assert float(m["pa_anchored"][0]) == 1.0
    assert [bool(v) for v in sol.placed] == [True, True, False]
    assert float(jnp.max(hyps.score[2])) == 0


def _layers(P=3, N=384, seed=0):
    """A ball of radius 0.5 cut by ``P - 1`` copies of one wavy surface at equal heights into
    ``P`` layers, points on each layer's surface (half on its walls): every wall has the shape of
    every other, the "which of several similar walls" confusion built in. ``(input points, mask,
    rot, trans, contact labels, the height between cuts)``; the layers touch only their
    neighbours."""
    rng = np.random.default_rng(seed)
    levels = np.linspace(-0.5, 0.5, P + 1)[1:-1]
    wave = lambda x, y: 0.1 * np.sin(5 * x + 1) * np.cos(4 * y) + 0.08 * x * y
    layer = lambda v: np.sum(v[:, 2:3] > wave(v[:, :1], v[:, 1:2]) + levels[None], 1)
    x = np.zeros((P, N, 3), np.float32)
    labels = np.zeros((P, N), np.float32)
    for p in range(P):
        walls = [k for k in (p - 1, p) if 0 <= k < P - 1]
        pts, n_wall = [], N // 2 // len(walls)
        for k in walls:
            got = np.zeros((0, 3))
            while len(got) < n_wall:
                u = rng.uniform(-0.5, 0.5, (4000, 2))
                v = np.concatenate([u, levels[k] + wave(u[:, :1], u[:, 1:])], 1)
                got = np.concatenate([got, v[np.linalg.norm(v, axis=1) < 0.5]])
            pts.append(got[:n_wall])
        n_on = sum(len(q) for q in pts)
        got = np.zeros((0, 3))
        while len(got) < N - n_on:
            v = rng.normal(size=(4000, 3))
            v = 0.5 * v / np.linalg.norm(v, axis=1, keepdims=True)
            got = np.concatenate([got, v[layer(v) == p]])
        x[p] = np.concatenate(pts + [got[: N - n_on]])
        labels[p, :n_on] = 1
    pts, rot, trans = np.zeros_like(x), np.zeros((P, 3, 3), np.float32), np.zeros((P, 3), np.float32)
    for p in range(P):
        c = x[p].mean(0)
        Q = Rotation.random(random_state=rng).as_matrix()
        pts[p], rot[p], trans[p] = (x[p] - c) @ Q.T, Q.T, c
    return (jnp.asarray(pts), jnp.ones(P, bool), jnp.asarray(rot), jnp.asarray(trans), jnp.asarray(labels),
            float(levels[1] - levels[0]) if P > 2 else 0.0)


def test_the_exclusive_tree_lays_one_piece_per_wall():
    """Three layers; the pairwise hypotheses are the true motions of the two neighbour pairs and,
    for the bottom and top layers that do not touch, a better-scored wrong one: the bottom layer
    lifted by one layer's height, its wall laid exactly on the wall between the middle and top
    layers (hand-made). The plain tree takes it and misplaces the bottom layer; the exclusive tree
    sees that wall covered already and takes the true pair."""
    pts, mask, rot, trans, contact, gap = _layers(3, N=1024)
    assert int(g.largest_part(pts[None], mask[None])[0]) == 1       # the middle layer anchors
    rel = lambda Ri, ti, j: g.compose_poses(*g.invert_pose(rot[j], trans[j]), Ri, ti)
    R01, t01 = rel(rot[0], trans[0], 1)
    R21, t21 = rel(rot[2], trans[2], 1)
    R02, t02 = rel(rot[0], trans[0] + jnp.array([0.0, 0.0, gap]), 2)  # wrong: the bottom layer on the upper wall
    R = jnp.broadcast_to(jnp.eye(3), (3, 3, 2, 3, 3))
    t = jnp.zeros((3, 3, 2, 3))
    score = jnp.zeros((3, 3, 2))
    for (i, j, Ri, ti, s) in ((0, 1, R01, t01, 30.0), (2, 1, R21, t21, 40.0), (0, 2, R02, t02, 50.0)):
        R, t, score = R.at[i, j, 0].set(Ri), t.at[i, j, 0].set(ti), score.at[i, j, 0].set(s)
    # symmetric_hypotheses reads the pairs i < j: store (2, 1) as (1, 2)
    R12, t12 = g.invert_pose(R[2, 1, 0], t[2, 1, 0])
    R, t, score = R.at[1, 2, 0].set(R12), t.at[1, 2, 0].set(t12), score.at[1, 2, 0].set(40.0)
    hyps = solve.symmetric_hypotheses(R, t, score)
    pa = {}
    for ex in (0.0, 2.0):
        # the radius: the fixture's wall points lie about 0.05 apart
        sol = solve.global_solve(pts, mask, hyps, contact_PxN=contact, exclusive=ex, exclusive_radius=0.08, iters=0)
        m = metrics.object_metrics(pts[None], mask[None], sol.rot[None], sol.trans[None], rot[None], trans[None])
        pa[ex] = float(m["pa_anchored"][0])
        parent = [int(v) for v in sol.parent]
        if ex:
            assert parent == [1, -1, 1], parent
    assert pa[0.0] == 0.5 and pa[2.0] == 1.0, pa
