"""``model.norm="batch"``: the VN encoder with the release's batch norm, its running averages in
the train state (updated by the train step, checkpointed, used by evaluation and inference)."""
import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import bar_samples, tiny_config

import jax_assembly as ja
from jax_assembly import batch_norm, geometry, release, vn
from jax_assembly.batch import BATCH_KEYS
from jax_assembly.model import forward, init_params
from jax_assembly.model.norm_state import NORM_LAYERS, encode_parts_batch_norm, init_stats
from jax_assembly.testing import float32_atol
from jax_assembly.train import Checkpointer, create_state, load_checkpoint, make_train_step

CFG = tiny_config()
MODEL = dataclasses.replace(CFG.model, norm="batch", adv=False, recon=False)   # te stays: whole shapes in the step
CONFIG = dataclasses.replace(CFG, model=MODEL)
N = 32
DEPTH = 12  # layers of sums from the points to F (six blocks, their norms, the pools)


def _tol(want, width=N * MODEL.k, conditioning=1.0):
    return float32_atol(max(1e-3, float(np.max(np.abs(np.asarray(want))))), depth=DEPTH, width=width,
                        conditioning=conditioning)


def _close(got, want, what, **kw):
    chex.assert_trees_all_close(jnp.asarray(got), jnp.asarray(want), rtol=0.0, atol=_tol(want, **kw),
                                custom_message=what)


def _random_stats(key):
    """Running averages away from PyTorch's start (so that a test can tell them from the batch's)."""
    stats = init_stats(MODEL)
    leaves, tree = jax.tree_util.tree_flatten(stats)
    ks = jax.random.split(key, len(leaves))
    leaves = [jax.random.uniform(k, a.shape, jnp.float32, 0.5, 2.0) for k, a in zip(ks, leaves)]
    return jax.tree_util.tree_unflatten(tree, leaves)


def _parts(seed, n=3):
    pts = jax.random.normal(jax.random.PRNGKey(seed), (n, N, 3)) * jnp.array([0.3, 0.15, 0.08])
    return pts - jnp.mean(pts, axis=1, keepdims=True)


@pytest.fixture(scope="module")
def enc():
    return init_params(jax.random.PRNGKey(0), MODEL)["gen"]


@pytest.fixture(scope="module")
def apply_bn(enc):
    return jax.jit(lambda stats, pts, mask, train: encode_parts_batch_norm(enc["encoder"], stats, pts, mask, MODEL,
                                                                           train), static_argnums=3)


