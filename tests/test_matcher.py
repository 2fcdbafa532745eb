"""The learned matcher (jax_assembly.model.matcher): its outputs are invariant to independent
uniformly random rotations and translations of every piece, equivariant to a permutation of the
pieces, blind to padded slots, symmetric in the pair; the dual softmax with its "no partner" slot
and the assignment's cross-entropy against numpy references on hand-made cases; a hand-made
assignment turned into matches; and a few optimisation steps lower the loss on a tiny batch."""
import dataclasses
import functools

import jax
import jax.numpy as jnp
import chex
import numpy as np
import optax
import pytest
from scipy.spatial.transform import Rotation

from jax_assembly.model import matcher as mm
from jax_assembly.testing import float32_atol

CFG = mm.MatcherConfig(k=8, channels=8, width=16, dim=16, layers=1, candidates=12, eps=0.12, min_touch=2)
# the geometric self-attention (candidates' distances in 8 bins up to 3: the fixture's pieces span ~4)
CFG_GEO = dataclasses.replace(CFG, distance_bins=8, distance_max=3.0)
BOTH = pytest.mark.parametrize("cfg", [CFG, CFG_GEO], ids=["plain", "geometric"])
N = 48
# descriptors are layer-normed (scale 1), about 8 layers of sums of up to 64 terms, through a PCA frame
# of the pieces below (second moments about 1 : 0.36 : 0.1, relative gaps >= 0.6: conditioning ~ 2)
ATOL = float32_atol(1.0, depth=8, width=64, conditioning=2.0)


def _pieces(P=3, seed=0):
    """``P`` anisotropic point clouds (distinct second moments, so a well-defined PCA frame)."""
    rng = np.random.default_rng(seed)
    pts = rng.normal(size=(P, N, 3)) * np.array([1.0, 0.6, 0.32])
    pts = pts @ Rotation.random(P, random_state=rng).as_matrix().transpose(0, 2, 1)
    return jnp.asarray(pts, jnp.float32)


@functools.lru_cache(maxsize=None)
def _params(seed=0, cfg=CFG):
    return mm.matcher_init(jax.random.PRNGKey(seed), cfg)


@functools.lru_cache(maxsize=None)
def _apply(cfg=CFG):
    return jax.jit(lambda p, x, m: mm.matcher_apply(p, x, m, cfg))


def _saliency_gap(out, mask):
    """The smallest gap between the K-th and the (K+1)-th saliency of a valid piece: what a change
    must stay below for the candidate sets to stay the same."""
    s = -np.sort(-np.asarray(out.saliency), -1)
    K = CFG.candidates
    return float(np.min((s[:, K - 1] - s[:, K])[np.asarray(mask)]))


def test_descriptors_invariant_to_random_rotations_and_translations():
    params = _params()
    pts = _pieces(1)[0]
    fn = jax.jit(lambda x: mm.point_descriptors(params, x, CFG))
    desc, sal = fn(pts)
    rng = np.random.default_rng(1)
    for _ in range(2):
        Q = jnp.asarray(Rotation.random(random_state=rng).as_matrix(), jnp.float32)   # Haar-uniform
        t = jnp.asarray(rng.normal(size=3), jnp.float32)
        d2, s2 = fn(pts @ Q.T + t)
        np.testing.assert_allclose(d2, desc, atol=ATOL)
        np.testing.assert_allclose(s2, sal, atol=ATOL)


