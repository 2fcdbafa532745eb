"""Loaders: Breaking Bad / NSM / plain-folder layouts, batch contract, determinism, rotation
modes, padding, limits, caching, prefetch, and every bad-input case (skip vs strict)."""
import os
import warnings

import numpy as np
import pytest
import trimesh

import jax_assembly.data as L
from jax_assembly.data import fragment_files
from jax_assembly.data.meshutil import write_obj


def _box(path, lo, hi):
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    mesh = trimesh.creation.box(extents=hi - lo)
    mesh.apply_translation((lo + hi) / 2)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_obj(path, mesh.vertices, mesh.faces)


def _cube_pieces(folder, split):
    """The unit cube [-0.5, 0.5]^3 cut into octants / halves / quarters."""
    if split == "octants":
        cells = [((x, y, z), (x + 0.5, y + 0.5, z + 0.5)) for x in (-0.5, 0) for y in (-0.5, 0) for z in (-0.5, 0)]
    elif split == "halves":
        cells = [((-0.5, -0.5, -0.5), (0.0, 0.5, 0.5)), ((0.0, -0.5, -0.5), (0.5, 0.5, 0.5))]
    else:  # quarters
        cells = [((x, y, -0.5), (x + 0.5, y + 0.5, 0.5)) for x in (-0.5, 0) for y in (-0.5, 0)]
    for n, (lo, hi) in enumerate(cells):
        _box(folder / f"piece_{n}.obj", lo, hi)
    return cells


@pytest.fixture
def bb(tmp_path):
    """Tiny Breaking Bad layout: 3 Box shapes and 1 Plate shape, with split files."""
    root = tmp_path / "bb"
    _cube_pieces(root / "everyday/Box/cube_0/fractured_0", "octants")
    _cube_pieces(root / "everyday/Box/cube_0/fractured_1", "halves")
    _cube_pieces(root / "everyday/Box/cube_0/mode_0", "quarters")
    _cube_pieces(root / "everyday/Box/cube_1/fractured_0", "halves")
    _cube_pieces(root / "everyday/Box/cube_2/fractured_0", "quarters")
    _cube_pieces(root / "everyday/Plate/plate_0/fractured_0", "halves")
    (root / "everyday.train.txt").write_text(
        "everyday/Box/cube_0\neveryday/Box/cube_1\neveryday/Plate/plate_0\n")
    (root / "everyday.val.txt").write_text("everyday/Box/cube_2\n")
    return root


def _reposed(s):
    n = int(s["num_parts"])
    return np.einsum("pij,pnj->pni", s["rot"][:n], s["points"][:n]) + s["trans"][:n, None]


def test_breaking_bad_layout_and_batch_contract(bb):
    ds = L.load_breaking_bad(bb, "everyday", "train", num_points=64, max_parts=8)
    assert len(ds) == 5  # cube_0: 3 samples (fractured_0, fractured_1, mode_0), cube_1: 1, plate_0: 1
    assert ds.categories == ["Box", "Plate"]
    ids = sorted(r.sample_id for r in ds.records)
    assert ids[0] == "everyday/Box/cube_0/fractured_0" and "everyday/Box/cube_0/mode_0" in ids
    b = next(ds.batches(4, epoch=0))
    assert b["points"].dtype == np.float32 and b["points"].shape == (4, 8, 64, 3)
    assert b["mask"].dtype == bool and b["mask"].shape == (4, 8)
    assert b["rot"].dtype == np.float32 and b["rot"].shape == (4, 8, 3, 3)
    assert b["trans"].dtype == np.float32 and b["trans"].shape == (4, 8, 3)
    assert b["num_parts"].dtype == np.int32 and b["num_parts"].shape == (4,)
    assert b["category"].shape == (4,) and b["sample_id"].shape == (4,)
    assert b["category"].dtype.kind == "U" and b["sample_id"].dtype.kind == "U"
    np.testing.assert_array_equal(b["mask"].sum(1), b["num_parts"])
    assert set(L.load_breaking_bad(bb, "everyday", "val", max_parts=8).categories) == {"Box"}


