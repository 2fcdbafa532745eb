"""The contact refinement (``model.refine_iters``): weighted Kabsch against scipy, trimmed ICP
that brings perturbed parts of a known object back, and the assembly contract kept."""
import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import bar_samples
from scipy.spatial.transform import Rotation

import jax_assembly as ja
from jax_assembly import geometry as g
from jax_assembly import losses, metrics
from jax_assembly.config import ModelConfig
from jax_assembly.model import forward
from jax_assembly.solve import refine_poses, rigid_fit, start_rotations


def test_rigid_fit_recovers_a_random_motion_and_matches_scipy():
    rng = np.random.default_rng(0)
    for s in range(4):
        src = rng.normal(size=(30, 3))
        Q = Rotation.random(random_state=rng).as_matrix()
        t = rng.normal(size=3)
        dst = src @ Q.T + t
        w = rng.uniform(0.2, 1.0, 30)
        R, tt = rigid_fit(jnp.asarray(src, jnp.float32), jnp.asarray(dst, jnp.float32), jnp.asarray(w, jnp.float32))
        np.testing.assert_allclose(np.asarray(R), Q, atol=2e-5)
        np.testing.assert_allclose(np.asarray(tt), t, atol=5e-5)
        # noisy matches with outliers weighted zero: scipy's weighted fit of the centred points
        noisy = dst + 0.05 * rng.normal(size=dst.shape)
        noisy[:5] += 3.0
        w[:5] = 0.0
        R, tt = rigid_fit(jnp.asarray(src, jnp.float32), jnp.asarray(noisy, jnp.float32), jnp.asarray(w, jnp.float32))
        cs, cd = np.average(src, axis=0, weights=w), np.average(noisy, axis=0, weights=w)
        ref, _ = Rotation.align_vectors(noisy[5:] - cd, src[5:] - cs, weights=w[5:])
        np.testing.assert_allclose(np.asarray(R), ref.as_matrix(), atol=1e-4)
        np.testing.assert_allclose(np.asarray(tt), cd - ref.as_matrix() @ cs, atol=1e-4)
    # no weight at all: the identity
    R, tt = rigid_fit(jnp.ones((5, 3)), jnp.zeros((5, 3)), jnp.zeros(5))
    chex.assert_trees_all_equal(R, jnp.eye(3))
    chex.assert_trees_all_equal(tt, jnp.zeros(3))


def test_largest_part_ignores_padded_slots():
    """The anchor (the largest valid part by RMS radius) in any pose and slot; a larger padded slot
    does not count."""
    rng = np.random.default_rng(3)
    unit = rng.normal(size=(20, 3))
    sizes = np.array([[0.1, 0.5, 0.2], [0.3, 0.2, 0.9], [0.4, 0.6, 0.2]])
    pts = unit * sizes[..., None, None]
    pts = pts @ Rotation.random(3, random_state=rng).as_matrix()[:, None].swapaxes(-1, -2) + 5.0
    mask = np.array([[True, True, True], [True, True, False], [True, False, True]])
    got = np.asarray(g.largest_part(jnp.asarray(pts, jnp.float32), jnp.asarray(mask)))
    np.testing.assert_array_equal(got, [1, 0, 0])


def _perturbed(b, deg, seed):
    """The ground-truth poses with every part but the anchor turned by ``deg`` about a uniformly
    random axis through its assembled centroid and shifted by 0.02."""
    rng = np.random.default_rng(seed)
    R, t = b["rot"].copy(), b["trans"].copy()
    anchor = np.asarray(metrics.anchor_index(jnp.asarray(b["points"]), jnp.asarray(b["mask"])))
    for i in range(len(R)):
        for p in range(R.shape[1]):
            if p == anchor[i] or not b["mask"][i, p]:
                continue
            axis = rng.normal(size=3)
            dR = Rotation.from_rotvec(np.deg2rad(deg) * axis / np.linalg.norm(axis)).as_matrix()
            R[i, p] = dR @ R[i, p]
            t[i, p] = t[i, p] + 0.02 * rng.normal(size=3) / np.sqrt(3)
    return jnp.asarray(R, jnp.float32), jnp.asarray(t, jnp.float32)


