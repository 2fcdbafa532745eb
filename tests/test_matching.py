"""Assembling pieces from point matches (jax_assembly.solve): hand-computed matches and
consensus, Kabsch against scipy, RANSAC under outliers, the global solve from exact and from
corrupted pairwise poses, and the pipeline's contract on a synthetic fracture (padding ignored,
every piece's pose equivariant to a uniformly random rotation of its input)."""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jax_assembly import geometry as g
from jax_assembly import metrics
from jax_assembly import solve
from jax_assembly.testing import float32_atol

EPS, TOL = 0.1, 0.12   # the layout below samples volumes at ~0.08 spacing: a match is within 0.1


def _layout(P=5, N=160, seed=0, shared=0.0):
    """A ball of radius 0.5 cut into ``P`` Voronoi cells, ``N`` points drawn uniformly in each cell's
    volume: the loader's sample format (every piece centred and turned uniformly at random; ``rot``,
    ``trans`` map it back). Cells are sized unequally, so the anchor is well defined. ``shared > 0``:
    a drawn point less than that much nearer to its own seed than to the next one belongs to both
    cells (the same point in two pieces: exact matches)."""
    rng = np.random.default_rng(seed)
    seeds = rng.normal(size=(P, 3)) * 0.25
    cells = [[] for _ in range(P)]
    while min(len(c) for c in cells) < N:
        x = rng.uniform(-0.5, 0.5, (4000, 3))
        x = x[np.linalg.norm(x, axis=1) < 0.5]
        d = np.linalg.norm(x[:, None] - seeds[None], axis=-1)
        order = np.argsort(d, axis=1)
        owner, second = order[:, 0], order[:, 1]
        both = np.take_along_axis(d, order[:, 1:2], 1)[:, 0] - np.take_along_axis(d, order[:, :1], 1)[:, 0] < shared
        for p in range(P):
            cells[p].extend(x[(owner == p) | (both & (second == p))][: N - len(cells[p])])
    pts = np.zeros((P, N, 3), np.float32)
    rot = np.zeros((P, 3, 3), np.float32)
    trans = np.zeros((P, 3), np.float32)
    for p in range(P):
        y = np.asarray(cells[p])
        c = y.mean(0)
        Q = Rotation.random(random_state=rng).as_matrix()
        pts[p], rot[p], trans[p] = (y - c) @ Q.T, Q.T, c
    return jnp.asarray(pts), jnp.ones(P, bool), jnp.asarray(rot), jnp.asarray(trans)


def _pad(pts, mask, rot, trans, extra, junk=0.0):
    P, N, _ = pts.shape
    return (jnp.concatenate([pts, jnp.full((extra, N, 3), junk, pts.dtype)]), jnp.concatenate([mask, jnp.zeros(extra, bool)]),
            jnp.concatenate([rot, jnp.broadcast_to(jnp.eye(3), (extra, 3, 3))]), jnp.concatenate([trans, jnp.zeros((extra, 3))]))


@functools.lru_cache(maxsize=None)
def _assemble():
    fn = functools.partial(solve.assemble, hypotheses=64, tol=TOL, keep=3)
    return jax.jit(lambda p, m, mm, k: fn(p, m, mm, k)[0])


_ransac = jax.jit(functools.partial(solve.ransac_pose, hypotheses=128, keep=3))
_solve = jax.jit(solve.global_solve)


@functools.lru_cache(maxsize=None)
def _true_fn(eps):
    return jax.jit(functools.partial(solve.true_matches, eps=eps))


def _true(pts, mask, rot, trans, eps=EPS):
    return _true_fn(eps)(pts, mask, rot, trans)


def _exact_layout():
    """:func:`_layout` with the points near a wall in both pieces, matched only to their copies
    (``eps`` 1e-4): every match exact, so that every right hypothesis is the same motion to float
    precision and no argmax among near-equal ones can flip."""
    pts, mask, rot, trans = _layout(P=5, N=160, seed=3, shared=0.15)
    return pts, mask, rot, trans, _true(pts, mask, rot, trans, eps=1e-4)