def test_train_and_eval_mode_match_the_release_batch_norm(enc, monkeypatch):
    """The encoder's F and updated running averages, in train mode (statistics of the batch) and
    eval mode (the running averages), against the release's VN_DGCNN as jax_assembly.release
    builds it on jax_assembly.batch_norm (its layout, its epsilons) -- the function the parity
    tests compare with the release itself (tests/test_release_parity.py runs this path on the
    release's own outputs too)."""
    monkeypatch.setattr(vn, "EPS", release.RELEASE_EPS)   # the release's leaky-ReLU epsilon, both sides
    stats = _random_stats(jax.random.PRNGKey(1))
    pts, mask = _parts(2), jnp.ones((3,), bool)
    ref_stats = {"encoder": dict(stats["encoder"], std={"b1": batch_norm.init(MODEL.f // 2)[1],
                                                       "b2": batch_norm.init(MODEL.f // 4)[1]})}
    ref_params = {"encoder": enc["encoder"], "g_proj": enc["g_proj"]}

    def both(p, s, x):   # one compilation for both modes
        return [encode_parts_batch_norm(p, s, x, mask, MODEL, train) for train in (True, False)]

    def both_ref(p, s, x):
        return [release.vn_dgcnn_apply(p, s, x, MODEL.k, train) for train in (True, False)]

    got, ref = jax.jit(both)(enc["encoder"], stats, pts), jax.jit(both_ref)(ref_params, ref_stats, pts)
    for train, (F, _, new), (F_ref, _, _, new_ref) in zip((True, False), got, ref):
        _close(F, F_ref, f"F, train={train}")
        for name in NORM_LAYERS:
            for key in ("mean", "var"):
                _close(new["encoder"][name][key], new_ref["encoder"][name][key], f"{name}.{key}, train={train}")
    # eval mode returns the running averages unchanged; train mode moves every one of them
    chex.assert_trees_all_equal(got[1][2], stats)
    for name in NORM_LAYERS:
        assert float(jnp.min(jnp.abs(got[0][2]["encoder"][name]["var"] - stats["encoder"][name]["var"]))) > 1e-4, name


def test_padded_parts_do_not_change_the_statistics(apply_bn):
    """A batch with a padded slot (any points, mask False) gives the statistics and the valid parts'
    features of the batch without it; marked valid, the same slot changes them."""
    stats = init_stats(MODEL)
    pts = _parts(3)
    junk = 5.0 * _parts(4, n=1)
    F2, _, s2 = apply_bn(stats, pts[:2], jnp.ones((2,), bool), True)
    F3, _, s3 = apply_bn(stats, jnp.concatenate([pts[:2], junk]), jnp.array([True, True, False]), True)
    chex.assert_trees_all_close(s3, s2, rtol=float32_atol(1.0, depth=DEPTH, width=2 * N * MODEL.k), atol=0.0)
    _close(F3[:2], F2, "valid parts' F")
    _, _, s_in = apply_bn(stats, jnp.concatenate([pts[:2], junk]), jnp.ones((3,), bool), True)
    assert float(jnp.max(jnp.abs(s_in["encoder"]["conv1"]["mean"] - s2["encoder"]["conv1"]["mean"]))) > 1e-3


def test_eval_mode_uses_the_running_averages_and_no_other_part(apply_bn):
    """Eval mode: a part's F does not depend on the other parts of the batch (fixed affine maps),
    but does depend on the running averages; train mode's does depend on the batch."""
    stats = _random_stats(jax.random.PRNGKey(5))
    a, b = _parts(6), _parts(7)
    batch_1 = jnp.concatenate([a[:1], b[1:]])
    batch_2 = jnp.concatenate([a[:1], 3.0 * b[1:]])
    ones = jnp.ones((3,), bool)
    Fe1, Fe2 = apply_bn(stats, batch_1, ones, False)[0], apply_bn(stats, batch_2, ones, False)[0]
    _close(Fe2[0], Fe1[0], "eval-mode F of the shared part")
    Ft1, Ft2 = apply_bn(stats, batch_1, ones, True)[0], apply_bn(stats, batch_2, ones, True)[0]
    assert float(jnp.max(jnp.abs(Ft1[0] - Ft2[0]))) > 100 * _tol(Ft1[0])
    Fo = apply_bn(init_stats(MODEL), batch_1, ones, False)[0]
    assert float(jnp.max(jnp.abs(Fo[0] - Fe1[0]))) > 100 * _tol(Fe1[0])


@pytest.mark.parametrize("train", [False, True])
def test_encoder_is_equivariant_with_every_part_turned_by_its_own_rotation(apply_bn, train):
    """Norms are rotation invariant, so the batch statistics do not change when each part of the
    batch is turned by its own uniform random rotation: in both modes every part's F turns with
    it, its invariant factor stays, and the updated running averages are the same."""
    stats = _random_stats(jax.random.PRNGKey(8))
    pts, mask = _parts(9), jnp.ones((3,), bool)
    Q = geometry.random_rotation(jax.random.PRNGKey(10), (3,))
    F, inv, s = apply_bn(stats, pts, mask, train)
    Fq, invq, sq = apply_bn(stats, jnp.einsum("pij,pnj->pni", Q, pts), mask, train)
    _close(Fq, jnp.einsum("pij,pfj->pfi", Q, F), f"F equivariant, train={train}")
    _close(invq, inv, f"inv invariant, train={train}", conditioning=10.0)
    chex.assert_trees_all_close(sq, s, rtol=float32_atol(1.0, depth=DEPTH, width=3 * N * MODEL.k), atol=1e-7)


def test_train_step_updates_and_checkpoint_restores_the_running_averages(tmp_path):
    """The jitted train step writes the running averages of its forward pass (the batch's valid
    parts; the translation embedding's whole shapes add nothing) into params["stats"]; neither
    optimiser holds them; a checkpoint restores them exactly; evaluation and assemble use them."""
    data = bar_samples(4, seed=0)
    batch = {k: jnp.asarray(data[k]) for k in BATCH_KEYS}
    assert MODEL.te and not bool(np.all(data["mask"]))   # the whole shapes and a padded slot are exercised
    state = create_state(jax.random.PRNGKey(0), CONFIG)
    assert set(state.params) == {"gen", "disc", "stats"} and not state.params["disc"]
    n_gen = sum(a.size for a in jax.tree_util.tree_leaves(state.params["gen"]))
    assert sum(a.size for a in jax.tree_util.tree_leaves(state.opt_gen) if a.ndim) == 2 * n_gen  # Adam's mu, nu only
    want = jax.jit(lambda p: forward(p, batch["points"], batch["mask"], MODEL, train=True)["stats"])(state.params)
    state = make_train_step(CONFIG)(state, batch)[0]
    chex.assert_trees_all_close(state.params["stats"], want, rtol=float32_atol(1.0, depth=DEPTH, width=3 * N * 6),
                                atol=0.0)
    init = init_stats(MODEL)
    assert float(jnp.max(jnp.abs(state.params["stats"]["encoder"]["conv6"]["var"] - init["encoder"]["conv6"]["var"]))) > 1e-3
    ck = Checkpointer(str(tmp_path), CONFIG)
    ck.save(state)
    init = jax.tree_util.tree_map(jnp.asarray, init)
    got = ck.restore_latest(state.replace(params=dict(state.params, stats=init)))   # a template with other stats
    ck.close()
    equal = lambda a, b: all(np.array_equal(x, y) for x, y in zip(jax.tree_util.tree_leaves(a),
                                                                  jax.tree_util.tree_leaves(b)))
    assert jax.tree_util.tree_structure(got.params) == jax.tree_util.tree_structure(state.params)
    assert equal(got.params["stats"], state.params["stats"])
    params, config = load_checkpoint(str(tmp_path))   # for inference: the same parameters and averages
    assert config == CONFIG and equal(params, state.params)
    # inference reads the running averages: other averages, other poses
    t = ja.assemble(params, data["points"], data["mask"], config)[1]
    t_other = ja.assemble(dict(params, stats=init), data["points"], data["mask"], config)[1]
    assert float(jnp.max(jnp.abs(t_other - t))) > 1e-4


def test_batch_norm_needs_the_vn_encoder_unchunked():
    for bad in (dict(encoder="fa"), dict(encoder_chunk=2), dict(object_pose=True)):
        with pytest.raises(ValueError, match="norm='batch'"):
            init_params(jax.random.PRNGKey(0), dataclasses.replace(MODEL, **bad))
    params = init_params(jax.random.PRNGKey(0), MODEL)
    with pytest.raises(ValueError, match="params\\['stats'\\]"):
        forward({"gen": params["gen"], "disc": params["disc"]}, jnp.zeros((1, 2, N, 3)), jnp.ones((1, 2), bool), MODEL)