def _wavy_halves(n_obj, N, seed):
    """Boxes of 0.6 x 0.6 x 0.5 cut in two by the wavy surface z = 0.06 sin(7x) cos(6y + phase),
    sampled on their surfaces (N points per half, a third of them on the cut): the loader's
    batch format (each half centred and turned uniformly at random)."""
    rng = np.random.default_rng(seed)
    pts = np.zeros((n_obj, 2, N, 3), np.float32)
    rot = np.zeros((n_obj, 2, 3, 3), np.float32)
    trans = np.zeros((n_obj, 2, 3), np.float32)
    for i in range(n_obj):
        ph = rng.uniform(0, 2 * np.pi)
        cut = lambda x, y: 0.06 * np.sin(7 * x) * np.cos(6 * y + ph)
        for half, sign in enumerate((1.0, -1.0)):
            m = N // 3
            xy = rng.uniform(-0.3, 0.3, (m, 2))
            on_cut = np.c_[xy, cut(xy[:, 0], xy[:, 1])]
            rest = []
            while len(rest) < N - m:  # the rest of the half's surface: its outer box faces
                q = rng.uniform([-0.3, -0.3, -0.25], [0.3, 0.3, 0.25], 3)
                face = rng.integers(3)
                q[face] = rng.choice([-1.0, 1.0]) * (0.3 if face < 2 else 0.25)
                if sign * (q[2] - cut(q[0], q[1])) > 0:
                    rest.append(q)
            y = np.concatenate([on_cut, np.array(rest)])
            c = y.mean(0)
            Q = Rotation.random(random_state=rng).as_matrix()
            pts[i, half] = (y - c) @ Q.T
            rot[i, half], trans[i, half] = Q.T, c
    return {"points": pts, "mask": np.ones((n_obj, 2), bool), "rot": rot, "trans": trans}


def _halves_with_true_contacts(n_obj, N, seed, noise_key):
    """:func:`_wavy_halves` with their ground-truth contact points as logits (+-4, a little
    noise so the top-k order is defined) and the mask of the parts that move (all but the anchor)."""
    b = _wavy_halves(n_obj, N=N, seed=seed)
    pts, mask = jnp.asarray(b["points"]), jnp.asarray(b["mask"])
    Rg, tg = jnp.asarray(b["rot"]), jnp.asarray(b["trans"])
    labels = losses.contact_labels(g.apply_pose(Rg, tg, pts), mask, 0.04)
    logits = jnp.where(labels, 4.0, -4.0) + 0.01 * jax.random.normal(jax.random.PRNGKey(noise_key), labels.shape)
    anchor = np.asarray(metrics.anchor_index(pts, mask))
    moved = np.asarray(mask).copy()
    moved[np.arange(len(anchor)), anchor] = False
    return b, pts, mask, Rg, logits, moved


def test_icp_on_the_true_contact_points_puts_perturbed_parts_back():
    """Two halves of a box cut by a wavy surface; the true contact points as logits; the
    non-anchor half turned by 20 degrees about a uniformly random axis: the refinement brings it
    back (rotation error down by more than half), and the anchor does not move."""
    b, pts, mask, Rg, logits, moved = _halves_with_true_contacts(8, 240, seed=1, noise_key=0)
    Rp, tp = _perturbed(b, 20.0, seed=2)
    Rr, tr = jax.jit(refine_poses, static_argnames=("iters", "fraction"))(
        pts, mask, Rp, tp, logits, iters=15, fraction=0.3)
    err0 = np.asarray(g.geodesic_distance(Rp, Rg))[moved]
    err1 = np.asarray(g.geodesic_distance(Rr, Rg))[moved]
    assert np.median(err0) == pytest.approx(np.deg2rad(20.0), abs=1e-3)
    assert np.median(err1) < 0.5 * np.median(err0), (np.median(err0), np.median(err1))
    fixed = ~moved
    chex.assert_trees_all_equal(np.asarray(Rr)[fixed], np.asarray(Rp)[fixed])
    chex.assert_trees_all_equal(np.asarray(tr)[fixed], np.asarray(tp)[fixed])