def test_gt_pose_reassembles_parts_onto_the_cube(bb):
    ds = L.load_breaking_bad(bb, "everyday", "train", num_points=200, max_parts=8, seed=3)
    for i in range(len(ds)):
        s = ds.sample(i, epoch=2, with_canonical=True)
        y = _reposed(s)
        np.testing.assert_allclose(y, s["canonical"][: len(y)], atol=1e-5)
        # on the surface of some piece box and inside the cube
        assert np.abs(y).max() <= 0.5 + 1e-5
        on_plane = np.min(np.abs(np.abs(y)[..., None] - np.array([0.0, 0.5])), axis=-1)  # [n, N, 3]
        assert np.all(on_plane.min(-1) <= 1e-5)
        # the input points are centred: GT translation is each part's point mean
        n = int(s["num_parts"])
        np.testing.assert_allclose(s["points"][:n].mean(1), 0.0, atol=1e-5)
        np.testing.assert_allclose(s["trans"][:n], s["canonical"][:n].mean(1), atol=1e-5)


def test_whole_object_samples_are_the_union_of_the_pieces(bb):
    """``whole_object``: one part per sample, ``num_points // n`` points from each of the n pieces
    (the remainder to the first ones), centred and turned as one; the GT pose puts the points back
    on the cube's surface, and the part-count filter still counts the pieces."""
    ds = L.load_breaking_bad(bb, "everyday", "train", num_points=70, max_parts=8, seed=1, whole_object=True)
    assert len(ds) == 5
    for i in range(len(ds)):
        s = ds.sample(i, epoch=1, with_canonical=True)
        assert s["points"].shape == (1, 70, 3) and s["mask"].tolist() == [True] and s["num_parts"] == 1
        y = s["points"][0] @ s["rot"][0].T + s["trans"][0]
        np.testing.assert_allclose(y, s["canonical"][0], atol=1e-5)
        np.testing.assert_allclose(s["points"][0].mean(0), 0.0, atol=1e-5)
        np.testing.assert_allclose(np.linalg.det(s["rot"][0]), 1.0, atol=1e-5)
        assert abs(np.abs(y).max() - 0.5) < 1e-5                # on the unit cube's surface
        # the pieces of cube_0/fractured_0 are octants: 70 // 8 = 8 points each, 6 get one more
        # (the points come piece by piece, in the order of the piece files)
        if ds.records[i].sample_id.endswith("cube_0/fractured_0"):
            cells = [((x, y_, z), (x + 0.5, y_ + 0.5, z + 0.5)) for x in (-0.5, 0) for y_ in (-0.5, 0) for z in (-0.5, 0)]
            start = 0
            for k, (lo, hi) in zip([9] * 6 + [8] * 2, cells):
                seg = y[start:start + k]
                assert np.all(seg >= np.array(lo) - 1e-5) and np.all(seg <= np.array(hi) + 1e-5)
                start += k
    filtered = L.load_breaking_bad(bb, "everyday", "train", min_parts=3, max_parts=4, whole_object=True)
    assert [r.sample_id for r in filtered.records] == ["everyday/Box/cube_0/mode_0"]
    assert filtered.sample(0)["points"].shape == (1, 512, 3)
    with pytest.raises(ValueError, match="num_points >= max_parts"):
        L.load_breaking_bad(bb, "everyday", "train", num_points=4, max_parts=8, whole_object=True)


def test_sampling_is_area_weighted():
    # a 1 x 1 x 0.01 slab: the two big faces hold ~99.6 % of the area
    mesh = trimesh.creation.box(extents=(1.0, 1.0, 0.01))
    surf = fragment_files._Surface(L.Fragment("slab", np.asarray(mesh.vertices), np.asarray(mesh.faces)))
    pts = surf.sample(20000, np.random.default_rng(0))
    frac_big = np.mean(np.isclose(np.abs(pts[:, 2]), 0.005, atol=1e-9))
    assert abs(frac_big - 2.0 / 2.04) < 0.005
    # uniform over a big face: each quadrant gets a quarter (+- 5 sigma)
    top = pts[np.isclose(pts[:, 2], 0.005)]
    q = np.mean((top[:, 0] > 0) & (top[:, 1] > 0))
    assert abs(q - 0.25) < 5 * np.sqrt(0.25 * 0.75 / len(top))