@BOTH
def test_assignment_invariant_to_independent_poses_of_the_pieces(cfg):
    params, pts, mask = _params(cfg=cfg), _pieces(3), jnp.ones(3, bool)
    # a steeper saliency head (as a trained one is): candidate sets without near-ties at the K-th point
    params = dict(params, saliency={"w": params["saliency"]["w"] * 100.0, "b": params["saliency"]["b"]})
    out = _apply(cfg)(params, pts, mask)
    assert _saliency_gap(out, mask) > 20 * ATOL   # the fixture leaves no near-tie at the K-th point
    rng = np.random.default_rng(2)
    Q = jnp.asarray(Rotation.random(3, random_state=rng).as_matrix(), jnp.float32)
    t = jnp.asarray(rng.normal(size=(3, 3)), jnp.float32)
    out2 = _apply(cfg)(params, jnp.einsum("pij,pnj->pni", Q, pts) + t[:, None], mask)
    np.testing.assert_array_equal(out2.cand, out.cand)
    # log-probabilities: scores of width-16 dot products of descriptors, through softmaxes (Lipschitz 2)
    tol = 10 * ATOL
    np.testing.assert_allclose(out2.row_log, out.row_log, atol=tol)
    np.testing.assert_allclose(out2.col_log, out.col_log, atol=tol)
    np.testing.assert_allclose(out2.touch, out.touch, atol=tol)


def _padded(seed=4):
    """Three pieces in five slots (valid at 0, 2, 3; junk points in the padded ones)."""
    pts = _pieces(3, seed=seed)
    junk = jnp.full((2, N, 3), 7.0)
    return (pts, jnp.concatenate([pts[:1], junk[:1], pts[1:], junk[1:]]),
            jnp.array([True, False, True, True, False]), np.array([0, 2, 3]))


@BOTH
def test_pair_symmetry_and_permutation_of_pieces(cfg):
    params = _params(cfg=cfg)
    _, pts, mask, _ = _padded(3)
    out = _apply(cfg)(params, pts, mask)
    # (j, i) is (i, j) with the roles swapped
    np.testing.assert_allclose(np.swapaxes(out.row_log, 0, 1), np.swapaxes(out.col_log, -1, -2), atol=1e-6)
    np.testing.assert_allclose(out.touch, out.touch.T, atol=1e-6)
    t = np.asarray(out.touch)
    assert np.all(np.isneginf(np.diag(t))) and np.all(np.isneginf(t[[1, 4]])) and np.all(np.isneginf(t[:, [1, 4]]))
    assert np.all(np.isfinite(t[[0, 0, 2], [2, 3, 3]]))
    perm = np.array([3, 0, 4, 2, 1])
    outp = _apply(cfg)(params, pts[perm], mask[perm])
    np.testing.assert_array_equal(outp.cand, np.asarray(out.cand)[perm])
    np.testing.assert_allclose(outp.saliency, np.asarray(out.saliency)[perm], atol=1e-6)
    np.testing.assert_allclose(outp.row_log, np.asarray(out.row_log)[perm][:, perm], atol=1e-5)
    np.testing.assert_allclose(outp.touch, np.asarray(out.touch)[perm][:, perm], atol=1e-5)


@BOTH
def test_padded_pieces_are_ignored(cfg):
    params = _params(cfg=cfg)
    pts, pts5, mask5, keep = _padded(4)
    out = _apply(cfg)(params, pts, jnp.ones(3, bool))
    out5 = _apply(cfg)(params, pts5, mask5)
    np.testing.assert_array_equal(np.asarray(out5.cand)[keep], out.cand)
    np.testing.assert_allclose(np.asarray(out5.row_log)[keep][:, keep], out.row_log, atol=1e-6)
    np.testing.assert_allclose(np.asarray(out5.touch)[keep][:, keep], out.touch, atol=1e-6)
    m5 = mm.to_matches(out5, 4, touch_threshold=0.0, min_prob=0.0)
    w = np.asarray(m5.weight)
    assert w[[1, 4]].sum() == 0 and w[:, [1, 4]].sum() == 0 and np.all(w[keep][:, keep][~np.eye(3, dtype=bool)] == 1)