def test_start_rotations_are_fixed_proper_rotations_starting_with_the_identity():
    Q = start_rotations(24)
    assert Q.shape == (24, 3, 3)
    np.testing.assert_allclose(Q[0], np.eye(3), atol=1e-7)
    np.testing.assert_allclose(Q @ np.swapaxes(Q, -1, -2), np.broadcast_to(np.eye(3), Q.shape), atol=1e-5)
    np.testing.assert_allclose(np.linalg.det(Q), 1.0, atol=1e-5)
    np.testing.assert_array_equal(start_rotations(24), Q)                 # the same on every call
    np.testing.assert_array_equal(start_rotations(8), Q[:8])
    # spread over SO(3): the mean angle from the identity of uniform rotations is pi/2 + 2/pi (~2.21 rad)
    ang = np.arccos(np.clip((np.trace(Q[1:], axis1=-2, axis2=-1) - 1) / 2, -1, 1))
    assert 1.7 < ang.mean() < 2.7


def test_search_brings_back_parts_turned_beyond_the_basin_of_plain_icp():
    """The wavy-cut halves with their true contact points; the non-anchor half turned by 120 degrees
    (far outside plain ICP's reach): from 32 starts the search puts most halves back, the plain
    refinement at most a quarter. (What it leaves are folds: the half turned by a half turn
    onto the anchor's side meets the wavy cut nearly as well, which contact points alone cannot
    tell apart.)"""
    b, pts, mask, Rg, logits, moved = _halves_with_true_contacts(8, 240, seed=7, noise_key=1)
    Rp, tp = _perturbed(b, 120.0, seed=8)
    run = jax.jit(refine_poses, static_argnames=("iters", "fraction", "starts"))
    err = {}
    for starts in (0, 32):
        R, _ = run(pts, mask, Rp, tp, logits, iters=15, fraction=0.3, starts=starts)
        err[starts] = np.asarray(g.geodesic_distance(R, Rg))[moved]
    assert np.mean(err[0] < 0.25) <= 0.25, err[0]
    assert np.mean(err[32] < 0.25) >= 0.5, err[32]


def test_greedy_assembly_registers_pieces_from_poses_that_know_nothing():
    """The wavy-cut halves with their true contact points, and both halves in uniformly random
    poses (rotation, and a shift of 0.3 per axis, so the network's translation says nothing):
    the pairwise registration (``greedy``, 32 starts, no prior) puts most halves right relative to
    the anchor; plain ICP from those poses puts none."""
    b, pts, mask, Rg, logits, _ = _halves_with_true_contacts(8, 240, seed=21, noise_key=2)
    tg = jnp.asarray(b["trans"])
    rng = np.random.default_rng(22)
    Rp = jnp.asarray(Rotation.random(16, random_state=rng).as_matrix().reshape(8, 2, 3, 3), jnp.float32)
    tp = jnp.asarray(0.3 * rng.normal(size=(8, 2, 3)), jnp.float32)
    run = jax.jit(refine_poses, static_argnames=("iters", "fraction", "starts", "greedy", "prior"))
    pa = {}
    for starts, greedy in ((0, False), (32, True)):
        R, t = run(pts, mask, Rp, tp, logits, iters=15, fraction=0.3, starts=starts, greedy=greedy, prior=0.0)
        pa[greedy] = float(metrics.object_metrics(pts, mask, R, t, Rg, tg)["pa_anchored"].mean())
    assert pa[False] <= 0.125, pa
    assert pa[True] >= 0.6, pa


CFG = ModelConfig(encoder="fa", k=6, feat_dim=8, fa_channels=8, fa_width=16, corr=False, rot_head="vn_svd",
                  head_trans="vector", vn_head_channels=(8, 4), head_hidden=16, recon=False, adv=False, te=False,
                  contact_head=True, refine_iters=4, refine_fraction=1.0, refine_consensus=True)


# the registration on contact points (model.refine_register) instead of the ICP
REGISTER_SETTINGS = dict(contact_mlp=8, refine_iters=0, refine_consensus=False, refine_register=True, refine_overlap=2.0)
REGISTER = dataclasses.replace(CFG, **REGISTER_SETTINGS)


def _lift_contact(params):
    """The registration reads probabilities: the untrained head's lifted above one half."""
    params["gen"]["encoder"]["contact"]["b"] = params["gen"]["encoder"]["contact"]["b"] + 2.0
    return params


@pytest.mark.parametrize("starts,greedy,extra", [
    (0, False, {}), (6, False, {}), (6, True, {}), (6, True, dict(contact_mlp=8, refine_overlap=1.0)),
    (0, False, REGISTER_SETTINGS)],
    ids=["icp", "search", "greedy", "greedy-mlp-overlap", "register"])