def test_padding_and_masks(bb):
    ds = L.load_breaking_bad(bb, "everyday", "train", num_points=32, min_parts=2, max_parts=8)
    i = next(k for k, r in enumerate(ds.records) if r.sample_id.endswith("cube_1/fractured_0"))
    s = ds.sample(i)
    assert s["num_parts"] == 2 and s["mask"].tolist() == [True] * 2 + [False] * 6
    assert np.all(s["points"][2:] == 0) and np.all(s["trans"][2:] == 0)
    np.testing.assert_array_equal(s["rot"][2:], np.broadcast_to(np.eye(3), (6, 3, 3)))
    assert np.all(np.abs(s["points"][:2]).sum(-1) > 0)


def test_part_count_filter(bb):
    ds = L.load_breaking_bad(bb, "everyday", "train", min_parts=3, max_parts=4)
    assert sorted(r.sample_id for r in ds.records) == ["everyday/Box/cube_0/mode_0"]
    assert ds.skipped.filtered["part_count"] == 4 and ds.skipped.total == 0


def test_determinism_per_seed_epoch_index(bb):
    kw = dict(num_points=48, max_parts=8)
    a = L.load_breaking_bad(bb, "everyday", "train", seed=1, **kw)
    b = L.load_breaking_bad(bb, "everyday", "train", seed=1, **kw)
    c = L.load_breaking_bad(bb, "everyday", "train", seed=2, **kw)
    ba, bb_ = next(a.batches(5, epoch=3)), next(b.batches(5, epoch=3))
    for k in ba:
        np.testing.assert_array_equal(ba[k], bb_[k])
    other_epoch = next(a.batches(5, epoch=4))
    assert not np.array_equal(ba["points"], other_epoch["points"])
    assert not np.array_equal(ba["points"], next(c.batches(5, epoch=3))["points"])
    # the same sample differs between epochs (new points, poses and part order)
    s0, s1 = a.sample(0, epoch=0), a.sample(0, epoch=1)
    assert not np.allclose(s0["rot"], s1["rot"])
    # batch order is shuffled per epoch, and every sample appears once
    orders = [np.concatenate([x["sample_id"] for x in a.batches(2, epoch=e, prefetch=0)]) for e in range(4)]
    assert all(sorted(o) == sorted(orders[0]) and len(o) == 5 for o in orders)
    assert len({tuple(o) for o in orders}) > 1


def test_part_order_is_shuffled(bb):
    ds = L.load_breaking_bad(bb, "everyday", "train", num_points=64, max_parts=8, rotation="none")
    i = next(k for k, r in enumerate(ds.records) if r.sample_id.endswith("cube_0/fractured_0"))
    firsts = {tuple(np.sign(ds.sample(i, epoch=e)["trans"][0])) for e in range(12)}
    assert len(firsts) > 1  # different octants come first in different epochs


def test_prefetch_gives_the_same_batches_and_drop_last(bb):
    ds = L.load_breaking_bad(bb, "everyday", "train", num_points=32, max_parts=8)
    plain = list(ds.batches(2, epoch=1, prefetch=0))
    threaded = list(ds.batches(2, epoch=1, prefetch=3, threads=2))
    assert len(plain) == 3 and [len(b["num_parts"]) for b in plain] == [2, 2, 1]
    for p, t in zip(plain, threaded):
        for k in p:
            np.testing.assert_array_equal(p[k], t[k])
    dropped = list(ds.batches(2, epoch=1, drop_last=True))
    assert [len(b["num_parts"]) for b in dropped] == [2, 2] and ds.num_batches(2, drop_last=True) == 2
    resumed = list(ds.batches(2, epoch=1, start=1))  # mid-epoch resume skips batch 0 without sampling it
    assert len(resumed) == 2
    for p, r in zip(plain[1:], resumed):
        for k in p:
            np.testing.assert_array_equal(p[k], r[k])
    it = ds.batches(1, epoch=0, prefetch=2)
    next(it)
    it.close()  # closing early must not hang