def test_distance_embedding_against_scipy():
    from scipy.spatial.distance import cdist

    rng = np.random.default_rng(5)
    pts = rng.normal(size=(7, 3))
    got = np.asarray(mm.distance_embedding(jnp.asarray(pts, jnp.float32), 5, 2.0))
    d = cdist(pts, pts)
    centres, width = np.array([0.0, 0.5, 1.0, 1.5, 2.0]), 0.5      # by hand: 5 bins on [0, 2]
    want = np.exp(-(((d[..., None] - centres) / width) ** 2))
    np.testing.assert_allclose(got, want, atol=1e-5)
    np.testing.assert_allclose(np.diagonal(got, axis1=0, axis2=1).T, np.exp(-((centres / width) ** 2))[None].repeat(7, 0),
                               atol=1e-6)
    # a finite gradient through the diagonal's zero distances
    gfn = jax.grad(lambda x: jnp.sum(mm.distance_embedding(x, 5, 2.0) ** 2))
    assert np.all(np.isfinite(np.asarray(gfn(jnp.asarray(pts, jnp.float32)))))


def _surface_pieces(P=3, seed=0):
    """``P`` clouds on ellipsoid surfaces (every small neighbourhood nearly planar: a well-defined
    normal), each in a Haar-random pose."""
    rng = np.random.default_rng(seed)
    u = rng.normal(size=(P, N, 3))
    u /= np.linalg.norm(u, axis=-1, keepdims=True)
    pts = u * np.array([1.0, 0.6, 0.4])
    pts = pts @ Rotation.random(P, random_state=rng).as_matrix().transpose(0, 2, 1)
    return jnp.asarray(pts, jnp.float32)


def test_local_geometry_by_hand_and_invariant():
    # a square grid in the plane z = 0: every normal is +-z, so |n_p . d| = |n_q . d| = 0 and |n_p . n_q| = 1
    g = np.stack(np.meshgrid(np.arange(5.0), np.arange(5.0)), -1).reshape(-1, 2) * 0.1
    grid = np.concatenate([g, np.zeros((25, 1))], 1)
    ppf, shape = mm.local_geometry(jnp.asarray(grid, jnp.float32), 5)
    ppf, shape = np.asarray(ppf), np.asarray(shape)
    centre = 12                                  # (0.2, 0.2): itself and its 4 neighbours at 0.1
    np.testing.assert_allclose(np.sort(ppf[centre, :, 0]), [0, 0.1, 0.1, 0.1, 0.1], atol=1e-6)
    np.testing.assert_allclose(ppf[..., 1:3], 0.0, atol=1e-5)
    np.testing.assert_allclose(ppf[..., 3], 1.0, atol=1e-5)
    np.testing.assert_allclose(shape[centre], [0.5, 0.5, 0.0], atol=1e-5)   # the cross: equal spread in x and y
    # any rotation and translation of a surface cloud leaves every number as it was
    pts = _surface_pieces(1)[0]
    fn = jax.jit(lambda x: mm.local_geometry(x, CFG.k))
    a, b = fn(pts)
    rng = np.random.default_rng(7)
    Q = jnp.asarray(Rotation.random(random_state=rng).as_matrix(), jnp.float32)
    a2, b2 = fn(pts @ Q.T + jnp.asarray(rng.normal(size=3), jnp.float32))
    np.testing.assert_allclose(a2, a, atol=1e-4)
    np.testing.assert_allclose(b2, b, atol=1e-4)


def _check_invariant_to_piece_poses(cfg, seed):
    """Random matcher parameters of ``cfg`` (a sharpened saliency head) on three surface pieces:
    the saliency separates the points, and independent random poses of the pieces leave the
    candidates, the match log-probabilities and the touch logits as they were. Returns the
    parameters and the pieces."""
    params = _params(cfg=cfg)
    params = dict(params, saliency={"w": params["saliency"]["w"] * 100.0, "b": params["saliency"]["b"]})
    pts, mask = _surface_pieces(3, seed=8), jnp.ones(3, bool)
    out = _apply(cfg)(params, pts, mask)
    assert _saliency_gap(out, mask) > 20 * ATOL
    rng = np.random.default_rng(seed)
    Q = jnp.asarray(Rotation.random(3, random_state=rng).as_matrix(), jnp.float32)
    out2 = _apply(cfg)(params, jnp.einsum("pij,pnj->pni", Q, pts) + jnp.asarray(rng.normal(size=(3, 1, 3)), jnp.float32), mask)
    np.testing.assert_array_equal(out2.cand, out.cand)
    np.testing.assert_allclose(out2.row_log, out.row_log, atol=10 * ATOL)
    np.testing.assert_allclose(out2.touch, out.touch, atol=10 * ATOL)
    return params, pts


