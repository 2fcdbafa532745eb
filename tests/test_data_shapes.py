"""Procedural shapes: watertight, oriented, normalised, single component, modest size."""
import numpy as np
import pytest
import trimesh

from jax_assembly.data.meshutil import to_arrays, volume_centroid
from jax_assembly.data.shapes import CATEGORIES, MIN_WALL, make_shape


@pytest.mark.parametrize("category", CATEGORIES)
def test_shape_is_a_normalised_watertight_solid(category):
    for seed in range(2):
        solid = make_shape(category, np.random.default_rng([7, seed]))
        verts, faces = to_arrays(solid)
        mesh = trimesh.Trimesh(verts, faces, process=False)
        assert mesh.is_watertight and mesh.is_winding_consistent
        assert mesh.volume > 0
        assert len(solid.decompose()) == 1
        extent = verts.max(0) - verts.min(0)
        np.testing.assert_allclose(extent.max(), 1.0, atol=1e-9)
        np.testing.assert_allclose(volume_centroid(verts, faces), 0.0, atol=1e-9)
        assert len(faces) <= 6000, f"{category}: {len(faces)} faces"


def test_shapes_are_deterministic_and_vary_with_the_seed():
    a = to_arrays(make_shape("Vase", np.random.default_rng(1)))[0]
    b = to_arrays(make_shape("Vase", np.random.default_rng(1)))[0]
    c = to_arrays(make_shape("Vase", np.random.default_rng(2)))[0]
    np.testing.assert_array_equal(a, b)
    assert a.shape != c.shape or not np.allclose(a, c)


def test_vessel_wall_has_real_thickness():
    # A horizontal ray through the side of a cup crosses the wall twice per side; the
    # entry/exit distance is the wall thickness, which must be at least MIN_WALL.
    solid = make_shape("Cup", np.random.default_rng(3))
    mesh = trimesh.Trimesh(*to_arrays(solid), process=False)
    z = 0.0  # mid-height of the (centred) cup
    hits, _, _ = mesh.ray.intersects_location([[-2.0, 0.0, z]], [[1.0, 0.0, 0.0]])
    xs = np.sort(hits[:, 0])
    assert len(xs) == 4, xs
    assert xs[1] - xs[0] >= MIN_WALL * 0.99 and xs[3] - xs[2] >= MIN_WALL * 0.99


def test_unknown_category_is_a_clear_error():
    with pytest.raises(ValueError, match="unknown category 'Spaceship'"):
        make_shape("Spaceship", np.random.default_rng(0))
