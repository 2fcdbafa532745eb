"""bin/assemble on a tiny generated fragment folder: outputs, pose consistency, units, errors."""
import dataclasses
import json
import os

import jax
import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

import jax_assembly as ja
from jax_assembly.cli import assemble_main
from jax_assembly.train import save_params
from conftest import TINY_MODEL


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    cfg = ja.Config(name="tiny", model=TINY_MODEL, data=ja.DataConfig(num_points=32, max_parts=3))
    params = ja.init_params(jax.random.PRNGKey(0), cfg)
    path = str(tmp_path_factory.mktemp("ckpt") / "tiny")
    save_params(path, {"gen": {k: v for k, v in params["gen"].items() if k != "decoder"}}, cfg)
    return path


def _write_fragments(folder, scale=1.0, seed=0):
    """A box cut into 3 slabs, each moved to a random pose; one slab saved as points."""
    rng = np.random.default_rng(seed)
    os.makedirs(folder, exist_ok=True)
    box = trimesh.creation.box((1.0, 0.4, 0.3))
    cuts = [-0.5, -0.1, 0.2, 0.5]
    names = []
    for i in range(3):
        piece = trimesh.intersections.slice_mesh_plane(box, [1, 0, 0], [cuts[i], 0, 0], cap=True)
        piece = trimesh.intersections.slice_mesh_plane(piece, [-1, 0, 0], [cuts[i + 1], 0, 0], cap=True)
        R = Rotation.random(random_state=rng).as_matrix()
        v = (piece.vertices @ R.T + rng.normal(size=3)) * scale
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


def test_poses_are_in_input_units(tmp_path, ckpt):
    # the same fragments in millimetres: same rotations, translations scaled by 1000
    from jax_assembly.fragments import assemble_fragments, load_fragment_set
    params, config = ja.load_checkpoint(ckpt)
    _write_fragments(str(tmp_path / "m"), scale=1.0)
    _write_fragments(str(tmp_path / "mm"), scale=1000.0)
    R1, t1, _ = assemble_fragments(params, config, load_fragment_set(str(tmp_path / "m")))
    R2, t2, _ = assemble_fragments(params, config, load_fragment_set(str(tmp_path / "mm")))
    np.testing.assert_allclose(R2, R1, atol=1e-4)
    np.testing.assert_allclose(t2, 1000.0 * t1, rtol=1e-4, atol=1e-2)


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
    _expect_error([str(frag), "--checkpoint", ckpt], capsys, "4 fragments", "at most 3")
    single = tmp_path / "single"
    single.mkdir()
    trimesh.creation.box().export(str(single / "only.obj"))
    _expect_error([str(single), "--checkpoint", ckpt], capsys, "only one fragment", "only.obj")
    empty = tmp_path / "none"
    empty.mkdir()
    _expect_error([str(empty), "--checkpoint", ckpt], capsys, "no fragment files")
    _expect_error([str(frag), "--checkpoint", str(tmp_path / "missing")], capsys, "no checkpoint")
