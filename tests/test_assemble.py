"""bin/assemble on a tiny generated fragment folder: outputs, pose consistency, units, errors."""
import json
import os

import jax
import chex
import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

import jax_assembly as ja
from jax_assembly.cli import assemble_main
from jax_assembly.testing import float32_atol
from jax_assembly.train import save_params
from conftest import TINY_MODEL


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    cfg = ja.Config(name="tiny", model=TINY_MODEL, data=ja.DataConfig(num_points=32, max_parts=3))
    params = ja.init_params(jax.random.PRNGKey(0), cfg)
    path = str(tmp_path_factory.mktemp("ckpt") / "tiny")
    save_params(path, {"gen": {k: v for k, v in params["gen"].items() if k != "decoder"}}, cfg)
    return path


def _write_fragments(folder, scale=1.0, seed=0, spread=1.0, truth=None):
    """A box cut into 3 slabs, each moved to a random pose (offsets times ``spread``); one
    slab saved as points. ``truth``: a dict that receives each file's ``(Q, offset, (x0, x1))``:
    the motion of the unit-size box's slab ``x0 <= x <= x1`` to the file's points
    ``(Q x + offset) * scale``."""
    rng = np.random.default_rng(seed)
    os.makedirs(folder, exist_ok=True)
    box = trimesh.creation.box(BOX)
    cuts = [-0.5, -0.1, 0.2, 0.5]
    names = []
    for i in range(3):
        piece = trimesh.intersections.slice_mesh_plane(box, [1, 0, 0], [cuts[i], 0, 0], cap=True)
        piece = trimesh.intersections.slice_mesh_plane(piece, [-1, 0, 0], [cuts[i + 1], 0, 0], cap=True)
        R = Rotation.random(random_state=rng).as_matrix()
        offset = spread * rng.normal(size=3)
        v = (piece.vertices @ R.T + offset) * scale
        if truth is not None:
            truth[("a_piece.obj", "b_piece.obj", "c_points.npy")[i]] = (R, offset, cuts[i:i + 2])
        if i == 2:
            pts = trimesh.Trimesh(v, piece.faces).sample(300, seed=1)
            np.save(os.path.join(folder, "c_points.npy"), pts)
            names.append("c_points.npy")
        else:
            trimesh.Trimesh(v, piece.faces, process=False).export(os.path.join(folder, f"{'ab'[i]}_piece.obj"))
            names.append(f"{'ab'[i]}_piece.obj")
    return names


def test_assemble_writes_all_outputs_and_poses_reproduce_the_mesh(tmp_path, ckpt, capsys):
    frag = str(tmp_path / "frags")
    names = _write_fragments(frag)
    out = str(tmp_path / "out")
    assemble_main([frag, "--checkpoint", ckpt, "--out", out])
    assert "assembled 3 fragments" in capsys.readouterr().out
    for f in ("assembled.ply", "assembled_points.ply", "poses.json", "before_after.png"):
        assert os.path.getsize(os.path.join(out, f)) > 0, f
    doc = json.load(open(os.path.join(out, "poses.json")))
    assert sorted(doc["poses"]) == sorted(names)
    # posing the input meshes with the JSON poses gives exactly the written assembled mesh
    posed = []
    for name in sorted(n for n in names if n.endswith(".obj")):
        m = trimesh.load(os.path.join(frag, name), process=False)
        R, t = np.array(doc["poses"][name]["R"]), np.array(doc["poses"][name]["t"])
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-5)
        posed.append(m.vertices @ R.T + t)
    written = trimesh.load(os.path.join(out, "assembled.ply"), process=False)
    np.testing.assert_allclose(written.vertices, np.concatenate(posed), atol=1e-4)
    pts = np.load(os.path.join(frag, "c_points.npy"))
    R, t = np.array(doc["poses"]["c_points.npy"]["R"]), np.array(doc["poses"]["c_points.npy"]["t"])
    cloud = trimesh.load(os.path.join(out, "assembled_points.ply"))
    np.testing.assert_allclose(np.asarray(cloud.vertices), pts @ R.T + t, atol=1e-4)


