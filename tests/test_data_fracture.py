"""Multi-part fractures: exact partition, watertight connected pieces, merging rules."""
import manifold3d as mf
import numpy as np
import pytest
import trimesh

from jax_assembly.data import fracture as fr
from jax_assembly.data.meshutil import from_arrays, mesh_volume, to_arrays
from jax_assembly.data.shapes import make_shape


def _check_pieces(solid, pieces, min_fraction):
    total = solid.volume()
    vols = []
    for verts, faces in pieces:
        mesh = trimesh.Trimesh(verts, faces, process=False)
        assert mesh.is_watertight and mesh.is_winding_consistent
        assert len(from_arrays(verts, faces).decompose()) == 1
        vols.append(mesh_volume(verts, faces))
    # the pieces partition the object: volumes add up to boolean precision
    np.testing.assert_allclose(sum(vols), total, rtol=1e-6)
    assert min(vols) >= min_fraction * total
    return vols


@pytest.mark.parametrize("wall_noise", [0.0, 0.02])
@pytest.mark.parametrize("category", ["Mug", "Ring"])
def test_fracture_partitions_the_object(category, wall_noise):
    solid = make_shape(category, np.random.default_rng(5))
    result = fr.fracture(solid, 6, np.random.default_rng(1), min_parts=2, max_parts=8,
                         min_volume_fraction=0.02, wall_noise=wall_noise)
    assert result is not None
    pieces, seeds = result
    assert 2 <= len(pieces) <= 8 and seeds.shape == (6, 3)
    _check_pieces(solid, pieces, 0.02)


@pytest.mark.parametrize("wall_noise", [0.0, 0.02])
def test_max_parts_is_enforced_by_merging(wall_noise):
    """12 cells merged down to 5 pieces. Uniting the meshes of face-sharing cells (what the
    generator did before 1.2) left coincident vertices that an OBJ reader merges into a
    non-manifold mesh: on this cube every such merge failed the read-back check."""
    solid = mf.Manifold.cube((1.0, 1.0, 1.0), center=True)
    pieces, _ = fr.fracture(solid, 12, np.random.default_rng(2), min_parts=2, max_parts=5, wall_noise=wall_noise)
    assert len(pieces) == 5
    _check_pieces(solid, pieces, 0.0)
    for verts, faces in pieces:
        assert fr.written_mesh_problem(verts, faces) == ""


def test_twenty_pieces_are_supported():
    solid = mf.Manifold.cube((1.0, 0.6, 0.4), center=True)
    pieces, _ = fr.fracture(solid, 20, np.random.default_rng(3), max_parts=20, min_volume_fraction=0.005)
    assert 15 <= len(pieces) <= 20
    _check_pieces(solid, pieces, 0.005)


def test_planar_voronoi_pieces_are_the_voronoi_cells():
    solid = mf.Manifold.cube((1.0, 1.0, 1.0), center=True)
    seeds = np.array([[-0.25, -0.25, 0.0], [0.25, -0.25, 0.0], [0.0, 0.3, 0.1]])
    pieces = fr.voronoi_pieces(solid, seeds, np.random.default_rng(0))
    for k, piece in enumerate(pieces):
        verts, _ = to_arrays(piece)
        d = np.linalg.norm(verts[:, None, :] - seeds[None], axis=-1)  # [V, K]
        # every vertex of cell k is at least as close to seed k as to any other seed
        assert np.all(d[:, k] <= d.min(1) + 1e-9)


def test_small_fragment_merges_into_its_largest_contact_neighbour():
    big_a = mf.Manifold.cube((1.0, 1.0, 1.0))                        # x in [0, 1]
    big_b = mf.Manifold.cube((1.0, 1.0, 1.0)).translate((1.0, 0, 0))  # x in [1, 2]
    # a small box on top, touching A over 0.1 x 0.1 and B over 0.05 x 0.1
    small = mf.Manifold.cube((0.15, 0.1, 0.1)).translate((0.9, 0.0, 1.0))
    total = 2.0 + small.volume()
    assert fr.next_merge([big_a, small, big_b], total, min_volume_fraction=0.01, max_parts=10) == (1, 0)
    assert fr.next_merge([big_b, small, big_a], total, min_volume_fraction=0.01, max_parts=10) == (1, 2)
    # nothing to do once every fragment is large enough and there are few enough
    assert fr.next_merge([big_a, small, big_b], total, min_volume_fraction=1e-4, max_parts=10) is None
    # too many parts: the smallest merges even though it is large enough
    assert fr.next_merge([big_a, small, big_b], total, min_volume_fraction=1e-4, max_parts=2) == (1, 0)


def test_isolated_fragment_that_is_not_debris_is_an_error():
    a = mf.Manifold.cube((1.0, 1.0, 1.0))
    far = mf.Manifold.cube((0.1, 0.1, 0.1)).translate((5.0, 0, 0))
    with pytest.raises(fr.FractureError):
        fr.next_merge([a, far], 1.001, min_volume_fraction=0.01, max_parts=5)