@pytest.mark.parametrize("mode", ["z", "none", "so3"])
def test_rotation_modes(bb, mode):
    ds = L.load_breaking_bad(bb, "everyday", "train", num_points=16, max_parts=8, rotation=mode)
    rots = np.concatenate([ds.sample(i, e)["rot"][: ds.sample(i, e)["num_parts"]]
                           for i in range(len(ds)) for e in range(3)])
    np.testing.assert_allclose(rots @ np.swapaxes(rots, 1, 2), np.broadcast_to(np.eye(3), rots.shape), atol=1e-6)
    np.testing.assert_allclose(np.linalg.det(rots), 1.0, atol=1e-6)
    z_fixed = np.allclose(rots[:, :, 2], [0, 0, 1], atol=1e-6) and np.allclose(rots[:, 2, :], [0, 0, 1], atol=1e-6)
    if mode == "z":
        assert z_fixed and not np.allclose(rots, np.eye(3), atol=1e-3)
    elif mode == "none":
        np.testing.assert_array_equal(rots, np.broadcast_to(np.eye(3), rots.shape))
    else:
        assert not z_fixed


def test_haar_rotations_are_uniform():
    R = L.random_rotations(np.random.default_rng(0), 40000, "so3")
    # Haar: E[trace] = 0 and every entry has mean 0, variance 1/3 (tolerances ~6 std. errors)
    assert abs(np.trace(R, axis1=1, axis2=2).mean()) < 0.03
    np.testing.assert_allclose(R.mean(0), 0.0, atol=0.02)
    np.testing.assert_allclose((R**2).mean(0), 1 / 3, atol=0.015)


def test_limit_selects_nested_category_balanced_shapes(bb):
    (bb / "everyday.all.txt").write_text("everyday/Box/cube_0\neveryday/Box/cube_1\neveryday/Box/cube_2\n"
                                         "everyday/Plate/plate_0\n")
    groups = lambda ds: {r.group for r in ds.records}  # noqa: E731
    one = groups(L.load_breaking_bad(bb, "everyday", "all", max_parts=8, limit=1))
    two = groups(L.load_breaking_bad(bb, "everyday", "all", max_parts=8, limit=2))
    three = groups(L.load_breaking_bad(bb, "everyday", "all", max_parts=8, limit=3))
    assert len(one) == 1 and len(two) == 2 and len(three) == 3
    assert one < two < three
    assert {g.split("/")[1] for g in two} == {"Box", "Plate"}  # one shape of each category first