BOX = np.array([1.0, 0.4, 0.3])


def _slab_surface_distance(p, x0, x1):
    """Distance of points to the surface of the slab ``x0 <= x <= x1`` of the centred box
    of sides :data:`BOX`."""
    lo, hi = np.array([x0, -BOX[1] / 2, -BOX[2] / 2]), np.array([x1, BOX[1] / 2, BOX[2] / 2])
    excess = np.abs(p - (lo + hi) / 2) - (hi - lo) / 2
    outside = np.linalg.norm(np.maximum(excess, 0.0), axis=-1)
    return np.where(np.all(excess <= 0, axis=-1), -np.max(excess, axis=-1), outside)


def _oracle(truth, fset, G, g):
    """A stand-in for ``ja.assemble`` (the poses of ``model.assemble_placement``) that returns the true poses of the normalised points
    (the assembled box moved as a whole by ``(G, g)``, input units): for a file whose points
    are ``v = (Q x + o) s0``, the pose ``x_in -> G (Q^T x_in - s0 Q^T o) + g`` in input
    units, expressed for normalised points ``(v - c) / s``."""
    P = len(fset.names)

    def assemble(params, pts, mask, config):
        chex.assert_shape(pts, (config.data.max_parts, config.data.num_points, 3))
        assert np.asarray(mask).tolist() == [True] * P + [False] * (config.data.max_parts - P)
        R = np.tile(np.eye(3), (config.data.max_parts, 1, 1))
        t = np.zeros((config.data.max_parts, 3))
        for i, name in enumerate(fset.names):
            Q, o, s0, slab = truth[name]
            R[i] = G @ Q.T
            t_in = G @ (-s0 * Q.T @ o) + g
            t[i] = (R[i] @ fset.center + t_in - fset.center) / fset.scale
            # the points it was given are the file's, normalised by (c, s): its pose puts them on the box
            on_box = ((np.asarray(pts[i], np.float64) @ R[i].T + t[i]) * fset.scale + fset.center - g) @ G / s0
            assert _slab_surface_distance(on_box, *slab).max() < 1e-5, name
        # the normalised object is about the size of the training objects (largest side 1)
        assert 0.5 < fset.scale / truth[fset.names[0]][2] < 2
        return R.astype(np.float32), t.astype(np.float32)
    return assemble


@pytest.mark.parametrize("units", [1.0, 1000.0])
def test_assemble_puts_a_known_object_back_together_in_input_units(tmp_path, ckpt, monkeypatch, units):
    """The model replaced by one returning the true poses: the files bin/assemble writes
    (assembled.ply of the meshes, assembled_points.ply of the point cloud, poses.json) hold
    the box, whole, at its true size in the input units, up to one rigid motion."""
    from jax_assembly.fragments import load_fragment_set
    from jax_assembly.testing import rigid_fit
    frag, out = str(tmp_path / "frags"), str(tmp_path / "out")
    truth = {}
    names = _write_fragments(frag, scale=units, spread=3.0, truth=truth)
    truth = {k: (Q, o, units, slab) for k, (Q, o, slab) in truth.items()}
    fset = load_fragment_set(frag)
    G = Rotation.from_rotvec([0.3, -1.2, 0.5]).as_matrix()
    g = np.array([0.7, -0.2, 0.4]) * units
    oracle = _oracle(truth, fset, G, g)   # the model's poses, and no placement (as for a model without one)
    monkeypatch.setattr("jax_assembly.model.assemble_placement", lambda *a: (*oracle(*a), None, None))
    assemble_main([frag, "--checkpoint", ckpt, "--out", out, "--no-picture"])
    doc = json.load(open(os.path.join(out, "poses.json")))
    assert sorted(doc["poses"]) == sorted(names) and doc["units"] == "input"
    # where every file's points belong on the unit box (inverting how they were written), in input units
    box, written, from_json = [], [], []
    meshes = [n for n in sorted(names) if n.endswith(".obj")]
    mesh_out = trimesh.load(os.path.join(out, "assembled.ply"), process=False).vertices
    cloud_out = np.asarray(trimesh.load(os.path.join(out, "assembled_points.ply")).vertices)
    start = 0
    for name in sorted(names):
        v = (np.load(os.path.join(frag, name)) if name.endswith(".npy")
             else trimesh.load(os.path.join(frag, name), process=False).vertices)
        Q, o, s0, _ = truth[name]
        box.append(units * ((v / s0 - o) @ Q))
        if name in meshes:
            written.append(mesh_out[start:start + len(v)])
            start += len(v)
        else:
            written.append(cloud_out)
        R, t = np.array(doc["poses"][name]["R"]), np.array(doc["poses"][name]["t"])
        from_json.append(v @ R.T + t)
    assert start == len(mesh_out)
    box, written, from_json = (np.concatenate(a) for a in (box, written, from_json))
    # the written files are at most float32 (assembled.ply), hence a tolerance relative to the size
    size = units * 1.0
    for got in (written, from_json):
        _, _, rms = rigid_fit(box, got)
        assert rms < 1e-5 * size, rms
    # and that motion is the oracle's own: nothing else was done to the assembly
    G_fit, g_fit, _ = rigid_fit(box, from_json)
    chex.assert_trees_all_close(G_fit, G, atol=1e-6)
    chex.assert_trees_all_close(g_fit, g, atol=1e-6 * size)


