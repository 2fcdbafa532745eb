"""Fracture-surface (contact) labels, their loss and the contact head (``model.contact_head``)."""
import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial import cKDTree

import jax_assembly as ja
from jax_assembly import geometry as g
from jax_assembly import losses
from jax_assembly.config import ModelConfig
from jax_assembly.model import forward
from jax_assembly.testing import float32_atol

N = 40
CFG = ModelConfig(encoder="fa", k=6, feat_dim=8, fa_channels=8, fa_width=16, corr=False, rot_head="vn_svd",
                  head_trans="vector", vn_head_channels=(8, 4), head_hidden=16, recon=False, adv=False, te=False,
                  contact_head=True)


def test_labels_match_a_kd_tree_over_the_other_valid_parts():
    rng = np.random.default_rng(0)
    B, P = 3, 4
    pts = rng.uniform(-0.1, 0.1, (B, P, N, 3)).astype(np.float32)
    pts[:, :, :, 0] += np.arange(P)[None, :, None] * 0.21  # cubes side by side along x, 0.01 apart
    mask = np.array([[1, 1, 1, 1], [1, 1, 1, 0], [1, 1, 0, 0]], bool)
    radius = 0.06
    got = np.asarray(losses.contact_labels(jnp.asarray(pts), jnp.asarray(mask), radius))
    assert got.shape == (B, P, N)
    for b in range(B):
        for p in range(P):
            others = [q for q in range(P) if q != p and mask[b, q]]
            if not mask[b, p]:
                assert not got[b, p].any()
                continue
            d = cKDTree(pts[b, others].reshape(-1, 3)).query(pts[b, p])[0]
            np.testing.assert_array_equal(got[b, p], d < radius, err_msg=f"object {b} part {p}")
    # the slabs' facing sides touch; the labels are neither empty nor everything
    assert 0.02 < got[mask].mean() < 0.9


def test_pair_labels_match_a_kd_tree_part_by_part_and_their_union_is_the_labels():
    """``pair_contact_labels[b, i, j]``: the points of part i within the radius of part j, against
    a kd-tree on part j alone; nothing for padded parts or i == j; their ``any`` over j is
    :func:`contact_labels`. Cubes side by side along x: the middle ones meet both neighbours,
    with different points."""
    rng = np.random.default_rng(1)
    B, P = 2, 4
    pts = rng.uniform(-0.1, 0.1, (B, P, N, 3)).astype(np.float32)
    pts[:, :, :, 0] += np.arange(P)[None, :, None] * 0.21
    mask = np.array([[1, 1, 1, 1], [1, 1, 1, 0]], bool)
    radius = 0.06
    got = np.asarray(losses.pair_contact_labels(jnp.asarray(pts), jnp.asarray(mask), radius))
    assert got.shape == (B, P, P, N)
    for b in range(B):
        for i in range(P):
            for j in range(P):
                if i == j or not (mask[b, i] and mask[b, j]):
                    assert not got[b, i, j].any(), (b, i, j)
                    continue
                d = cKDTree(pts[b, j]).query(pts[b, i])[0]
                np.testing.assert_array_equal(got[b, i, j], d < radius, err_msg=f"object {b} parts {i}, {j}")
    assert got[0, 1, 0].any() and got[0, 1, 2].any() and not (got[0, 1, 0] & got[0, 1, 2]).any()
    assert not got[0, 0, 2].any()                                       # cubes two apart do not meet
    union = np.asarray(losses.contact_labels(jnp.asarray(pts), jnp.asarray(mask), radius))
    np.testing.assert_array_equal(got.any(axis=2), union)


def test_loss_by_hand():
    """Two parts of two points; labels [[1, 0], [0, 0]] and the second part padded: the mean of
    -log s(x) over the one contact point and of -log(1 - s(x)) over the other valid point."""
    logits = jnp.array([[[2.0, -1.0], [5.0, 5.0]]])
    labels = jnp.array([[[True, False], [False, False]]])
    mask = jnp.array([[True, False]])
    want = 0.5 * (np.log1p(np.exp(-2.0)) + np.log1p(np.exp(-1.0)))
    np.testing.assert_allclose(float(losses.contact_loss(logits, labels, mask)), want, rtol=1e-6)
    # right and confident is near zero; wrong and confident is large
    assert float(losses.contact_loss(jnp.array([[[20.0, -20.0], [0.0, 0.0]]]), labels, mask)) < 1e-6
    assert float(losses.contact_loss(jnp.array([[[-20.0, 20.0], [0.0, 0.0]]]), labels, mask)) > 19.0