def test_grouped_cells_are_the_voronoi_diagram_of_the_groups():
    """A group's piece is the set of points whose nearest seed is in the group, computed
    without uniting meshes, so it reads back as one closed solid."""
    solid = mf.Manifold.cube((1.0, 1.0, 1.0), center=True)
    seeds = np.array([[-0.25, -0.25, 0.0], [0.25, -0.25, 0.0], [0.0, 0.3, 0.1], [0.3, 0.3, -0.2]])
    groups = [[0, 1], [2], [3]]
    pieces = fr.voronoi_pieces(solid, seeds, np.random.default_rng(0), groups=groups)
    assert len(pieces) == 3
    np.testing.assert_allclose(sum(p.volume() for p in pieces), 1.0, rtol=1e-9)
    probe = np.random.default_rng(1).uniform(-0.5, 0.5, (400, 3))
    nearest = np.argmin(np.linalg.norm(probe[:, None] - seeds[None], axis=-1), axis=1)
    owner = np.array([next(g for g, grp in enumerate(groups) if k in grp) for k in nearest])
    for g, piece in enumerate(pieces):
        verts, faces = to_arrays(piece)
        assert fr.written_mesh_problem(verts, faces) == ""
        inside = trimesh.Trimesh(verts, faces).contains(probe)
        margin = np.sort(np.linalg.norm(probe[:, None] - seeds[None], axis=-1), axis=1)
        clear = margin[:, 1] - margin[:, 0] > 1e-3  # not on a wall
        np.testing.assert_array_equal(inside[clear], (owner == g)[clear])


def test_interior_points_are_inside():
    solid = make_shape("Bowl", np.random.default_rng(0))
    pts = fr.interior_points(solid, 50, np.random.default_rng(0))
    mesh = trimesh.Trimesh(*to_arrays(solid), process=False)
    assert pts.shape == (50, 3) and mesh.contains(pts).all()


def test_every_written_piece_reads_back_as_one_closed_solid(tmp_path, monkeypatch):
    """A few hundred fracture pieces and a few dozen mating parts over all 14 categories, on
    coarse meshes (12 segments per revolution, a 16-point noise grid) so the booleans are fast,
    read back from their OBJ files with trimesh: each must be a closed, consistently oriented
    volume of one body, above the volume floor. With the in-memory acceptance check alone
    (before pieces were judged as written) seeds 5-7 here left 8-19 of about 340 fracture
    pieces as two bodies touching at a vertex, which reads back as not watertight."""
    from jax_assembly.data import generate as gen, shapes
    monkeypatch.setattr(shapes, "_SEG", 12)
    monkeypatch.setattr(gen, "_SHAPE_CACHE", {})
    monkeypatch.setattr(fr, "_NOISE_GRID_MAX", 16)
    kw = dict(val_fraction=0.0, test_fraction=0.0, workers=1, progress=False)
    gen.generate_benchmark("fracture", tmp_path, 14, seed=6, cuts_per_shape=4, min_parts=4, max_parts=8, **kw)
    gen.generate_benchmark("mating", tmp_path, 14, seed=6, cuts_per_shape=2, **kw)
    _assert_pieces_are_closed_solids(tmp_path, 300, 40)


def _assert_pieces_are_closed_solids(root, fracture_pieces, mating_parts):
    """Every piece file under ``root`` read back with trimesh: a closed, consistently oriented
    volume of one body, above its task's volume floor; at least the given counts, and pieces
    of all 14 categories."""
    from pathlib import Path

    from jax_assembly.data import cuts, shapes
    from jax_assembly.data.meshutil import read_obj
    for task, floor, expect in (("fracture", 0.02, fracture_pieces), ("mating", cuts.MIN_VOLUME_FRACTION, mating_parts)):
        files = sorted(Path(root, task).rglob("piece_*.obj"))
        assert len(files) >= expect, (task, len(files))
        assert {p.parent.parent.parent.name for p in files} == set(shapes.CATEGORIES), task
        for path in files:
            total = mesh_volume(*read_obj(path.parent.parent / "object.obj"))
            mesh = trimesh.load(path, force="mesh")
            assert mesh.is_volume, path
            assert len(mesh.split(only_watertight=False)) == 1, path
            assert mesh.volume >= floor * total * (1 - 1e-9), path


def test_pieces_at_the_real_resolution_read_back_as_closed_solids(tmp_path):
    """The same check at the benchmark's own mesh resolution (nothing lowered), one sample per
    category and task: a fracture into 2..8 pieces and a two-part cut of each of the 14."""
    from jax_assembly.data import generate as gen
    kw = dict(val_fraction=0.0, test_fraction=0.0, workers=1, progress=False)
    gen.generate_benchmark("fracture", tmp_path, 14, seed=11, cuts_per_shape=1, min_parts=2, max_parts=8, **kw)
    gen.generate_benchmark("mating", tmp_path, 14, seed=11, cuts_per_shape=1, **kw)
    _assert_pieces_are_closed_solids(tmp_path, 14 * 2, 14 * 2)
