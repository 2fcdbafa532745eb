import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jax_assembly import graph


def _knn_np(x, k, mask=None):
    d = ((x[:, None] - x[None]) ** 2).sum(-1)
    if mask is not None:
        d[:, ~mask] = np.inf
    return np.argsort(d, axis=1, kind="stable")[:, :k]


def test_knn_matches_bruteforce():
    rng = np.random.default_rng(0)
    for n, d, k in [(100, 3, 20), (64, 63, 8), (30, 3, 30)]:
        x = rng.normal(size=(n, d)).astype(np.float32)
        idx = np.asarray(graph.knn(jnp.asarray(x), k))
        ref = _knn_np(x.astype(np.float64), k)
        # compare as sets per row (ties are measure-zero for continuous data)
        assert np.array_equal(np.sort(idx, 1), np.sort(ref, 1))
        assert np.all(idx[:, 0] == np.arange(n))  # self first


def test_knn_mask_never_selects_padded_points():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(50, 3)).astype(np.float32)
    mask = np.zeros(50, bool)
    mask[rng.choice(50, 30, replace=False)] = True
    idx = np.asarray(graph.knn(jnp.asarray(x), 10, jnp.asarray(mask)))
    assert mask[idx].all()
    ref = _knn_np(x.astype(np.float64), 10, mask)
    assert np.array_equal(np.sort(idx[mask], 1), np.sort(ref[mask], 1))
    # fewer valid points than k: still only valid neighbours
    few = np.zeros(50, bool)
    few[:3] = True
    idx = np.asarray(graph.knn(jnp.asarray(x), 10, jnp.asarray(few)))
    assert few[idx].all()


def test_knn_vmaps_over_parts():
    x = jax.random.normal(jax.random.PRNGKey(0), (4, 40, 3))
    idx = jax.jit(jax.vmap(lambda p: graph.knn(p, 5)))(x)
    for p in range(4):
        np.testing.assert_array_equal(np.asarray(idx[p]), np.asarray(graph.knn(x[p], 5)))


def test_knn_vectors_flattens():
    x = jax.random.normal(jax.random.PRNGKey(1), (40, 7, 3))
    np.testing.assert_array_equal(np.asarray(graph.knn_vectors(x, 6)), np.asarray(graph.knn(x.reshape(40, 21), 6)))


def test_knn_rejects_bad_k():
    with pytest.raises(ValueError, match="k must be"):
        graph.knn(jnp.zeros((5, 3)), 6)


def test_edge_features_layout_and_values():
    x = jax.random.normal(jax.random.PRNGKey(2), (12, 4, 3))
    idx = graph.knn_vectors(x, 5)
    e = graph.edge_features(x, idx)
    assert e.shape == (12, 5, 8, 3)
    i, s = 3, 2
    j = int(idx[i, s])
    np.testing.assert_allclose(np.asarray(e[i, s, :4]), np.asarray(x[j] - x[i]), atol=1e-6)
    np.testing.assert_allclose(np.asarray(e[i, s, 4:]), np.asarray(x[i]), atol=1e-6)


def test_edge_features_permutation_equivariant():
    x = jax.random.normal(jax.random.PRNGKey(3), (30, 2, 3))
    perm = np.random.default_rng(0).permutation(30)
    e = graph.edge_features(x, graph.knn_vectors(x, 6))
    ep = graph.edge_features(x[perm], graph.knn_vectors(x[perm], 6))
    # permuting the points permutes the rows; neighbour order is by distance, so it is kept
    np.testing.assert_allclose(np.asarray(ep), np.asarray(e[perm]), atol=1e-6)


def test_edge_linear_equals_linear_of_edge_features():
    k1, k2 = jax.random.split(jax.random.PRNGKey(4))
    x = jax.random.normal(k1, (25, 5, 3))
    w = jax.random.normal(k2, (7, 10))
    idx = graph.knn_vectors(x, 8)
    ref = jnp.einsum("oc,nkcd->nkod", w, graph.edge_features(x, idx))
    out = graph.edge_linear(w, x, idx)
    np.testing.assert_allclose(np.asarray(out), np.asarray(ref), atol=1e-5)
    # and its gradient
    f1 = lambda x: jnp.sum(jnp.sin(graph.edge_linear(w, x, idx)))
    f2 = lambda x: jnp.sum(jnp.sin(jnp.einsum("oc,nkcd->nkod", w, graph.edge_features(x, idx))))
    np.testing.assert_allclose(np.asarray(jax.grad(f1)(x)), np.asarray(jax.grad(f2)(x)), atol=1e-4)


def test_neighbor_max_value_and_gradient_match_the_gather_then_max():
    key = jax.random.PRNGKey(7)
    y = jax.random.normal(key, (3, 40, 5))                                # 3 sets, N=40, C=5
    pts = jax.random.normal(jax.random.PRNGKey(8), (3, 40, 3))
    idx = jax.vmap(lambda p: graph.knn(p, 6))(pts)
    idx = idx.at[:, :, -1].set(idx[:, :, 0])                              # a repeated neighbour too
    ref = lambda y: jnp.max(jax.vmap(graph.gather_neighbors)(y, idx), axis=2)
    got = lambda y: jax.vmap(graph.neighbor_max)(y, idx)
    np.testing.assert_array_equal(np.asarray(jax.jit(got)(y)), np.asarray(ref(y)))
    w = jax.random.normal(jax.random.PRNGKey(9), (3, 40, 5))
    g_ref = jax.grad(lambda y: jnp.sum(jnp.sin(ref(y)) * w))(y)
    g_got = jax.jit(jax.grad(lambda y: jnp.sum(jnp.sin(got(y)) * w)))(y)
    np.testing.assert_allclose(np.asarray(g_got), np.asarray(g_ref), atol=1e-6)
    assert float(jnp.abs(g_ref).sum()) > 0


def test_neighbor_max_ties_go_to_the_first_neighbour_also_under_a_shared_graph_vmap():
    # hand-made: point 0's neighbours (2, 1, 3) hold the values (5, 5, 1) in channel 0, (0, 7, 7) in channel 1;
    # the first maximal neighbour in idx order takes the gradient: point 2 in channel 0, point 1 in channel 1
    y = jnp.array([[0.0, 0.0], [5.0, 7.0], [5.0, 0.0], [1.0, 7.0]])
    idx = jnp.array([[2, 1, 3], [0, 0, 0], [0, 0, 0], [0, 0, 0]], jnp.int32)
    g = jax.grad(lambda y: jnp.sum(graph.neighbor_max(y, idx)[0] * jnp.array([1.0, 10.0])))(y)
    want = np.zeros((4, 2), np.float32)
    want[2, 0], want[1, 1] = 1.0, 10.0
    np.testing.assert_array_equal(np.asarray(g), want)
    # four feature sets on one graph (the frame-averaged encoder's branches): same as each alone
    ys = jax.random.normal(jax.random.PRNGKey(3), (4, 30, 6))
    idx = graph.knn(jax.random.normal(jax.random.PRNGKey(4), (30, 3)), 5)
    w = jax.random.normal(jax.random.PRNGKey(5), (4, 30, 6))
    loss = lambda op: lambda ys: jnp.sum(jnp.cos(jax.vmap(op, in_axes=(0, None))(ys, idx)) * w)
    plain = lambda y, i: jnp.max(graph.gather_neighbors(y, i), axis=1)
    np.testing.assert_allclose(np.asarray(jax.jit(jax.grad(loss(graph.neighbor_max)))(ys)),
                               np.asarray(jax.grad(loss(plain))(ys)), atol=1e-6)