def test_poses_are_in_input_units(tmp_path, ckpt):
    # the same fragments in millimetres: same rotations, translations scaled by 1000
    from jax_assembly.fragments import assemble_fragments, load_fragment_set
    params, config = ja.load_checkpoint(ckpt)
    _write_fragments(str(tmp_path / "m"), scale=1.0)
    _write_fragments(str(tmp_path / "mm"), scale=1000.0)
    R1, t1, _, _ = assemble_fragments(params, config, load_fragment_set(str(tmp_path / "m")))
    R2, t2, _, _ = assemble_fragments(params, config, load_fragment_set(str(tmp_path / "mm")))
    np.testing.assert_allclose(R2, R1, atol=1e-4)
    np.testing.assert_allclose(t2, 1000.0 * t1, rtol=1e-4, atol=1e-2)


def test_assembly_does_not_depend_on_how_far_apart_the_fragments_lie(tmp_path, ckpt):
    """The same fragments, placed 1x and 6x as far apart: the same normalisation, the same
    rotations, and the same assembled shape up to one common translation. (Normalising by
    the union's bounding box, as before, scaled the 6x folder by 1/21 instead of 1/4.1.)"""
    from jax_assembly.fragments import assemble_fragments, load_fragment_set
    params, config = ja.load_checkpoint(ckpt)
    sets, out = [], []
    for spread in (1.0, 6.0):
        folder = str(tmp_path / f"spread{spread:g}")
        _write_fragments(folder, spread=spread)
        fset = load_fragment_set(folder)
        R, t, _, _ = assemble_fragments(params, config, fset)
        sets.append(fset)
        out.append([f.verts @ R[i].T + t[i] for i, f in enumerate(fset.fragments)])
    assert sets[1].scale == pytest.approx(sets[0].scale, rel=1e-6)  # files store ~8 digits
    shift = out[1][0].mean(0) - out[0][0].mean(0)
    for a, b in zip(out[0], out[1]):
        np.testing.assert_allclose(b - shift, a, atol=1e-4)


def test_assembled_size_estimate_is_calibrated_on_a_unit_object():
    """A unit-size synthetic object cut in two: the estimate is within the calibration's spread."""
    from jax_assembly.data import Fragment
    from jax_assembly.fragments import assembled_size
    box = trimesh.creation.box((1.0, 0.6, 0.4))
    halves = [trimesh.intersections.slice_mesh_plane(box, [s, 0, 0], [0, 0, 0], cap=True) for s in (1, -1)]
    frags = [Fragment("p", np.asarray(h.vertices, np.float64), np.asarray(h.faces, np.int64)) for h in halves]
    assert 0.8 < assembled_size(frags) < 1.35