def test_refined_assembly_keeps_the_contract(starts, greedy, extra):
    """Every part moved by its own uniformly random rotation and shift: the refined assembly is
    unchanged; the parts' order does not matter; training sees the network's own poses. Without
    the search over starts, with it, with the greedy assembly, with the greedy assembly of an
    MLP contact head with its overlap penalty, and with the registration of every pair on its
    contact points (``model.refine_register``)."""
    cfg = dataclasses.replace(CFG, refine_starts=starts, refine_greedy=greedy, **extra)
    params = ja.init_params(jax.random.PRNGKey(0), cfg)
    if cfg.refine_register:
        params = _lift_contact(params)
    fwd = jax.jit(lambda pts, m: forward(params, pts, m, cfg))
    b = bar_samples(2, P=3, N=40, seed=5, min_parts=3)
    pts, mask = jnp.asarray(b["points"]), jnp.asarray(b["mask"])
    out = fwd(pts, mask)
    assert float(jnp.max(jnp.abs(out["rot"] - out["rot_net"]))) > 1e-4        # the refinement moved something
    moved = pts
    for i in range(2):
        for p in range(3):
            Q = g.random_rotation(jax.random.PRNGKey(10 * i + p))
            c = moved[i, p].mean(0)
            moved = moved.at[i, p].set((moved[i, p] - c) @ Q.T + c + 0.3 * jax.random.normal(jax.random.PRNGKey(50 + 3 * i + p), (3,)))
    out_m = fwd(moved, mask)
    posed = lambda o, x: jnp.einsum("bpij,bpnj->bpni", o["rot"], x) + o["trans"][:, :, None]
    chex.assert_trees_all_close(posed(out_m, moved), posed(out, pts), atol=2e-3, rtol=0)
    perm = jnp.array([1, 2, 0])
    out_p = fwd(pts[:, perm], mask[:, perm])
    chex.assert_trees_all_close(posed(out_p, pts[:, perm]), posed(out, pts)[:, perm], atol=2e-3, rtol=0)
    raw = forward(params, pts, mask, cfg, refine=False)
    chex.assert_trees_all_close(raw["rot"], out["rot_net"], atol=1e-5, rtol=0)


def test_greedy_assembly_on_per_neighbour_sets_keeps_the_contract():
    """``pair_logits`` (every part's set for every partner, as the true ``losses.pair_contact_labels``
    give them): every input part moved by its own uniformly random rotation and shift, with poses
    that absorb the motion, leaves the greedy assembly where it was."""
    b = bar_samples(2, P=3, N=40, seed=5, min_parts=3)
    pts, mask = jnp.asarray(b["points"]), jnp.asarray(b["mask"])
    Rp, tp = _perturbed(b, 40.0, seed=3)
    key = jax.random.PRNGKey(3)
    logits = jax.random.normal(key, mask.shape + (40,))
    pair = jax.random.normal(jax.random.fold_in(key, 1), mask.shape + (3, 40))
    run = jax.jit(lambda x, R, t: refine_poses(x, mask, R, t, logits, iters=3, fraction=0.5, starts=4, greedy=True,
                                               overlap=1.0, pair_logits_BxPxPxN=pair))
    posed = lambda R, t, x: jnp.einsum("bpij,bpnj->bpni", R, x) + t[:, :, None]
    R1, t1 = run(pts, Rp, tp)
    assert float(jnp.max(jnp.abs(posed(R1, t1, pts) - posed(Rp, tp, pts)))) > 1e-3   # the assembly moved parts
    moved, Rm, tm = pts, Rp, tp
    for i in range(2):
        for p in range(3):
            Q = g.random_rotation(jax.random.PRNGKey(10 * i + p))
            s = 0.3 * jax.random.normal(jax.random.PRNGKey(50 + 3 * i + p), (3,))
            moved = moved.at[i, p].set(pts[i, p] @ Q.T + s)                    # x' = Q x + s
            Rm = Rm.at[i, p].set(Rp[i, p] @ Q.T)                                # R' x' + t' = R x + t
            tm = tm.at[i, p].set(tp[i, p] - Rp[i, p] @ Q.T @ s)
    R2, t2 = run(moved, Rm, tm)
    chex.assert_trees_all_close(posed(R2, t2, moved), posed(R1, t1, pts), atol=2e-3, rtol=0)