def _anchored_error(sol, rot, trans, pts, mask):
    """The largest displacement of any point between the solved assembly (anchored on its anchor's
    true pose) and the truth."""
    Ra, ta = metrics.anchored_poses(sol.rot[None], sol.trans[None], rot[None], trans[None], sol.anchor[None])
    d = jnp.linalg.norm(g.apply_pose(Ra[0], ta[0], pts) - g.apply_pose(rot, trans, pts), axis=-1)
    return float(jnp.max(jnp.where(mask[:, None], d, 0.0)))


# -- matches -------------------------------------------------------------------------------------


def test_true_matches_by_hand():
    """Two pieces on a line in the identity pose, eps 0.05: 0 at x=0 meets 1's point at 0.01,
    0's point at 1 meets 1's point at 1.02, the rest meets nothing."""
    a = jnp.array([[0.0, 0, 0], [1.0, 0, 0], [5.0, 0, 0]])
    b = jnp.array([[0.01, 0, 0], [3.0, 0, 0], [1.02, 0, 0]])
    m = solve.true_matches(jnp.stack([a, b]), jnp.ones(2, bool), jnp.broadcast_to(jnp.eye(3), (2, 3, 3)),
                        jnp.zeros((2, 3)), eps=0.05)
    np.testing.assert_array_equal(np.asarray(m.weight), [[[0, 0, 0], [1, 1, 0]], [[1, 0, 1], [0, 0, 0]]])
    np.testing.assert_array_equal(np.asarray(m.dst)[0, 1, :2], [0, 2])
    np.testing.assert_array_equal(np.asarray(m.dst)[1, 0, [0, 2]], [0, 1])
    np.testing.assert_array_equal(np.asarray(m.src)[0, 1], [0, 1, 2])


def test_true_matches_are_symmetric_pose_invariant_and_ignore_padding():
    pts, mask, rot, trans = _layout(P=5, N=160, seed=1)
    m = _true(pts, mask, rot, trans)
    w, dst = np.asarray(m.weight) > 0, np.asarray(m.dst)
    i, j, n = np.nonzero(w)
    assert len(i) > 200 and not w[np.arange(5), np.arange(5)].any()
    assert w[j, i, dst[i, j, n]].all()                       # the partner has a partner back in i
    # other input rotations (the ground truth moved with them): the same matches
    Q = np.asarray(g.random_rotation(jax.random.PRNGKey(3), (5,)))
    m2 = _true(jnp.einsum("pij,pnj->pni", Q, pts), mask, rot @ jnp.swapaxes(Q, -1, -2), trans)
    np.testing.assert_array_equal(np.asarray(m2.weight), np.asarray(m.weight))
    np.testing.assert_array_equal(np.asarray(m2.dst)[w], dst[w])
    # a padded slot whose points sit on piece 0 in the assembled frame: no match to or from it
    pp, pm, pr, pt = _pad(pts, mask, rot, trans, 1)
    pp = pp.at[5].set(g.apply_pose(rot[0], trans[0], pts[0]))
    m3 = _true(pp, pm, pr, pt)
    assert not np.asarray(m3.weight)[5].any() and not np.asarray(m3.weight)[:, 5].any()
    np.testing.assert_array_equal(np.asarray(m3.weight)[:5, :5], np.asarray(m.weight))
    # a budget of 6 matches per pair: 6 true ones where the pair has that many
    m4 = jax.jit(functools.partial(solve.true_matches, eps=EPS, count=6))(pts, mask, rot, trans, key=jax.random.PRNGKey(0))
    kept = np.asarray(m4.weight).sum(-1)
    np.testing.assert_array_equal(kept, np.minimum(w.sum(-1), 6))
    ok = np.asarray(m4.weight) > 0
    ii, jj, kk = np.nonzero(ok)
    np.testing.assert_array_equal(np.asarray(m4.dst)[ok], dst[ii, jj, np.asarray(m4.src)[ii, jj, kk]])