def test_cache_rereads_a_changed_file(bb):
    ds = L.load_breaking_bad(bb, "everyday", "val", num_points=32, max_parts=8, rotation="none")
    piece = bb / "everyday/Box/cube_2/fractured_0/piece_0.obj"
    _box(piece, (10.0, 10.0, 10.0), (11.0, 11.0, 11.0))
    st = os.stat(piece)
    os.utime(piece, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    ds2 = L.load_breaking_bad(bb, "everyday", "val", num_points=32, max_parts=8, rotation="none")
    far = lambda d: np.abs(d.sample(0, with_canonical=True)["canonical"]).max()  # noqa: E731
    assert far(ds) <= 0.5 + 1e-6 and far(ds2) >= 10.0


# ----------------------------------------------------------------------------- other layouts
def test_nsm_layout_meshes_points_and_list_file(tmp_path):
    root = tmp_path / "nsm"
    _cube_pieces(root / "Mug/obj1/shell/planar/0", "halves")
    for n, part in enumerate("AB"):
        (root / f"Mug/obj1/shell/planar/0/piece_{n}.obj").rename(root / f"Mug/obj1/shell/planar/0/part{part}.obj")
    pts_dir = root / "Bowl/obj2/shell/sine/3"
    pts_dir.mkdir(parents=True)
    rng = np.random.default_rng(0)
    a = np.c_[rng.uniform(-0.5, 0, (300, 1)), rng.uniform(-0.5, 0.5, (300, 2)), rng.normal(size=(300, 3))]
    np.savetxt(pts_dir / "partA-pc.csv", a, delimiter=",")
    np.savetxt(pts_dir / "partB-pc.csv", a[:, :3] + [0.5, 0, 0], delimiter=",")
    ds = L.load_nsm(root, num_points=100)
    assert len(ds) == 2 and ds.categories == ["Bowl", "Mug"] and ds.max_parts == 2
    assert {r.sample_id for r in ds.records} == {"nsm/Mug/obj1/shell/planar/0", "nsm/Bowl/obj2/shell/sine/3"}
    for i in range(2):
        s = ds.sample(i, with_canonical=True)
        np.testing.assert_allclose(_reposed(s), s["canonical"], atol=1e-5)
    k = next(i for i, r in enumerate(ds.records) if "Bowl" in r.sample_id)
    canon = ds.sample(k, with_canonical=True)["canonical"]
    stored = np.concatenate([a[:, :3], a[:, :3] + [0.5, 0, 0]])
    d = np.min(np.linalg.norm(canon.reshape(-1, 1, 3) - stored[None], axis=-1), axis=1)
    assert d.max() < 1e-6  # point-file parts are subsets of the stored points
    listed = tmp_path / "train.csv"
    listed.write_text("Mug/obj1/shell/planar/0,extra\n")
    assert [r.sample_id for r in L.load_nsm(root, listed).records] == ["nsm/Mug/obj1/shell/planar/0"]


def test_nsm_missing_part_is_skipped_or_raises(tmp_path):
    root = tmp_path / "nsm"
    _cube_pieces(root / "Mug/a", "halves")
    (root / "Mug/a/piece_0.obj").rename(root / "Mug/a/partA.obj")
    (root / "Mug/a/piece_1.obj").rename(root / "Mug/a/partB.obj")
    _box(root / "Mug/b/partA.obj", (0, 0, 0), (1, 1, 1))
    with pytest.warns(L.DataWarning, match="part_count"):
        ds = L.load_nsm(root)
    assert len(ds) == 1 and ds.skipped.counts["part_count"] == 1
    with pytest.raises(L.PartCountError, match=r"Mug/b: missing part B"):
        L.load_nsm(root, strict=True)


def test_plain_folder_of_mixed_fragment_files(tmp_path):
    root = tmp_path / "frags"
    cells = _cube_pieces(root / "Cube" / "s1", "quarters")
    rng = np.random.default_rng(0)
    # replace piece 3 by a point cloud (ply without faces) and piece 2 by an .npy point set
    lo, hi = map(np.asarray, cells[3])
    trimesh.PointCloud(rng.uniform(lo, hi, (500, 3))).export(root / "Cube/s1/piece_3.ply")
    (root / "Cube/s1/piece_3.obj").unlink()
    lo, hi = map(np.asarray, cells[2])
    np.save(root / "Cube/s1/piece_2.npy", rng.uniform(lo, hi, (500, 3)))
    (root / "Cube/s1/piece_2.obj").unlink()
    _cube_pieces(root / "Cube" / "s2", "halves")
    ds = L.load_fragment_folders(root, num_points=64, max_parts=4)
    assert sorted(r.sample_id for r in ds.records) == ["Cube/s1", "Cube/s2"]
    assert ds.categories == ["Cube"]
    s = ds.sample(0, with_canonical=True)
    np.testing.assert_allclose(_reposed(s), s["canonical"][: s["num_parts"]], atol=1e-5)
    assert L.open_dataset(root, max_parts=4).records == ds.records


def test_read_fragment_mesh_and_point_formats(tmp_path):
    pts = np.random.default_rng(0).normal(size=(40, 3))
    np.savetxt(tmp_path / "a.xyz", np.c_[pts, np.ones((40, 3))])
    np.save(tmp_path / "b.npy", pts)
    trimesh.PointCloud(pts).export(tmp_path / "c.ply")
    for name in ("a.xyz", "b.npy", "c.ply"):
        frag = L.read_fragment(tmp_path / name)
        assert frag.is_point_cloud and frag.verts.shape == (40, 3)
        np.testing.assert_allclose(frag.verts, pts, atol=1e-6)
    box = trimesh.creation.box()
    for ext in ("stl", "off", "ply", "glb", "obj"):
        box.export(tmp_path / f"box.{ext}")
        frag = L.read_fragment(tmp_path / f"box.{ext}")
        assert not frag.is_point_cloud and len(frag.faces) == 12, ext


def test_open_dataset_detects_the_layouts(bb, tmp_path):
    assert L.open_dataset(bb, split="val").records == L.load_breaking_bad(bb, "everyday", "val").records
    root = tmp_path / "nsm"
    _box(root / "X/a/partA.obj", (0, 0, 0), (1, 1, 1))
    _box(root / "X/a/partB.obj", (1, 0, 0), (2, 1, 1))
    assert [r.sample_id for r in L.open_dataset(root).records] == ["nsm/X/a"]


# ----------------------------------------------------------------------------- bad input
def _write(path, text):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)


