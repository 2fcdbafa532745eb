"""jax_assembly.batch_norm: masked statistics, the mapped-axis form, running averages, equivariance.

(Parity with the release's VNBatchNorm and nn.BatchNorm1d is in tests/test_release_parity.py.)
"""
import jax
import jax.numpy as jnp
import numpy as np

from jax_assembly import batch_norm
from scipy.spatial.transform import Rotation
from jax_assembly.testing import float32_atol, rotate_vectors

_vn_apply = jax.jit(batch_norm.vn_apply, static_argnums=(3,))     # train is static


def _params(seed, c):
    rng = np.random.default_rng(seed)
    f = lambda a: jnp.asarray(a, jnp.float32)
    params = {"gamma": f(0.5 + rng.uniform(size=c)), "beta": f(0.2 * rng.normal(size=c))}
    stats = {"mean": f(rng.uniform(size=c)), "var": f(0.5 + rng.uniform(size=c))}
    return params, stats


def _normal(seed, shape, scale=1.0):
    return jnp.asarray(scale * np.random.default_rng(seed).normal(size=shape), jnp.float32)


def test_scalar_train_mode_matches_numpy():
    """Biased variance in the normalisation, unbiased in the running average (PyTorch's rule)."""
    params, stats = _params(0, 4)
    y = np.random.default_rng(1).normal(size=(5, 7, 4))
    out, new = batch_norm.apply(params, stats, jnp.asarray(y, jnp.float32), train=True, momentum=0.3)
    flat = y.reshape(-1, 4)
    want = (y - flat.mean(0)) / np.sqrt(flat.var(0) + batch_norm.EPS) * np.asarray(params["gamma"]) \
        + np.asarray(params["beta"])
    np.testing.assert_allclose(out, want, atol=float32_atol(np.abs(want).max(), depth=3, width=35))
    np.testing.assert_allclose(new["mean"], 0.7 * np.asarray(stats["mean"]) + 0.3 * flat.mean(0), atol=1e-6)
    np.testing.assert_allclose(new["var"], 0.7 * np.asarray(stats["var"]) + 0.3 * flat.var(0, ddof=1), atol=1e-6)
    out_eval, same = batch_norm.apply(params, stats, jnp.asarray(y, jnp.float32), train=False)
    assert same is stats
    want_eval = (y - np.asarray(stats["mean"])) / np.sqrt(np.asarray(stats["var"]) + batch_norm.EPS) \
        * np.asarray(params["gamma"]) + np.asarray(params["beta"])
    np.testing.assert_allclose(out_eval, want_eval, atol=float32_atol(np.abs(want_eval).max(), depth=3))


def test_masked_entries_do_not_change_the_statistics():
    """Padded parts (mask False) with any content: the valid parts' outputs and the running
    averages are those of the valid parts alone."""
    params, stats = _params(2, 5)
    x = _normal(3, (4, 9, 5, 3))                  # 4 parts x 9 points
    junk = _normal(4, (2, 9, 5, 3), 100.0)
    mask = jnp.array([True, True, True, True, False, False])
    full, new_full = _vn_apply(params, stats, jnp.concatenate([x, junk]), True, mask)
    alone, new_alone = _vn_apply(params, stats, x, True)
    atol = float32_atol(float(jnp.max(jnp.abs(alone))), depth=3, width=36)
    np.testing.assert_allclose(full[:4], alone, atol=atol)
    for k in ("mean", "var"):
        np.testing.assert_allclose(new_full[k], new_alone[k], atol=1e-5)
    # a per-point mask ([B, N]) as well
    pmask = jnp.ones((4, 9), bool).at[:, 7:].set(False)
    part, _ = _vn_apply(params, stats, x, True, pmask)
    ref, _ = _vn_apply(params, stats, x[:, :7], True)
    np.testing.assert_allclose(part[:, :7], ref, atol=atol)


def test_mapped_axis_statistics_equal_the_batched_ones():
    """Parts encoded one at a time under ``vmap(axis_name=...)`` share the batch statistics."""
    params, stats = _params(5, 3)
    x = _normal(6, (4, 6, 3, 3))
    mask = jnp.array([True, False, True, True])
    batched, new_b = _vn_apply(params, stats, x, True, mask)
    one = lambda xi, mi: batch_norm.vn_apply(params, stats, xi, True, jnp.broadcast_to(mi, xi.shape[:1]),
                                             axis_name="parts")
    mapped, new_m = jax.jit(jax.vmap(one, axis_name="parts"))(x, mask)
    np.testing.assert_allclose(mapped, batched, atol=float32_atol(float(jnp.max(jnp.abs(batched))), 3, 24))
    for k in ("mean", "var"):
        np.testing.assert_allclose(new_m[k][0], new_b[k], atol=1e-5)


def test_vn_batch_norm_is_equivariant():
    params, stats = _params(7, 4)
    x = _normal(8, (3, 10, 4, 3))
    Qs = jnp.asarray(Rotation.random(3, random_state=9).as_matrix(), jnp.float32)   # uniform on SO(3)
    xq = jax.vmap(lambda Q: rotate_vectors(x, Q))(Qs)
    for train in (True, False):
        y, _ = _vn_apply(params, stats, x, train)
        yqs, _ = jax.vmap(lambda v: _vn_apply(params, stats, v, train))(xq)
        for Q, yq in zip(Qs, yqs):
            np.testing.assert_allclose(yq, rotate_vectors(y, Q), atol=float32_atol(float(jnp.max(jnp.abs(y))), 4, 30))