def test_corrupted_and_spurious_matches():
    """Three pieces on a line, 0 and 1 touching, 2 far off: corrupting every match moves only the
    real matches' partners (weights kept); spurious matches fill exactly the valid pairs that have
    none (0-2, 1-2, not the padded slot), the consistent ones with the points of i nearest to one."""
    a = jnp.array([[0.0, 0, 0], [1.0, 0, 0], [5.0, 0, 0], [6.0, 0, 0]])
    pts = jnp.stack([a, a + jnp.array([0.01, 0, 0]), a + 100.0, a])
    mask = jnp.array([True, True, True, False])
    m = _true(pts, mask, jnp.broadcast_to(jnp.eye(3), (4, 3, 3)), jnp.zeros((4, 3)), eps=0.05)
    np.testing.assert_array_equal(np.asarray(m.weight).sum(-1), [[0, 4, 0, 0], [4, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 0]])
    c = jax.jit(solve.corrupt_matches, static_argnums=(1, 2))(m, 1.0, 4, jax.random.PRNGKey(0))
    np.testing.assert_array_equal(np.asarray(c.weight), np.asarray(m.weight))
    np.testing.assert_array_equal(np.asarray(c.src), np.asarray(m.src))
    assert (np.asarray(c.dst)[0, 1] != np.asarray(m.dst)[0, 1]).any()        # 4 draws of 4 points
    np.testing.assert_array_equal(np.asarray(c.dst)[0, 2], np.asarray(m.dst)[0, 2])
    for consistent in (False, True):
        sp = jax.jit(solve.spurious_matches, static_argnums=(3, 5))(m, pts, mask, 2, jax.random.PRNGKey(1), consistent)
        np.testing.assert_array_equal(np.asarray(sp.weight).sum(-1),
                                      [[0, 4, 2, 0], [4, 0, 2, 0], [2, 2, 0, 0], [0, 0, 0, 0]])
        np.testing.assert_array_equal(np.asarray(sp.weight)[:2, :2], np.asarray(m.weight)[:2, :2])
    # consistent: a patch (the 2 points of i nearest to one of its points) laid on j
    src = np.sort(np.asarray(sp.src)[0, 2, :2])
    assert tuple(src) in {(0, 1), (1, 2), (2, 3)}


# -- pairwise poses ------------------------------------------------------------------------------


def test_kabsch_recovers_a_haar_random_motion_and_matches_scipy():
    """The re-fit inside the RANSAC (solve.rigid_fit) on exact matches recovers a Haar-random
    motion; on noisy weighted matches it is scipy's weighted ``align_vectors`` of the centred sets."""
    rng = np.random.default_rng(0)
    Qs = np.asarray(g.random_rotation(jax.random.PRNGKey(0), (4,)))
    for Q in Qs:
        src = rng.normal(size=(80, 3)).astype(np.float32)
        t = rng.normal(size=3).astype(np.float32)
        dst = src @ Q.T + t
        R, tt, score, inl = _ransac(jnp.asarray(src), jnp.asarray(dst), jnp.ones(80), jax.random.PRNGKey(1), tol=0.05)
        np.testing.assert_allclose(np.asarray(R[0]), Q, atol=1e-5)
        np.testing.assert_allclose(np.asarray(tt[0]), t, atol=1e-5)
        assert float(inl[0]) == 80 and float(score[0]) == pytest.approx(80, abs=1e-3)
        w = rng.uniform(0.2, 1.0, 80)
        noisy = dst + 0.03 * rng.normal(size=dst.shape)
        R, tt = solve.rigid_fit(jnp.asarray(src), jnp.asarray(noisy, jnp.float32), jnp.asarray(w, jnp.float32))
        cs, cd = np.average(src, 0, weights=w), np.average(noisy, 0, weights=w)
        ref, _ = Rotation.align_vectors(noisy - cd, src - cs, weights=w)
        np.testing.assert_allclose(np.asarray(R), ref.as_matrix(), atol=1e-4)
        np.testing.assert_allclose(np.asarray(tt), cd - ref.as_matrix() @ cs, atol=1e-4)