def test_ppf_matcher_invariant_to_independent_poses_of_the_pieces():
    cfg = dataclasses.replace(CFG_GEO, descriptor="ppf")
    params, _ = _check_invariant_to_piece_poses(cfg, seed=9)
    with pytest.raises(ValueError, match="descriptor"):
        mm.matcher_init(jax.random.PRNGKey(0), dataclasses.replace(CFG, descriptor="fpfh"))
    assert "encoder" not in params                     # no frame-averaged point network to carry
    with pytest.raises(ValueError, match="no point network"):
        mm.init_encoder_from(params, _params()["encoder"])


def test_fa_ppf_matcher_is_invariant_and_uses_both_feature_sets():
    """``descriptor="fa+ppf"``: the point network and the point-pair features side by side. The
    matcher stays invariant to independent poses of the pieces, a shipped-width encoder starts its
    point network, and each feature set moves the descriptors (zeroing its rows of the linear map
    changes them)."""
    cfg = dataclasses.replace(CFG_GEO, descriptor="fa+ppf")
    params, pts = _check_invariant_to_piece_poses(cfg, seed=10)
    assert params["proj"]["w"].shape[0] == 2 * cfg.width + 3
    started = mm.init_encoder_from(params, _params()["encoder"])
    chex.assert_trees_all_equal(started["encoder"], _params()["encoder"])
    desc = lambda prm: mm.point_descriptors(prm, pts[0], cfg)[0]
    d0 = desc(params)
    for rows in (slice(0, cfg.width), slice(cfg.width, None)):
        w = params["proj"]["w"].at[rows].set(0.0)
        d1 = desc(dict(params, proj={"w": w, "b": params["proj"]["b"]}))
        assert float(jnp.max(jnp.abs(d1 - d0))) > 1e-2


def test_geometric_attention_against_numpy():
    """One geometric self-attention block on a hand-sized case, against its formula in numpy:
    logits q_a . (k_b + r_ab) / sqrt(D), message sum_b a_ab (v_b + r_ab)."""
    from jax_assembly.model.matcher import _attend

    rng = np.random.default_rng(6)
    K, D, B = 5, 4, 3
    p = {k: {"w": rng.normal(size=(D, D)).astype(np.float32)} for k in ("q", "k", "v")}
    p["r"] = {"w": rng.normal(size=(B, D)).astype(np.float32)}
    p["m1"] = {"w": np.eye(2 * D, dtype=np.float32), "b": np.zeros(2 * D, np.float32)}
    p["ln"] = {"gamma": np.ones(2 * D, np.float32), "beta": np.zeros(2 * D, np.float32)}
    p["m2"] = {"w": rng.normal(size=(2 * D, D)).astype(np.float32), "b": np.zeros(D, np.float32)}
    x = rng.normal(size=(K, D)).astype(np.float32)
    rbf = rng.uniform(size=(K, K, B)).astype(np.float32)
    got = np.asarray(_attend(jax.tree_util.tree_map(jnp.asarray, p), jnp.asarray(x), jnp.asarray(x), jnp.asarray(rbf)))
    q, k, v, r = x @ p["q"]["w"], x @ p["k"]["w"], x @ p["v"]["w"], rbf @ p["r"]["w"]
    logit = np.array([[q[a] @ (k[b] + r[a, b]) for b in range(K)] for a in range(K)]) / np.sqrt(D)
    att = np.exp(logit - logit.max(1, keepdims=True))
    att /= att.sum(1, keepdims=True)
    msg = np.stack([sum(att[a, b] * (v[b] + r[a, b]) for b in range(K)) for a in range(K)])
    h = np.concatenate([x, msg], -1)
    h = (h - h.mean(-1, keepdims=True)) / np.sqrt(h.var(-1, keepdims=True) + 1e-5)
    h = np.where(h > 0, h, 0.2 * h)
    np.testing.assert_allclose(got, x + h @ p["m2"]["w"], rtol=1e-4, atol=1e-4)