def _expect_error(argv, capsys, *needles):
    with pytest.raises(SystemExit) as e:
        assemble_main(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err
    for n in needles:
        assert n in err, err


def test_error_cases(tmp_path, ckpt, capsys):
    frag = tmp_path / "f"
    _write_fragments(str(frag))
    (frag / "notes.txt").write_text("hello")
    _expect_error([str(frag), "--checkpoint", ckpt], capsys, "unsupported", "notes.txt")
    os.remove(frag / "notes.txt")
    (frag / "d_empty.obj").write_text("")
    _expect_error([str(frag), "--checkpoint", ckpt], capsys, "d_empty.obj")
    # 4 fragments for a checkpoint trained with at most 3 parts
    os.remove(frag / "d_empty.obj")
    trimesh.creation.icosphere().export(str(frag / "d_sphere.obj"))
    # ... and the message names the shipped checkpoint that takes them
    _expect_error([str(frag), "--checkpoint", ckpt], capsys, "4 fragments", "at most 3", "'fracture_register' takes 2..8")
    single = tmp_path / "single"
    single.mkdir()
    trimesh.creation.box().export(str(single / "only.obj"))
    _expect_error([str(single), "--checkpoint", ckpt], capsys, "only one fragment", "only.obj")
    empty = tmp_path / "none"
    empty.mkdir()
    _expect_error([str(empty), "--checkpoint", ckpt], capsys, "no fragment files")
    _expect_error([str(frag), "--checkpoint", str(tmp_path / "missing")], capsys, "no checkpoint")
    # a file instead of a folder, a file with NaN coordinates, a fragment that is one point
    _expect_error([str(frag / "a_piece.obj"), "--checkpoint", ckpt], capsys, "not a folder")
    bad = tmp_path / "nan"
    _write_fragments(str(bad))
    np.save(bad / "c_points.npy", np.full((50, 3), np.nan))
    _expect_error([str(bad), "--checkpoint", ckpt], capsys, "c_points.npy")
    point = tmp_path / "point"
    _write_fragments(str(point))
    np.save(point / "c_points.npy", np.ones((20, 3)))
    _expect_error([str(point), "--checkpoint", ckpt], capsys, "c_points.npy", "single point")


def test_unbatched_assemble_validates_its_inputs_and_equals_the_batched_call(ckpt):
    params, config = ja.load_checkpoint(ckpt)
    pts = np.random.default_rng(0).normal(size=(3, 32, 3)).astype(np.float32) * [0.3, 0.2, 0.1]
    mask = np.array([True, True, False])
    R, t = ja.assemble(params, pts, mask, config)
    chex.assert_shape([R, t], [(3, 3, 3), (3, 3)])
    Rb, tb = ja.assemble(params, pts[None], mask[None], config)
    # the same computation with a batch axis in front: the same value to float32 roundings
    chex.assert_trees_all_close((R, t), (Rb[0], tb[0]), rtol=0, atol=float32_atol(1.0, depth=8, width=32))
    for bad_mask in (np.ones(4, bool), np.ones((1, 3), bool), np.ones((), bool)):
        with pytest.raises(ValueError, match=r"mask must be \[P\] = \[3\] for unbatched parts"):
            ja.assemble(params, pts, bad_mask, config)
    with pytest.raises(ValueError, match=r"parts must be \[P, N, 3\]"):
        ja.assemble(params, pts[..., :2], mask, config)
    with pytest.raises(ValueError, match=r"parts must be \[B, P, N, 3\]"):
        ja.assemble(params, pts[0], mask, config)


def _clouds(folder, counts, seed=0):
    """Point-cloud fragments ``p<i>.npy`` of the given point counts (random boxes, apart)."""
    rng = np.random.default_rng(seed)
    os.makedirs(folder, exist_ok=True)
    for i, n in enumerate(counts):
        np.save(os.path.join(folder, f"p{i}.npy"), rng.uniform(-0.2, 0.2, (n, 3)) + 2.0 * i)
    return str(folder)


def test_the_default_checkpoint_is_the_best_shipped_one_for_the_fragment_count():
    """Every shipped checkpoint is ranked; the two-part ones and the 2..8-piece ones by their
    README row's test PA* (so shipping a better one without re-ranking fails here);
    ``mating_object`` takes two fragments, ``fracture_register`` 3..8, nothing shipped takes 9."""
    import re
    from jax_assembly.pretrained import BEST_FIRST, available, best_for, parts_range
    assert sorted(BEST_FIRST) == available()
    assert parts_range("fracture") == (2, 8) and parts_range("mating_object") == (2, 2)
    readme = open(os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "README.md")).read()
    pa_star = {}
    for line in readme.splitlines():
        cells = [c.strip() for c in line.split("|")]
        if len(cells) > 7 and re.fullmatch(r"`\w+`", cells[1]) and cells[1].strip("`") in BEST_FIRST:
            pa_star.setdefault(cells[1].strip("`"), float(cells[6].strip("*")))
    two = [n for n in BEST_FIRST if parts_range(n)[1] == 2]
    assert len(two) == 3 and two == sorted(two, key=lambda n: -pa_star[n]), pa_star
    many = [n for n in BEST_FIRST if parts_range(n)[1] == 8]
    assert len(many) == 2 and many == sorted(many, key=lambda n: -pa_star[n]), pa_star
    assert best_for(2) == "mating_object" and [best_for(n) for n in range(3, 9)] == ["fracture_register"] * 6
    assert best_for(9) is None