def test_the_solve_section_is_what_refine_poses_takes():
    """``model.refine_*`` (the geometric solve's section) are ``refine_poses``'s keyword-only
    settings, name for name (``refine_iters`` -> ``iters``), as ``forward`` passes them."""
    import inspect
    from jax_assembly.model import solve_settings
    params = inspect.signature(refine_poses).parameters
    settings = {n for n, p in params.items() if p.kind is p.KEYWORD_ONLY} - {"pair_logits_BxPxPxN"}
    assert set(solve_settings(CFG)) == settings
    assert solve_settings(CFG)["iters"] == CFG.refine_iters and solve_settings(CFG)["consensus"] is True


def test_refinement_needs_the_contact_head():
    with pytest.raises(ValueError, match="refine_iters"):
        ja.init_params(jax.random.PRNGKey(0), dataclasses.replace(CFG, contact_head=False))
    with pytest.raises(ValueError, match="refine"):
        ja.init_params(jax.random.PRNGKey(0), dataclasses.replace(CFG, refine_fraction=0.0))
    with pytest.raises(ValueError, match="refine_starts"):
        ja.init_params(jax.random.PRNGKey(0), dataclasses.replace(CFG, refine_starts=-1))
    with pytest.raises(ValueError, match="refine_greedy"):
        ja.init_params(jax.random.PRNGKey(0), dataclasses.replace(CFG, refine_greedy=True, refine_starts=0))
    with pytest.raises(ValueError, match="refine_prior"):
        ja.init_params(jax.random.PRNGKey(0), dataclasses.replace(CFG, refine_prior=-1.0))
    with pytest.raises(ValueError, match="refine_overlap"):
        ja.init_params(jax.random.PRNGKey(0), dataclasses.replace(CFG, refine_overlap=1.0))
    with pytest.raises(ValueError, match="refine_overlap"):
        ja.init_params(jax.random.PRNGKey(0), dataclasses.replace(CFG, refine_greedy=True, refine_starts=4,
                                                                  refine_overlap=-1.0))
    register = dict(refine_iters=0, refine_consensus=False, refine_register=True)
    with pytest.raises(ValueError, match="refine_register"):
        ja.init_params(jax.random.PRNGKey(0), dataclasses.replace(CFG, contact_head=False, **register))
    with pytest.raises(ValueError, match="refine_register"):
        ja.init_params(jax.random.PRNGKey(0), dataclasses.replace(CFG, **{**register, "refine_iters": 4}))
    ja.init_params(jax.random.PRNGKey(0), dataclasses.replace(CFG, refine_overlap=2.0, **register))


def test_consensus_moves_the_refined_assembly_rigidly_towards_the_network():
    """``consensus``: the refined parts keep their poses relative to each other, and the assembly
    as a whole lands closer to the network's than the anchored refinement (least squares over all
    points, so never farther)."""
    b = _wavy_halves(6, N=120, seed=4)
    pts, mask = jnp.asarray(b["points"]), jnp.asarray(b["mask"])
    Rg, tg = jnp.asarray(b["rot"]), jnp.asarray(b["trans"])
    labels = losses.contact_labels(g.apply_pose(Rg, tg, pts), mask, 0.04)
    logits = jnp.where(labels, 4.0, -4.0)
    Rp, tp = _perturbed(b, 25.0, seed=6)
    run = jax.jit(refine_poses, static_argnames=("iters", "fraction", "consensus"))
    Ra, ta = run(pts, mask, Rp, tp, logits, iters=8, fraction=0.3)
    Rc, tc = run(pts, mask, Rp, tp, logits, iters=8, fraction=0.3, consensus=True)
    rel = lambda R, t: (jnp.einsum("bji,bjk->bik", R[:, 0], R[:, 1]),                   # R_0^T R_1
                        jnp.einsum("bij,bj->bi", jnp.swapaxes(R[:, 0], -1, -2), t[:, 1] - t[:, 0]))
    for x, y in zip(rel(Ra, ta), rel(Rc, tc)):
        chex.assert_trees_all_close(x, y, atol=2e-5, rtol=0)
    posed = lambda R, t: jnp.einsum("bpij,bpnj->bpni", R, pts) + t[:, :, None]
    gap = lambda R, t: jnp.mean(jnp.sum((posed(R, t) - posed(Rp, tp)) ** 2, -1), axis=(1, 2))
    assert bool(jnp.all(gap(Rc, tc) <= gap(Ra, ta) + 1e-7))
    assert float(jnp.mean(gap(Rc, tc))) < 0.8 * float(jnp.mean(gap(Ra, ta)))
    assert float(jnp.max(jnp.abs(Rc - Ra))) > 1e-3   # the anchor moved too