def test_dual_softmax_by_hand():
    S = np.array([[2.0, 0.0, -1.0], [0.0, 1.0, 0.5]], np.float32)
    z = 0.5
    row, col = mm.dual_softmax(jnp.asarray(S), jnp.asarray(z))
    # row 0: softmax over (2, 0, -1, 0.5); column 1: over (0, 1, 0.5)
    e = np.exp([2.0, 0.0, -1.0, 0.5])
    np.testing.assert_allclose(np.exp(row[0]), e / e.sum(), rtol=1e-6)
    e = np.exp([0.0, 1.0, 0.5])
    np.testing.assert_allclose(np.exp(col[:, 1]), e / e.sum(), rtol=1e-6)
    # the reference of everything: both softmaxes of the bordered matrix
    Sr = np.concatenate([S, np.full((2, 1), z)], 1)
    Sc = np.concatenate([S, np.full((1, 3), z)], 0)
    ref_r = np.exp(Sr) / np.exp(Sr).sum(1, keepdims=True)
    ref_c = np.exp(Sc) / np.exp(Sc).sum(0, keepdims=True)
    np.testing.assert_allclose(np.exp(row), ref_r, rtol=1e-6)
    np.testing.assert_allclose(np.exp(col), ref_c, rtol=1e-6)
    match = np.exp(row[:, :3] + col[:2, :])
    np.testing.assert_allclose(match, ref_r[:, :3] * ref_c[:2, :], rtol=1e-5)
    assert np.argmax(match[0]) == 0 and np.argmax(match[1]) == 1   # the diagonal wins both ways
    # a row far below the slot's score goes to the slot
    row2, _ = mm.dual_softmax(jnp.asarray(S - 10.0), jnp.asarray(z))
    assert np.all(np.exp(row2[:, -1]) > 0.99)


def test_assignment_nll_by_hand():
    S = np.array([[2.0, 0.0], [0.0, 1.0], [-1.0, -1.0]], np.float32)
    z = 0.0
    row, col = mm.dual_softmax(jnp.asarray(S), jnp.asarray(z))
    pos = np.array([[True, True], [False, False], [False, False]])    # a0 within eps of b0 and b1
    ps, pn, ns, nn = mm.assignment_nll(row, col, jnp.asarray(pos), jnp.asarray(True))
    Sr = np.concatenate([S, np.zeros((3, 1))], 1)
    Sc = np.concatenate([S, np.zeros((1, 2))], 0)
    lr = Sr - np.log(np.exp(Sr).sum(1, keepdims=True))
    lc = Sc - np.log(np.exp(Sc).sum(0, keepdims=True))
    # rows: a0 has partners {b0, b1}; a1, a2 none. columns: b0 and b1 both have partner a0
    pos_ref = -np.log(np.exp(lr[0, 0]) + np.exp(lr[0, 1])) - lc[0, 0] - lc[0, 1]
    neg_ref = -lr[1, 2] - lr[2, 2]
    np.testing.assert_allclose([ps, pn, ns, nn], [pos_ref, 3, neg_ref, 2], rtol=1e-5)
    out = mm.assignment_nll(row, col, jnp.asarray(pos), jnp.asarray(False))
    assert [float(x) for x in out] == [0.0, 0.0, 0.0, 0.0]