BAD_MESHES = {
    "unreadable": ("piece_1.off", "OFF\n3 1 0\n0 0 0\n1 0 0\n"),
    "empty": ("piece_1.obj", ""),
    "nan": ("piece_1.obj", "v 0 0 0\nv 1 0 nan\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf 1 3 4\nf 1 4 2\nf 2 4 3\n"),
    "zero_area": ("piece_1.obj", "v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\nf 1 3 2\n"),
    "non_manifold": ("piece_1.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 -1 0\nv 0 0 1\nf 1 2 3\nf 2 1 4\nf 1 2 5\n"),
}


@pytest.mark.parametrize("reason", sorted(BAD_MESHES))
def test_bad_mesh_is_skipped_counted_or_raises(bb, reason):
    name, text = BAD_MESHES[reason]
    bad_dir = bb / "everyday/Box/cube_1/fractured_0"
    (bad_dir / "piece_1.obj").unlink()
    _write(bad_dir / name, text)
    with pytest.warns(L.DataWarning, match=reason) as rec:
        ds = L.load_breaking_bad(bb, "everyday", "train", max_parts=8)
    assert len(rec) == 1  # printed once
    assert len(ds) == 4 and ds.skipped.counts == {reason: 1}
    assert str(bad_dir / name) in ds.skipped.entries[0][2]
    assert all("cube_1" not in r.sample_id for r in ds.records)
    with pytest.raises(L.MeshError, match=str(bad_dir / name)) as exc:
        L.load_breaking_bad(bb, "everyday", "train", max_parts=8, strict=True)
    assert exc.value.reason == reason and exc.value.path == str(bad_dir / name)


def test_sample_with_too_few_parts(bb):
    folder = bb / "everyday/Box/cube_1/fractured_0"
    (folder / "piece_1.obj").unlink()
    with pytest.warns(L.DataWarning, match="part_count"):
        ds = L.load_breaking_bad(bb, "everyday", "train", max_parts=8)
    assert ds.skipped.counts == {"part_count": 1} and len(ds) == 4
    with pytest.raises(L.PartCountError, match=f"{folder}: 1 part file"):
        L.load_breaking_bad(bb, "everyday", "train", max_parts=8, strict=True)


def test_sample_with_too_many_parts_is_filtered_not_an_error(bb):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no warning either
        ds = L.load_breaking_bad(bb, "everyday", "train", max_parts=4, strict=True)
    assert ds.skipped.filtered["part_count"] == 1 and ds.skipped.total == 0  # the 8 octants