@pytest.fixture(scope="module", params=[0, 12], ids=["linear", "mlp"])
def head(request):
    cfg = dataclasses.replace(CFG, contact_mlp=request.param)
    params = ja.init_params(jax.random.PRNGKey(0), cfg)
    return params, jax.jit(lambda pts, m: forward(params, pts, m, cfg)["contact_logits"])


def test_contact_logits_are_invariant_to_the_part_pose(head):
    params, fwd = head
    key = jax.random.PRNGKey(1)
    pts = jax.random.normal(key, (1, 2, N, 3)) * jnp.array([0.2, 0.12, 0.06])
    mask = jnp.ones((1, 2), bool)
    ref = fwd(pts, mask)
    assert ref.shape == (1, 2, N) and float(jnp.std(ref[0, 0])) > 1e-3   # point-wise, not a constant
    tol = float32_atol(float(jnp.max(jnp.abs(ref))), depth=8, width=N)
    for s in range(3):
        Q = g.random_rotation(jax.random.PRNGKey(10 + s))
        moved = pts.at[0, 0].set(pts[0, 0] @ Q.T + jnp.array([0.3, -0.2, 0.5]))
        chex.assert_trees_all_close(fwd(moved, mask), ref, atol=tol, rtol=0)
    # reordering a part's points reorders its logits
    perm = jax.random.permutation(jax.random.PRNGKey(3), N)
    chex.assert_trees_all_close(fwd(pts.at[0, 0].set(pts[0, 0, perm]), mask)[0, 0], ref[0, 0, perm], atol=tol, rtol=0)


def _objective(cfg):
    """Initial parameters, a batch of 2 objects (one with a padded slot) in their true poses, and
    the jitted generator loss of ``cfg`` on it."""
    from jax_assembly.train import objective
    params = ja.init_params(jax.random.PRNGKey(0), cfg)
    pts = jax.random.normal(jax.random.PRNGKey(2), (2, 3, N, 3)) * 0.1
    mask = jnp.array([[True, True, True], [True, True, False]])
    batch = {"points": jnp.where(mask[..., None, None], pts, 0.0), "mask": mask,
             "rot": jnp.broadcast_to(jnp.eye(3), (2, 3, 3, 3)), "trans": jnp.zeros((2, 3, 3))}
    return params, batch, mask, jax.jit(lambda p: objective.generator_loss(p, batch, jax.random.PRNGKey(1), cfg))


def test_the_objective_trains_the_head():
    from jax_assembly.train import objective
    cfg = ja.Config(model=CFG, loss=ja.config.LossConfig(contact=1.0, contact_radius=0.1))
    params, batch, mask, loss = _objective(cfg)
    total, (terms, _) = loss(params)
    assert "contact" in terms and 0.3 < float(terms["contact"]) < 2.0
    grads = jax.grad(lambda p: loss(p)[0])(params)
    assert float(jnp.max(jnp.abs(grads["gen"]["encoder"]["contact"]["w"]))) > 0
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree_util.tree_leaves(grads))
    # the weight 0 leaves the term out; the head alone changes no pose
    off = dataclasses.replace(cfg, loss=dataclasses.replace(cfg.loss, contact=0.0))
    assert "contact" not in objective.generator_loss(params, batch, jax.random.PRNGKey(1), off)[1][0]
    plain = dataclasses.replace(CFG, contact_head=False)
    pp = {"gen": dict(params["gen"], encoder={k: v for k, v in params["gen"]["encoder"].items() if k != "contact"}),
          "disc": {}}
    a, b = forward(params, batch["points"], mask, CFG), forward(pp, batch["points"], mask, plain)
    chex.assert_trees_all_close(a["rot"], b["rot"], atol=1e-5, rtol=0)


def test_refuses_encoders_without_point_features():
    with pytest.raises(ValueError, match="contact_head"):
        ja.init_params(jax.random.PRNGKey(0), dataclasses.replace(CFG, encoder="vn"))
    with pytest.raises(ValueError, match="contact_mlp"):
        ja.init_params(jax.random.PRNGKey(0), dataclasses.replace(CFG, contact_head=False, contact_mlp=8))