def test_to_matches_on_a_hand_made_assignment():
    K = 3
    S = np.full((2, 2, K, K), -5.0, np.float32)
    S[0, 1] = [[4.0, -5, -5], [-5, -5, 3.0], [-5, -5, -5]]             # a0-b0 and a1-b2; a2 unmatched
    S[1, 0] = S[0, 1].T
    rc = jax.vmap(jax.vmap(lambda s: mm.dual_softmax(s, jnp.asarray(0.0))))(jnp.asarray(S))
    cand = jnp.array([[10, 11, 12], [20, 21, 22]], jnp.int32)
    touch = jnp.array([[-jnp.inf, 2.0], [2.0, -jnp.inf]])
    out = mm.MatcherOutput(cand, jnp.zeros((2, 30)), rc[0], rc[1], touch)
    m = mm.to_matches(out, 2)
    np.testing.assert_array_equal(m.src[0, 1], [10, 11])
    np.testing.assert_array_equal(m.dst[0, 1], [20, 22])
    np.testing.assert_array_equal(m.src[1, 0], [20, 22])
    np.testing.assert_array_equal(m.dst[1, 0], [10, 11])
    np.testing.assert_array_equal(m.weight[0, 1], [1.0, 1.0])
    np.testing.assert_array_equal(m.weight[0, 0], [0.0, 0.0])
    # a pair that does not touch (probability 0.12 < 0.5) gets no weight
    m2 = mm.to_matches(out._replace(touch=jnp.where(jnp.isfinite(touch), -2.0, touch)), 2)
    assert float(jnp.sum(m2.weight)) == 0.0


def _cells(P=3, seed=0):
    """A unit cube's points cut into ``P`` slabs along a random direction, every piece centred and
    turned uniformly at random (``rot``, ``trans`` map it back): touching neighbours 0-1, 1-2."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(-0.5, 0.5, (4000, 3)) * np.array([1.0, 0.7, 0.45])
    u = np.array([1.0, 0.2, 0.1]) / np.linalg.norm([1.0, 0.2, 0.1])
    edges = np.quantile(x @ u, np.linspace(0, 1, P + 1))
    pts, rot, trans = [], [], []
    for p in range(P):
        sel = x[(x @ u >= edges[p]) & (x @ u <= edges[p + 1])][:N]
        c = sel.mean(0)
        Q = Rotation.random(random_state=rng).as_matrix()
        pts.append((sel - c) @ Q.T)
        rot.append(Q.T)
        trans.append(c)
    f = lambda a: jnp.asarray(np.stack(a), jnp.float32)
    return f(pts), jnp.ones(P, bool), f(rot), f(trans)


def test_a_few_steps_lower_the_loss():
    batch = [jnp.stack(a) for a in zip(_cells(3, 0), _cells(3, 1))]
    params = _params()
    opt = optax.adam(3e-3)
    state = opt.init(params)

    @jax.jit
    def step(params, state):
        (loss, _), grads = jax.value_and_grad(mm.matcher_loss, has_aux=True)(params, *batch, CFG)
        upd, state = opt.update(grads, state, params)
        return optax.apply_updates(params, upd), state, loss

    losses = []
    for _ in range(25):
        params, state, loss = step(params, state)
        losses.append(float(loss))
    assert np.all(np.isfinite(losses))
    assert np.mean(losses[-5:]) < 0.8 * losses[0], losses


def test_labels_mark_neighbours_and_contact(tmp_path):
    pts, mask, rot, trans = _cells(3, 0)
    cand = jnp.tile(jnp.arange(CFG.candidates, dtype=jnp.int32), (3, 1))
    pos, contact, touch = mm.labels(pts, mask, rot, trans, cand, CFG)
    np.testing.assert_array_equal(touch, [[False, True, False], [True, False, True], [False, True, False]])
    posed = np.einsum("pij,pnj->pni", np.asarray(rot), np.asarray(pts)) + np.asarray(trans)[:, None]
    d = np.linalg.norm(posed[0][:, None] - posed[1][None], axis=-1)
    np.testing.assert_array_equal(contact[0], d.min(1) < CFG.eps)
    np.testing.assert_array_equal(pos[0, 1], d[:CFG.candidates, :CFG.candidates] < CFG.eps)
    assert not np.any(pos[0, 0])
    # saving and loading keep every array and the config
    path = tmp_path / "m.npz"
    mm.save_params(path, _params(), CFG)
    p2, c2 = mm.load_params(path)
    assert c2 == CFG
    for a, b in zip(jax.tree_util.tree_leaves(p2), jax.tree_util.tree_leaves(_params())):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("seed", [0])
def test_init_encoder_from_checks_widths(seed):
    params = _params()
    enc = jax.tree_util.tree_map(lambda x: x + 1.0, params["encoder"])
    out = mm.init_encoder_from(params, enc)
    np.testing.assert_array_equal(out["encoder"]["edge1"]["nbr"]["w"], enc["edge1"]["nbr"]["w"])
    bad = mm.matcher_init(jax.random.PRNGKey(seed), mm.MatcherConfig(width=8, channels=8))["encoder"]
    with pytest.raises(ValueError, match="widths"):
        mm.init_encoder_from(params, bad)


def test_unmatched_weight_scales_the_slot_rows():
    """``w_unmatched`` weighs the rows without a partner: at 0 the assignment term is the rows with a
    partner alone, at 2 it adds twice the slot rows' mean."""
    batch = [jnp.stack(a) for a in zip(_cells(3, 0), _cells(3, 1))]
    params = _params()
    # jitted (the config static): eager, the three losses cost ten times the compile
    loss = jax.jit(mm.matcher_loss, static_argnums=5)
    parts = {w: loss(params, *batch, dataclasses.replace(CFG, w_unmatched=w))[1] for w in (0.0, 1.0, 2.0)}
    np.testing.assert_allclose(parts[0.0]["match"], parts[0.0]["match_pos"], rtol=1e-6)
    neg = float(parts[1.0]["match"] - parts[1.0]["match_pos"])
    assert neg > 0
    np.testing.assert_allclose(float(parts[2.0]["match"]), float(parts[1.0]["match_pos"]) + 2 * neg, rtol=1e-5)