def test_assemble_picks_that_checkpoint_and_names_a_preset_beyond_them(tmp_path, capsys, monkeypatch):
    import jax_assembly.train as jt
    from jax_assembly import presets
    from jax_assembly.pretrained import available
    asked = []

    def load(name):
        asked.append(name)
        raise FileNotFoundError(f"not loaded: {name}")

    monkeypatch.setattr(jt, "load_checkpoint", load)
    _expect_error([_clouds(tmp_path / "two", [50, 50])], capsys, "not loaded: mating_object")
    _expect_error([_clouds(tmp_path / "five", [50] * 5)], capsys, "not loaded: fracture_register")
    # 9 fragments: no shipped checkpoint takes them; the message names a preset that does, and
    # nothing is loaded
    _expect_error([_clouds(tmp_path / "nine", [50] * 9)], capsys, "9 fragments", "more than 8",
                  "preset 'fracture20' (not shipped)", "bin/train --config fracture20")
    assert asked == ["mating_object", "fracture_register"]
    assert presets.get("fracture20").data.max_parts >= 9 and "fracture20" not in available()


def test_a_far_smaller_fragment_is_named_in_a_warning(tmp_path, ckpt, capsys):
    """The rule: a mesh's surface area, or a point cloud's point count, below 5 % of the median
    of the fragments of its kind. Hand-computed areas: boxes of edge 1 (6) and 0.2 (0.24, 4 %) is
    flagged, 0.25 (0.375, 6.25 %) is not; clouds of 1000, 1000 and 40 points (4 %); a lone cloud
    among meshes has nothing to compare with. bin/assemble warns, naming it, and still assembles."""
    from jax_assembly.data import Fragment
    from jax_assembly.fragments import FragmentSet, fragment_measure, small_fragments

    def box(edge):
        m = trimesh.creation.box([edge] * 3)
        return Fragment("b", np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64))

    def cloud(n):
        return Fragment("c", np.random.default_rng(n).normal(size=(n, 3)), None)

    assert fragment_measure(box(1.0)) == pytest.approx(6.0, rel=1e-12) and fragment_measure(cloud(40)) == 40
    fs = lambda frags: FragmentSet([f"f{i}" for i in range(len(frags))], frags, np.zeros(3), 1.0)
    flagged = small_fragments(fs([box(1.0), box(1.0), box(0.2), cloud(10)]))
    assert [n for n, _ in flagged] == ["f2"] and flagged[0][1] == pytest.approx(0.04, rel=1e-9)
    assert small_fragments(fs([box(1.0), box(1.0), box(0.25)])) == []
    assert [n for n, _ in small_fragments(fs([cloud(1000), cloud(40), cloud(1000)]))] == ["f1"]
    frag = tmp_path / "f"
    _write_fragments(str(frag))
    os.remove(frag / "c_points.npy")
    trimesh.creation.box([0.03] * 3).export(str(frag / "d_chip.obj"))
    out = str(tmp_path / "out")
    assemble_main([str(frag), "--checkpoint", ckpt, "--out", out, "--no-picture"])
    err = capsys.readouterr().err
    assert "warning: fragment d_chip.obj is far smaller than the rest" in err and "surface area" in err
    assert "a_piece.obj" not in err and "b_piece.obj" not in err
    assert sorted(json.load(open(os.path.join(out, "poses.json")))["poses"]) == ["a_piece.obj", "b_piece.obj",
                                                                                "d_chip.obj"]