def test_split_line_matching_no_folder_names_the_closest(bb):
    split = bb / "everyday.train.txt"
    split.write_text(split.read_text() + "everyday/Box/cube_O\neveryday/box/CUBE_1\n\n")
    with pytest.warns(L.DataWarning, match="split_entry"):
        ds = L.load_breaking_bad(bb, "everyday", "train", max_parts=8)
    assert len(ds) == 5 and ds.skipped.counts == {"split_entry": 2}
    msgs = [m for _, _, m in ds.skipped.entries]
    assert "everyday.train.txt:4: 'everyday/Box/cube_O' matches no folder" in msgs[0]
    assert "everyday/Box/cube_0" in msgs[0].split("closest existing: ")[1]
    assert msgs[1].endswith("closest existing: everyday/Box/cube_1")  # case-insensitive hint
    with pytest.raises(L.SplitEntryError, match="cube_O"):
        L.load_breaking_bad(bb, "everyday", "train", max_parts=8, strict=True)


def test_split_line_without_subset_prefix_and_data_split_folder(bb):
    (bb / "data_split").mkdir()
    (bb / "everyday.val.txt").rename(bb / "data_split/everyday.val.txt")
    (bb / "data_split/everyday.val.txt").write_text("Box/cube_2\n")
    ds = L.load_breaking_bad(bb, "everyday", "val", max_parts=8)
    assert [r.sample_id for r in ds.records] == ["everyday/Box/cube_2/fractured_0"]


def test_missing_split_file_is_a_layout_error(bb):
    with pytest.raises(L.LayoutError, match="no split file everyday.test.txt"):
        L.load_breaking_bad(bb, "everyday", "test")


def test_listed_shape_without_samples(bb):
    (bb / "everyday/Box/cube_9").mkdir()
    (bb / "everyday.val.txt").write_text("everyday/Box/cube_9\neveryday/Box/cube_2\n")
    with pytest.warns(L.DataWarning, match="no fractured_"):
        ds = L.load_breaking_bad(bb, "everyday", "val", max_parts=8)
    assert len(ds) == 1 and ds.skipped.counts == {"split_entry": 1}


def test_meshes_are_read_once_and_batches_sample_from_the_cache(bb, monkeypatch):
    """Sampling a batch is pure numpy on cached surfaces: the second pass over the same
    objects reads no file (speed itself is measured by bin/bench, not asserted here)."""
    calls = []
    real = fragment_files.read_fragment
    monkeypatch.setattr(fragment_files, "read_fragment", lambda *a, **k: calls.append(a[0]) or real(*a, **k))
    fragment_files._SURFACE_CACHE.clear()
    ds = L.load_breaking_bad(bb, "everyday", "train", num_points=512, max_parts=8)
    first = ds.batch(range(5))
    n_files = len(calls)
    assert n_files == int(first["mask"].sum())  # one read per part file
    again = ds.batch(range(5))
    assert len(calls) == n_files
    assert again["points"].shape == first["points"].shape


def test_open_dataset_asks_for_a_subset_when_ambiguous(bb):
    (bb / "mating.train.txt").write_text("")
    with pytest.raises(L.LayoutError, match="several subsets"):
        L.open_dataset(bb)
    assert len(L.open_dataset(bb, subset="everyday", max_parts=8)) == 5


def test_dataset_batch_source_resumes_exactly(bb):
    """A run resumed at step s sees exactly the batches an uninterrupted run sees from s on
    (points, rotations, translations), across epoch boundaries."""
    import itertools

    from jax_assembly.train.data import DatasetBatchSource
    ds = L.load_breaking_bad(bb, "everyday", "train", num_points=64, max_parts=8, seed=3)
    src = DatasetBatchSource(ds, 2, prefetch=0)
    assert src.steps_per_epoch == len(ds) // 2
    full = list(itertools.islice(src.iterate(0), 7))
    for start in (1, 3, 5):
        resumed = list(itertools.islice(src.iterate(start), 7 - start))
        for a, b in zip(full[start:], resumed):
            for k in ("points", "mask", "rot", "trans"):
                np.testing.assert_array_equal(a[k], b[k], err_msg=f"{k} at start {start}")
    # and different epochs draw different points
    assert not np.array_equal(full[0]["points"], full[src.steps_per_epoch]["points"])
