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


def test_adversarial_terms():
    s_fake, s_real = jnp.array([0.0, 0.5]), jnp.array([1.0, 0.0])
    assert float(losses.generator_adversarial_loss(s_fake)) == pytest.approx((1.0 + 0.5) / 2)
    assert float(losses.discriminator_adversarial_loss(s_fake, s_real)) == pytest.approx(0.25 + 0.5)