def test_ransac_consensus_by_hand():
    """Four matches agree on a shift by (1, 0, 0), two do not: the best hypothesis is the shift,
    with the MSAC score and the inlier weight of exactly those four; the two others' weight
    (zero) does not count, and neither does a match of weight 0 that the shift would fit."""
    src = jnp.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [2, 2, 2], [-1, 3, 0], [5, 5, 5]])
    dst = src.at[:4].add(jnp.array([1.0, 0, 0])).at[4:6].set(jnp.array([[9.0, 0, 0], [0, 9, 0]]))
    dst = dst.at[6].set(src[6] + jnp.array([1.0, 0, 0]))
    w = jnp.array([1.0, 1, 1, 1, 1, 1, 0])
    pad = lambda x: jnp.concatenate([x, jnp.zeros((80 - 7,) + x.shape[1:])])   # 73 matches of weight 0
    R, t, score, inl = _ransac(pad(src), pad(dst), pad(w), jax.random.PRNGKey(0), tol=0.1)
    np.testing.assert_allclose(np.asarray(R[0]), np.eye(3), atol=1e-5)
    np.testing.assert_allclose(np.asarray(t[0]), [1, 0, 0], atol=1e-5)
    assert float(inl[0]) == 4 and float(score[0]) == pytest.approx(4.0, abs=1e-4)
    assert np.all(np.asarray(score[1:]) < 4.0)                  # the others kept are distinct and worse


@pytest.mark.parametrize("fraction", [0.5, 0.7])
def test_ransac_recovers_the_pose_with_outliers(fraction):
    """80 matches, ``fraction`` of them pointing at random points, the rest exact: 128 hypotheses
    find the motion (at 70 % an all-inlier triplet has odds 2.7 % a draw; none in 128 draws has
    odds 3 %, and the seed is fixed)."""
    rng = np.random.default_rng(5)
    Q = np.asarray(g.random_rotation(jax.random.PRNGKey(9)))
    src = rng.uniform(-0.2, 0.2, (80, 3)).astype(np.float32)
    t = rng.normal(size=3).astype(np.float32) * 0.3
    dst = src @ Q.T + t
    bad = rng.permutation(80)[: int(fraction * 80)]
    dst[bad] = rng.uniform(-0.2, 0.2, (len(bad), 3)) @ Q.T + t
    R, tt, score, inl = _ransac(jnp.asarray(src), jnp.asarray(dst), jnp.ones(80), jax.random.PRNGKey(2), tol=0.01)
    np.testing.assert_allclose(np.asarray(R[0]), Q, atol=2e-5)
    np.testing.assert_allclose(np.asarray(tt[0]), t, atol=2e-5)
    good = 80 - len(bad)
    assert good <= float(inl[0]) <= good + 2                    # a random point may land on its place


# -- the global solve ----------------------------------------------------------------------------


def _exact_hypotheses(rot, trans, score, keep=2, seed=0):
    """Every pair's true relative motion as hypothesis 0 (with ``score``), a random wrong one as
    hypothesis 1 (score 1/4 of it)."""
    P = rot.shape[0]
    Rr, tr = solve.relative_from_global(rot, trans)
    wrong = g.random_rotation(jax.random.PRNGKey(seed), (P, P))
    R = jnp.stack([Rr, wrong], 2)[:, :, :keep]
    t = jnp.stack([tr, tr + 0.3], 2)[:, :, :keep]
    s = jnp.stack([score, 0.25 * score], 2)[:, :, :keep]
    return solve.symmetric_hypotheses(R, t, s)