def test_registration_names_the_part_it_could_not_place():
    """``register_parts`` by hand: three parts of one bar, the third with contact probabilities of
    about zero (no point of it can touch another). The tree reaches the anchor's neighbour but not
    that part: it is reported unplaced with score 0 and keeps the poses it came with; the padded
    slot is neither placed nor scored."""
    from jax_assembly.model import register_parts
    b = bar_samples(1, P=3, N=40, seed=5, min_parts=3)
    pts = jnp.concatenate([jnp.asarray(b["points"]), jnp.zeros((1, 1, 40, 3))], 1)         # a padded 4th slot
    mask = jnp.array([[True, True, True, False]])
    R0 = jnp.asarray(np.stack([Rotation.random(4, random_state=1).as_matrix()]), jnp.float32)
    t0 = jax.random.normal(jax.random.PRNGKey(2), (1, 4, 3))
    logits = jnp.full((1, 4, 40), 4.0).at[0, 2].set(-30.0)
    R, t, placed, score = jax.jit(lambda *a: register_parts(*a, REGISTER))(pts, mask, R0, t0, logits)
    anchor = int(metrics.anchor_index(pts, mask)[0])
    assert anchor != 2 and placed.dtype == bool
    np.testing.assert_array_equal(np.asarray(placed[0]), [True, True, False, False])
    assert float(score[0, 2]) == 0.0 and float(score[0, 3]) == 0.0 and float(score[0, anchor]) > 0.0
    np.testing.assert_array_equal(np.asarray(R[0, 2]), np.asarray(R0[0, 2]))
    np.testing.assert_array_equal(np.asarray(t[0, 2]), np.asarray(t0[0, 2]))


def test_assemble_placement_is_assemble_with_what_the_solve_placed():
    """``assemble_placement`` hands on what ``forward`` computes: the final poses, ``placed`` and
    ``placement_score``; the anchor is among the placed parts, padded slots never are, a part left
    unplaced keeps the network's pose, and the same parts are placed when every part is moved by
    its own uniformly random rotation."""
    from jax_assembly.model import assemble_placement
    params = _lift_contact(ja.init_params(jax.random.PRNGKey(0), REGISTER))
    b = bar_samples(2, P=3, N=40, seed=5, min_parts=3)
    pts = jnp.concatenate([jnp.asarray(b["points"]), jnp.zeros((2, 1, 40, 3))], 1)
    mask = jnp.concatenate([jnp.asarray(b["mask"]), jnp.zeros((2, 1), bool)], 1)
    R, t, placed, score = assemble_placement(params, pts, mask, REGISTER)
    fwd = jax.jit(lambda x, m: forward(params, x, m, REGISTER))
    out = fwd(pts, mask)
    # the same computation, compiled with and without the library's CPU options: float32 roundings
    for a, k in ((R, "rot"), (t, "trans"), (score, "placement_score")):
        np.testing.assert_allclose(np.asarray(a), np.asarray(out[k]), atol=1e-4, rtol=1e-4)
    np.testing.assert_array_equal(np.asarray(placed), np.asarray(out["placed"]))
    anchor = np.asarray(metrics.anchor_index(pts, mask))
    assert np.asarray(placed)[np.arange(2), anchor].all() and not np.asarray(placed)[:, 3].any()
    left = ~np.asarray(placed) & np.asarray(mask)
    np.testing.assert_allclose(np.asarray(out["rot"])[left], np.asarray(out["rot_net"])[left], atol=1e-5)
    moved = pts
    for i in range(2):
        for p in range(3):
            Q = g.random_rotation(jax.random.PRNGKey(70 + 3 * i + p))
            moved = moved.at[i, p].set(moved[i, p] @ Q.T)
    np.testing.assert_array_equal(np.asarray(fwd(moved, mask)["placed"]), np.asarray(placed))
