"""SO(3) equivariance / invariance of every VN layer under Haar-random rotations (float32, atol 1e-5)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jax_assembly import testing as jt
from jax_assembly import ops, vn

ATOL = 1e-5
SEEDS = [0, 1, 2]


def _feat(seed, shape):
    # unit-scale, non-degenerate random features
    return jax.random.normal(jax.random.PRNGKey(100 + seed), shape, jnp.float32)


def _params(seed):
    return jax.random.PRNGKey(seed)


@pytest.mark.parametrize("seed", SEEDS)
def test_linear_equivariant(seed):
    p = vn.linear_init(_params(seed), 8, 5)
    x = _feat(seed, (64, 8, 3))
    jt.assert_equivariant(lambda x: vn.linear_apply(p, x), x, jax.random.PRNGKey(seed), atol=ATOL)
    assert vn.linear_apply(p, x).shape == (64, 5, 3)


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("share", [False, True])
def test_leaky_relu_equivariant(seed, share):
    p = vn.leaky_relu_init(_params(seed), 6, share=share)
    x = _feat(seed, (64, 6, 3))
    jt.assert_equivariant(lambda x: vn.leaky_relu_apply(p, x), x, jax.random.PRNGKey(seed), atol=ATOL)


def test_leaky_relu_hand_computed():
    x = jnp.array([[[1.0, 1.0, 0.0]]])
    # d along +x: <x, d> > 0 -> passes unchanged
    out = vn.directional_leaky_relu(x, jnp.array([[[1.0, 0.0, 0.0]]]), 0.2)
    np.testing.assert_allclose(np.asarray(out), np.asarray(x), atol=1e-6)
    # d along -x: the x-component is removed, then mixed with 0.2 x
    out = vn.directional_leaky_relu(x, jnp.array([[[-1.0, 0.0, 0.0]]]), 0.2)
    np.testing.assert_allclose(np.asarray(out), [[[0.2, 1.0, 0.0]]], atol=1e-5)


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("mode", vn.NORM_MODES)
def test_norm_equivariant(seed, mode):
    p = vn.norm_init(7)
    p = {"gamma": p["gamma"] * 1.5, "beta": p["beta"] + 0.3}
    x = _feat(seed, (50, 7, 3))
    jt.assert_equivariant(lambda x: vn.norm_apply(p, x, mode), x, jax.random.PRNGKey(seed), atol=ATOL)


def test_instance_norm_standardises_norms_and_respects_mask():
    p = vn.norm_init(4)
    x = _feat(0, (30, 4, 3)) * jnp.arange(1, 5.0)[None, :, None]
    y = vn.norm_apply(p, x, "instance")
    # signed new norm: the projection of y on the direction of x
    n = jnp.sum(y * x, -1) / jnp.linalg.norm(x, axis=-1)
    np.testing.assert_allclose(np.asarray(jnp.mean(n, 0)), 0.0, atol=1e-4)  # beta = 0: signed norms centred
    np.testing.assert_allclose(np.asarray(jnp.std(n, 0)), 1.0, atol=1e-3)
    # masked statistics: garbage in padded rows does not change valid outputs
    mask = jnp.arange(30) < 20
    x2 = x.at[20:].set(1e3)
    np.testing.assert_allclose(
        np.asarray(vn.norm_apply(p, x2, "instance", mask)[:20]),
        np.asarray(vn.norm_apply(p, x[:20], "instance")),
        atol=1e-5,
    )


def test_rms_norm_is_a_per_channel_rescale():
    p = {"gamma": jnp.array([1.0, 2.0, 0.5]), "beta": jnp.zeros(3)}
    x = _feat(1, (40, 3, 3))
    y = vn.norm_apply(p, x, "instance_rms")
    rms = jnp.sqrt(jnp.mean(jnp.sum(y * y, -1), 0))
    np.testing.assert_allclose(np.asarray(rms), [1.0, 2.0, 0.5], rtol=1e-4)
    # directions unchanged, and small vectors stay small (no amplification)
    ratio = jnp.linalg.norm(y, axis=-1) / jnp.linalg.norm(x, axis=-1)
    np.testing.assert_allclose(np.asarray(ratio / ratio[:1]), 1.0, rtol=1e-5)
    yl = vn.norm_apply(p, x, "layer_rms")
    rms_l = jnp.sqrt(jnp.mean(jnp.sum(yl * yl, -1) / p["gamma"] ** 2, -1))
    np.testing.assert_allclose(np.asarray(rms_l), 1.0, rtol=1e-4)


def _to_last(x):
    return jnp.swapaxes(x, -1, -2)


@pytest.mark.parametrize("mode", vn.NORM_MODES)
def test_channels_last_layout_computes_the_same(mode):
    key = jax.random.PRNGKey(7)
    p = vn.block_init(key, 6, 5)
    x = _feat(3, (20, 4, 6, 3))
    ref = vn.block_apply(p, x, mode)
    out = vn.block_apply(p, _to_last(x), mode, vec_axis=-2)
    np.testing.assert_allclose(np.asarray(_to_last(out)), np.asarray(ref), atol=1e-5)
    q = vn.max_pool_init(key, 6)
    np.testing.assert_allclose(np.asarray(_to_last(vn.max_pool_apply(q, _to_last(x[0]), vec_axis=-2))),
                               np.asarray(vn.max_pool_apply(q, x[0])), atol=1e-6)
    s = vn.std_feature_init(key, 6)
    inv, frame = vn.std_feature_apply(s, x[0, 0], "layer")
    inv2, frame2 = vn.std_feature_apply(s, _to_last(x[0, 0]), "layer", vec_axis=-2)
    np.testing.assert_allclose(np.asarray(_to_last(inv2)), np.asarray(inv), atol=1e-5)
    np.testing.assert_allclose(np.asarray(_to_last(frame2)), np.asarray(frame), atol=1e-5)
    with pytest.raises(ValueError, match="vec_axis"):
        vn.linear_apply(p["lin"], x, vec_axis=0)


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("share", [False, True])
def test_block_equivariant(seed, share):
    p = vn.block_init(_params(seed), 6, 9, share=share)
    x = _feat(seed, (40, 10, 6, 3))  # points x neighbours x channels
    for mode in ("instance", "instance_rms"):
        jt.assert_equivariant(lambda x: vn.block_apply(p, x, mode), x, jax.random.PRNGKey(seed), atol=ATOL)
        jt.assert_equivariant(lambda x: _to_last(vn.block_apply(p, _to_last(x), mode, vec_axis=-2)), x,
                              jax.random.PRNGKey(seed), atol=ATOL)
    x1 = _feat(seed, (6, 3))
    for mode in ("layer", "layer_rms"):
        jt.assert_equivariant(lambda x: vn.block_apply(p, x, mode), x1, jax.random.PRNGKey(seed), atol=ATOL)


@pytest.mark.parametrize("seed", SEEDS)
def test_pooling_equivariant(seed):
    x = _feat(seed, (32, 5, 3))
    mask = jnp.arange(32) < 20
    key = jax.random.PRNGKey(seed)
    jt.assert_equivariant(lambda x: vn.mean_pool(x), x, key, atol=ATOL)
    jt.assert_equivariant(lambda x: vn.mean_pool(x, mask=mask), x, key, atol=ATOL)
    p = vn.max_pool_init(_params(seed), 5)
    jt.assert_equivariant(lambda x: vn.max_pool_apply(p, x), x, key, atol=ATOL)
    jt.assert_equivariant(lambda x: vn.max_pool_apply(p, x, mask=mask), x, key, atol=ATOL)


def test_pooling_masks():
    x = _feat(0, (10, 2, 3))
    mask = jnp.arange(10) < 4
    np.testing.assert_allclose(np.asarray(vn.mean_pool(x, mask=mask)), np.asarray(x[:4].mean(0)), atol=1e-6)
    p = vn.max_pool_init(_params(0), 2)
    out = vn.max_pool_apply(p, x.at[4:].set(1e3), mask=mask)
    ref = vn.max_pool_apply(p, x[:4])
    np.testing.assert_allclose(np.asarray(out), np.asarray(ref), atol=1e-6)
    # each pooled vector is one of the inputs
    for c in range(2):
        assert np.min(np.abs(np.asarray(x[:4, c]) - np.asarray(out[c])).sum(-1)) < 1e-6


@pytest.mark.parametrize("seed", SEEDS)
def test_std_feature_invariant_and_frame_equivariant(seed):
    p = vn.std_feature_init(_params(seed), 16)
    x = _feat(seed, (16, 3))
    key = jax.random.PRNGKey(seed)
    jt.assert_invariant(lambda x: vn.std_feature_apply(p, x)[0], x, key, atol=ATOL)
    jt.assert_equivariant(lambda x: vn.std_feature_apply(p, x)[1], x, key, atol=ATOL)
    # per-point version with instance norm
    xp = _feat(seed, (30, 16, 3))
    jt.assert_invariant(lambda x: vn.std_feature_apply(p, x, "instance")[0], xp, key, atol=ATOL)
    inv, frame = vn.std_feature_apply(p, x)
    assert inv.shape == (16, 3) and frame.shape == (3, 3)


def test_invariant_norms():
    x = _feat(0, (20, 4, 3))
    jt.assert_invariant(vn.invariant_norms, x, jax.random.PRNGKey(0), atol=ATOL)


def test_helpers_detect_broken_equivariance():
    # a bias breaks equivariance: the helper must notice
    p = vn.linear_init(_params(0), 4, 4)
    x = _feat(0, (10, 4, 3))
    with pytest.raises(AssertionError, match="equivariance"):
        jt.assert_equivariant(lambda x: vn.linear_apply(p, x) + 0.1, x, jax.random.PRNGKey(0), atol=ATOL)


def test_gradients_finite_at_zero_input():
    p = vn.block_init(_params(0), 3, 4)
    x = jnp.zeros((10, 3, 3))
    gr = jax.grad(lambda p: jnp.sum(vn.block_apply(p, x, "instance") ** 2))(p)
    assert all(np.all(np.isfinite(np.asarray(l))) for l in jax.tree_util.tree_leaves(gr))


def test_wrong_channel_count_is_a_clear_error():
    p = vn.linear_init(_params(0), 4, 4)
    with pytest.raises(ValueError, match="vector channels"):
        vn.linear_apply(p, jnp.zeros((10, 5, 3)))
    with pytest.raises(ValueError, match="norm mode"):
        vn.norm_apply(vn.norm_init(4), jnp.zeros((10, 4, 3)), "batch")


@pytest.mark.parametrize("vec_axis", [-1, -2])
@pytest.mark.parametrize("shared", [False, True])
def test_leaky_relu_custom_gradient_matches_autodiff(vec_axis, shared):
    k = jax.random.split(jax.random.PRNGKey(5), 3)
    shape = (40, 6, 3) if vec_axis == -1 else (40, 3, 6)
    dshape = list(shape)
    if shared:
        dshape[vec_axis - 1 if vec_axis == -1 else -1] = 1
    x = jax.random.normal(k[0], shape)
    d = jax.random.normal(k[1], tuple(dshape))
    w = jax.random.normal(k[2], shape)
    f = lambda x, d: jnp.sum(vn.directional_leaky_relu(x, d, 0.2, vec_axis) * w)
    f_ref = lambda x, d: jnp.sum(vn._leaky(x, d, 0.2, vec_axis) * w)
    for got, ref in zip(jax.grad(f, (0, 1))(x, d), jax.grad(f_ref, (0, 1))(x, d)):
        np.testing.assert_allclose(np.asarray(got), np.asarray(ref), atol=1e-5)


def test_channel_mixing_custom_gradient_matches_autodiff():
    k = jax.random.split(jax.random.PRNGKey(6), 3)
    x = jax.random.normal(k[0], (5, 7, 3, 4))
    w = jax.random.normal(k[1], (6, 4))
    dy = jax.random.normal(k[2], (5, 7, 3, 6))
    got = jax.grad(lambda x, w: jnp.sum(ops.matmul_last(x, w) * dy), (0, 1))(x, w)
    ref = jax.grad(lambda x, w: jnp.sum((x @ w.T) * dy), (0, 1))(x, w)
    for a, b in zip(got, ref):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-4)


@pytest.mark.parametrize("mode,share,vec_axis", [("instance_rms", True, -2), ("instance_rms", True, -1), ("none", True, -2),
                                                 ("instance", True, -2), ("instance_rms", False, -2)])
def test_block_mean_equals_the_mean_of_the_block(mode, share, vec_axis):
    # float64: the factored mean (fast path: shared direction, rescaling norm) and the fallback both
    # equal block_apply then the mean over points, in value and in gradient (inputs and parameters)
    with jax.enable_x64(True):
        p = jax.tree_util.tree_map(lambda a: a.astype(jnp.float64), vn.block_init(_params(3), 7, 11, share=share))
        p["norm"]["gamma"] = p["norm"]["gamma"] * 1.7
        x = jax.random.normal(jax.random.PRNGKey(4), (40, 7, 3), jnp.float64)
        if vec_axis == -2:
            x = jnp.swapaxes(x, -1, -2)
        ref = lambda p, x: jnp.mean(vn.block_apply(p, x, mode, vec_axis=vec_axis), axis=0)
        got = lambda p, x: vn.block_mean_apply(p, x, mode, vec_axis=vec_axis)
        np.testing.assert_allclose(np.asarray(got(p, x)), np.asarray(ref(p, x)), rtol=0, atol=1e-13)
        loss = lambda f: lambda p, x: jnp.sum(jnp.sin(3.0 * f(p, x)))
        g_ref, g_got = jax.grad(loss(ref), (0, 1))(p, x), jax.grad(loss(got), (0, 1))(p, x)
        for a, b in zip(jax.tree_util.tree_leaves(g_got), jax.tree_util.tree_leaves(g_ref)):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=1e-12)
        assert float(jnp.abs(ref(p, x)).max()) > 1e-2
        # the factored form is what runs on the fast path: the N x 11 x 3 block output is never built
        hlo = jax.jit(got).lower(p, x).as_text()
        assert ("40x11x3" in hlo or "40x3x11" in hlo) == (mode == "instance" or not share)