def test_global_solve_recovers_every_pose_from_exact_pairs():
    pts, mask, rot, trans = _layout(P=6, N=64, seed=2)
    score = jnp.asarray(np.random.default_rng(0).uniform(10, 30, (6, 6)), jnp.float32)
    sol = _solve(pts, mask, _exact_hypotheses(rot, trans, score), cycles=jnp.asarray(True))
    assert _anchored_error(sol, rot, trans, pts, mask) < 1e-4
    assert int(sol.anchor) == int(g.largest_part(pts[None], mask[None])[0])
    np.testing.assert_allclose(np.asarray(sol.rot[sol.anchor]), np.eye(3), atol=1e-6)
    assert np.asarray(sol.placed).all() and np.asarray(sol.accepted)[~np.eye(6, dtype=bool)].all()


def test_a_piece_that_matches_no_other_is_not_placed_and_scores_nothing():
    """Every pair with piece 3 scores 0 (no matches with it): the other five are placed and
    recovered, piece 3 is not placed, keeps the identity and scores 0; every placed piece's score
    is the sum of its accepted pairs' scores (here all its pairs with the other four: 4 x 20)."""
    pts, mask, rot, trans = _layout(P=6, N=64, seed=2)
    alone = np.arange(6) == 3
    score = jnp.asarray(np.where(alone[:, None] | alone[None, :], 0.0, 20.0), jnp.float32)
    sol = _solve(pts, mask, _exact_hypotheses(rot, trans, score), cycles=jnp.asarray(True))
    np.testing.assert_array_equal(np.asarray(sol.placed), ~alone)
    np.testing.assert_allclose(np.asarray(sol.score), np.where(alone, 0.0, 80.0), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(sol.rot[3]), np.eye(3), atol=0)
    assert _anchored_error(sol, rot, trans, pts, jnp.asarray(~alone)) < 1e-4


def test_global_solve_outvotes_one_corrupted_pair():
    """The best-scored pair (three times any other) carries a wrong motion. Without the cycle check
    the spanning tree takes it and misplaces the piece grown from it, and the joint refinement
    cannot leave that basin; with it, the four triangles through that pair outvote it: every pose
    recovered, and the corrupted pair is the only one not accepted."""
    pts, mask, rot, trans = _layout(P=6, N=64, seed=2)
    P = 6
    score = jnp.full((P, P), 20.0)
    anchor = int(g.largest_part(pts[None], mask[None])[0])
    other = (anchor + 1) % P
    score = score.at[anchor, other].set(60.0).at[other, anchor].set(60.0)
    h = _exact_hypotheses(rot, trans, score)
    up, lo = (anchor, other) if anchor < other else (other, anchor)
    Rw = g.random_rotation(jax.random.PRNGKey(4))
    R = h.rot.at[up, lo, 0].set(Rw @ h.rot[up, lo, 0])
    t = h.trans.at[up, lo, 0].add(jnp.array([0.2, -0.1, 0.3]))
    h = solve.symmetric_hypotheses(R, t, h.score)
    naive = _solve(pts, mask, h, cycles=jnp.asarray(False))
    assert int(naive.parent[other]) == anchor
    assert _anchored_error(naive, rot, trans, pts, mask) > 0.1
    sol = _solve(pts, mask, h, cycles=jnp.asarray(True))
    assert int(sol.parent[other]) != anchor
    assert _anchored_error(sol, rot, trans, pts, mask) < 1e-4
    accepted = np.asarray(sol.accepted)
    assert not accepted[anchor, other] and not accepted[other, anchor]
    assert accepted.sum() == P * (P - 1) - 2
    assert not np.asarray(sol.tree_consistent)[anchor, other]     # a non-tree edge that disagrees
    assert np.asarray(sol.tree_consistent).sum() == P * (P - 1) - 2 * (P - 1) - 2


# -- the pipeline --------------------------------------------------------------------------------


def test_assemble_from_true_matches_places_every_piece():
    pts, mask, rot, trans = _layout(P=5, N=160, seed=3)
    sol = _assemble()(pts, mask, _true(pts, mask, rot, trans), jax.random.PRNGKey(0))
    assert _anchored_error(sol, rot, trans, pts, mask) < 0.15        # matches are up to EPS = 0.1 apart
    m = metrics.object_metrics(pts[None], mask[None], sol.rot[None], sol.trans[None], rot[None], trans[None])
    assert float(m["pa_anchored"][0]) == 1.0
    assert np.asarray(sol.placed).all()


