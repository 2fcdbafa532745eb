"""NSM two-part cuts: heightfields, slab, acceptance rule, exact partition."""
import manifold3d as mf
import numpy as np
import pytest
import trimesh

from jax_assembly.data import cuts
from jax_assembly.data.meshutil import from_arrays, mesh_volume


def test_heightfield_functions_match_the_nsm_definitions():
    x, y = np.array([0.1, -0.2, 0.3]), np.array([0.05, 0.4, -0.1])
    np.testing.assert_allclose(cuts.heightfield("planar", {}, x, y), 5 * x + 8 * y)
    p = {"a": 45.0, "b": 55.0, "w": 0.015}
    np.testing.assert_allclose(cuts.heightfield("sine", p, x, y), 0.015 * np.sin(45 * x + 55 * y))
    np.testing.assert_allclose(cuts.heightfield("parabolic", {"a": 6.0, "b": 9.0}, x, y), 6 * x**2 + 9 * y**2)
    sq = cuts.heightfield("square", {"h": 0.05, "t": 0.2}, np.array([0.05, 0.15, 0.25]), 0.0)
    np.testing.assert_allclose(sq, [0.05, 0.0, 0.05])
    pulse = cuts.heightfield("pulse", {"h": 0.07, "w0": 0.1, "w1": 0.06}, np.array([0.0, 0.04, 0.06, 0.0]),
                             np.array([0.0, 0.0, 0.0, 0.04]))
    np.testing.assert_allclose(pulse, [0.07, 0.07, 0.0, 0.0])


@pytest.mark.parametrize("cut_type", cuts.CUT_TYPES)
def test_drawn_parameters_lie_in_the_nsm_ranges(cut_type):
    ranges = {"sine": {"a": (40, 60), "b": (40, 60), "w": (0.01, 0.02)},
              "parabolic": {"a": (5, 20), "b": (5, 20)},
              "square": {"h": (0.01, 0.1), "t": (0.1, 0.2)},
              "pulse": {"h": (0.01, 0.1), "w0": (0.05, 0.1), "w1": (0.05, 0.1)}, "planar": {}}[cut_type]
    rng = np.random.default_rng(0)
    for _ in range(50):
        params = cuts.draw_cut_params(cut_type, rng)
        assert set(params) == set(ranges)
        for k, (lo, hi) in ranges.items():
            assert lo <= params[k] <= hi


def test_flat_slab_is_a_closed_box_of_the_expected_volume():
    lin = np.linspace(-0.5, 0.5, 11) * 3.0
    verts, faces = cuts.slab_arrays(np.zeros((11, 11)), lin, 2.0)
    mesh = trimesh.Trimesh(verts, faces, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent
    np.testing.assert_allclose(mesh_volume(verts, faces), 3.0 * 3.0 * 2.0, rtol=1e-12)


def test_haar_rotation_is_a_proper_rotation():
    rng = np.random.default_rng(0)
    for _ in range(20):
        R = cuts.haar_rotation(rng)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)


@pytest.mark.parametrize(
    "volumes, comps, ok",
    [
        ((0.5, 0.5), (1, 1), True),
        ((0.25, 0.75), (1, 1), True),  # exactly at the threshold is kept
        ((0.2499, 0.7501), (1, 1), False),
        ((0.9, 0.1), (1, 1), False),
        ((0.5, 0.5), (1, 2), False),
        ((0.5, 0.5), (0, 1), False),
        ((0.3, 0.3, 0.4), (1, 1, 1), False),
    ],
)
def test_acceptance_rule(volumes, comps, ok):
    accepted, reason = cuts.cut_acceptable(volumes, comps, 1.0)
    assert accepted is ok
    assert (reason == "") is ok


def _u_shape():
    """A U: two vertical arms on a base bar, 1 x 0.2 x 1."""
    base = mf.Manifold.cube((1.0, 0.2, 0.2))
    arm = mf.Manifold.cube((0.2, 0.2, 1.0))
    return base + arm + arm.translate((0.8, 0.0, 0.0))


def test_a_cut_that_splits_one_side_in_two_is_rejected_by_the_rule():
    solid = _u_shape()
    # pose the object so the planar cut n.x = 0 becomes the plane z = 0.6 through both arms:
    # the side above it is the two arm tips (2 components)
    n = np.array([-5.0, -8.0, 1.0]) / np.sqrt(90.0)
    a, b = cuts.cut_in_two(solid, "planar", {}, _rot_to_horizontal_plane(), -0.6 * n)
    comps = [len(a.decompose()), len(b.decompose())]
    assert sorted(comps) == [1, 2]
    ok, reason = cuts.cut_acceptable([a.volume(), b.volume()], comps, solid.volume())
    assert not ok and "2 connected components" in reason


def _rot_to_horizontal_plane():
    """Rotation R0 with R0 @ z = n, the planar cut's normal (-5, -8, 1)/|.|."""
    n = np.array([-5.0, -8.0, 1.0]) / np.sqrt(90.0)
    z = np.array([0.0, 0.0, 1.0])
    v, c = np.cross(z, n), float(z @ n)
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1 + c)


@pytest.mark.parametrize("cut_type", cuts.CUT_TYPES)
def test_accepted_cut_partitions_the_object(cut_type):
    solid = mf.Manifold.cube((1.0, 0.8, 0.6), center=True)
    result = cuts.mating_cut(solid, cut_type, np.random.default_rng(4))
    assert result is not None
    vols = []
    for verts, faces in result.parts:
        mesh = trimesh.Trimesh(verts, faces, process=False)
        assert mesh.is_watertight and mesh.is_winding_consistent
        assert len(from_arrays(verts, faces).decompose()) == 1
        vols.append(mesh_volume(verts, faces))
    total = solid.volume()
    np.testing.assert_allclose(sum(vols), total, rtol=1e-9)
    assert min(vols) >= 0.25 * total
    # parts stay in the object's frame: inside its bounding box
    for verts, _ in result.parts:
        assert np.all(np.abs(verts) <= np.array([0.5, 0.4, 0.3]) + 1e-9)
    assert result.meta["cut_type"] == cut_type and result.meta["tries"] >= 1


def test_cut_gives_up_after_max_tries():
    # a long thin rod far from the origin can never be cut with both sides >= 25%
    solid = mf.Manifold.cube((0.05, 0.05, 0.05)).translate((3.0, 3.0, 3.0))
    assert cuts.mating_cut(solid, "planar", np.random.default_rng(0), max_tries=3) is None