def test_per_piece_scores_go_into_poses_json_and_an_unplaced_piece_is_named(tmp_path):
    """What an assembly that scores its pieces (the matching pipeline's ``Assembly.placed`` /
    ``score``) hands on: each fragment's entry gets them, ``unplaced`` lists the pieces not
    placed, and the warning names that one; without scores poses.json has neither."""
    from jax_assembly.fragments import load_fragment_set, piece_scores, unplaced_warnings, write_outputs
    frag = str(tmp_path / "f")
    names = _write_fragments(frag)
    fset = load_fragment_set(frag)
    R, t = np.broadcast_to(np.eye(3), (3, 3, 3)), np.zeros((3, 3))
    pieces = piece_scores(fset.names, np.array([True, False, True]), np.array([12.5, 0.0, 12.5]))
    doc = json.load(open(write_outputs(str(tmp_path / "o1"), fset, R, t, render=False, pieces=pieces)["poses"]))
    assert [doc["poses"][n]["placed"] for n in names] == [True, False, True]
    assert [doc["poses"][n]["score"] for n in names] == [12.5, 0.0, 12.5] and doc["unplaced"] == [names[1]]
    assert unplaced_warnings(pieces) == [f"fragment {names[1]} was not placed: it matched no other fragment (the "
                                         f"rest are assembled; its score, 0, is in poses.json; it keeps the network's own pose)"]
    doc = json.load(open(write_outputs(str(tmp_path / "o2"), fset, R, t, render=False)["poses"]))
    assert "unplaced" not in doc and set(doc["poses"][names[0]]) == {"R", "t"}


def test_bin_assemble_reports_the_registration_placement_in_poses_json(tmp_path, capsys):
    """A checkpoint whose solve registers the parts on their contact points
    (``model.refine_register``): poses.json gets every fragment's ``placed`` and ``score`` and the
    list ``unplaced``, and every fragment it names was warned about on stderr."""
    import dataclasses

    from conftest import tiny_config
    model = ja.ModelConfig(encoder="fa", k=6, feat_dim=8, fa_channels=8, fa_width=16, corr=False, rot_head="vn_svd",
                           head_trans="vector", vn_head_channels=(8, 4), head_hidden=16, recon=False, adv=False,
                           te=False, contact_head=True, contact_mlp=8, refine_register=True, refine_overlap=2.0)
    cfg = dataclasses.replace(tiny_config(), model=model, data=ja.DataConfig(num_points=32, max_parts=3))
    params = ja.init_params(jax.random.PRNGKey(0), cfg)
    path = str(tmp_path / "reg")
    save_params(path, params, cfg)
    frag = str(tmp_path / "f")
    names = _write_fragments(frag)
    out = str(tmp_path / "o")
    assemble_main([frag, "--checkpoint", path, "--out", out, "--no-picture"])
    err = capsys.readouterr().err
    doc = json.load(open(os.path.join(out, "poses.json")))
    assert sorted(doc["poses"]) == sorted(names)
    for n in names:
        assert isinstance(doc["poses"][n]["placed"], bool) and np.isfinite(doc["poses"][n]["score"])
    assert doc["unplaced"] == [n for n in names if not doc["poses"][n]["placed"]]
    assert len(doc["unplaced"]) < len(names)       # the anchor is always placed
    for n in doc["unplaced"]:
        assert f"fragment {n} was not placed" in err