def test_padded_slots_are_ignored():
    """The last of five slots padded: whatever its points (zeros, or piece 0's points in the
    assembled frame, where they would match), the valid pieces get the same poses, all placed, and
    the padded slot gets the identity and no placement."""
    pts, mask, rot, trans, _ = _exact_layout()
    mask = mask.at[4].set(False)
    key = jax.random.PRNGKey(0)
    zero = pts.at[4].set(0.0)
    sol = _assemble()(zero, mask, _true(zero, mask, rot, trans, 1e-4), key)
    junk = pts.at[4].set(g.apply_pose(jnp.swapaxes(rot[4], 0, 1), -jnp.swapaxes(rot[4], 0, 1) @ trans[4],
                                      g.apply_pose(rot[0], trans[0], pts[0])))
    solj = _assemble()(junk, mask, _true(junk, mask, rot, trans, 1e-4), key)
    assert _anchored_error(sol, rot, trans, zero, mask) < 1e-4
    np.testing.assert_allclose(np.asarray(solj.rot[:4]), np.asarray(sol.rot[:4]), atol=1e-5)
    np.testing.assert_allclose(np.asarray(solj.trans[:4]), np.asarray(sol.trans[:4]), atol=1e-5)
    for s in (sol, solj):
        np.testing.assert_array_equal(np.asarray(s.rot[4]), np.eye(3))
        np.testing.assert_array_equal(np.asarray(s.placed), [True, True, True, True, False])


def test_equivariance_to_a_uniformly_random_rotation_of_one_input():
    """Rotating a piece's input points by a Haar-random ``Q`` (matches unchanged: they are
    indices) changes that piece's solved pose by exactly ``Q`` (``R -> R Q^T``) and no other pose;
    rotating the anchor's input moves the whole solved assembly rigidly. Exact matches
    (:func:`_exact_layout`), so that no argmax between near-equal hypotheses can flip under float
    noise (with inexact matches that can happen: the RANSAC, the suppression and the choice among
    hypotheses are discontinuous). Tolerance: float32 roundings of sums of ~32 terms (the weighted
    moments of a Kabsch fit) through ~10 rounds of solves (8 of the joint refinement, the RANSAC's
    re-fits), each amplified by ~10 (the SVD of a rotation's least-squares average): 3.8e-4."""
    pts, mask, rot, trans, matches = _exact_layout()
    key = jax.random.PRNGKey(0)
    f = _assemble()
    sol = f(pts, mask, matches, key)
    anchor = int(sol.anchor)
    atol = float32_atol(scale=1.0, depth=10, width=32, conditioning=10.0)
    Qs = np.asarray(g.random_rotation(jax.random.PRNGKey(11), (3,)))
    for s, Q in enumerate(Qs):
        k = (anchor + 1 + s) % 5
        moved = pts.at[k].set(pts[k] @ Q.T)
        out = f(moved, mask, matches, key)
        expect_R = sol.rot.at[k].set(sol.rot[k] @ Q.T)
        np.testing.assert_allclose(np.asarray(out.rot), np.asarray(expect_R), atol=atol)
        np.testing.assert_allclose(np.asarray(out.trans), np.asarray(sol.trans), atol=atol)
    # the anchor: the assembly as a whole moves by one rigid motion
    Q = Qs[0]
    out = f(pts.at[anchor].set(pts[anchor] @ Q.T + 0.3), mask, matches, key)
    moved = pts.at[anchor].set(pts[anchor] @ Q.T + 0.3)
    A = g.apply_pose(sol.rot, sol.trans, pts).reshape(-1, 3)
    B = g.apply_pose(out.rot, out.trans, moved).reshape(-1, 3)
    U, u = solve.rigid_fit(A, B, jnp.ones(A.shape[0]))
    np.testing.assert_allclose(np.asarray(A @ U.T + u), np.asarray(B), atol=atol)