def test_contact_candidates_against_numpy_and_given_candidates_in_the_loss():
    """``contact_candidates``: per piece its points within ``eps`` of another piece in the assembled
    frame, lowest indices first, then its lowest-indexed others (a numpy reference); the loss with
    the saliency's own top K given as ``cand`` is the loss without, and given the contact points it
    is finite with rows that have partners."""
    pts, mask, rot, trans = _cells(3, 0)
    K = CFG.candidates
    cand = np.asarray(mm.contact_candidates(pts, mask, rot, trans, K, CFG.eps))
    posed = np.einsum("pij,pnj->pni", np.asarray(rot), np.asarray(pts)) + np.asarray(trans)[:, None]
    for i in range(3):
        d = np.min([np.linalg.norm(posed[i][:, None] - posed[j][None], axis=-1).min(1) for j in range(3) if j != i], 0)
        contact = np.where(d < CFG.eps)[0]
        assert contact.size > 0
        want = np.concatenate([contact, np.setdiff1d(np.arange(N), contact)])[:K]
        np.testing.assert_array_equal(cand[i], want)
    batch = [jnp.stack(a) for a in zip(_cells(3, 0), _cells(3, 1))]
    params = _params()
    out = jax.vmap(lambda x, m: mm.matcher_apply(params, x, m, CFG))(batch[0], batch[1])
    own = mm.matcher_loss(params, *batch, CFG)[0]
    given = mm.matcher_loss(params, *batch, CFG, out.cand)[0]
    np.testing.assert_allclose(float(given), float(own), rtol=1e-6)
    cc = jax.vmap(lambda *a: mm.contact_candidates(*a, K, CFG.eps))(*batch)
    loss, parts = mm.matcher_loss(params, *batch, CFG, cc)
    assert np.isfinite(float(loss)) and float(parts["match_pos"]) > 0
