"""The shipped checkpoints load by name and reproduce their stored reference outputs."""
import os
import subprocess
import sys

import chex
import numpy as np
import pytest

import jax_assembly as ja
from jax_assembly.pretrained import available, pretrained_path, reference_input
from jax_assembly.testing import float32_atol

NAMES = available()


def test_the_two_benchmark_checkpoints_are_shipped():
    assert {"mating", "fracture"} <= set(NAMES)


@pytest.mark.parametrize("name", NAMES)
def test_checkpoint_loads_and_matches_reference(name):
    params, config = ja.load_checkpoint(name)
    ref = np.load(os.path.join(os.path.dirname(pretrained_path(name)), "reference.npz"))
    pts, mask = reference_input(config)
    np.testing.assert_array_equal(pts, ref["points"])
    R, t = ja.assemble(params, pts, mask, config)
    _assert_same_outputs((R, t), (ref["rot"], ref["trans"]), pts, mask)
    size = sum(os.path.getsize(os.path.join(d, f)) for d, _, fs in os.walk(os.path.dirname(pretrained_path(name))) for f in fs)
    assert size <= 20 * 2**20, f"{name}: {size / 2**20:.1f} MB"


def test_unknown_name_lists_the_shipped_ones():
    with pytest.raises(FileNotFoundError, match="shipped: .*mating"):
        ja.load_checkpoint("no-such-checkpoint")


def test_default_bin_assemble_works_out_of_the_box(tmp_path):
    # a newcomer's first call: no --checkpoint, a folder of two fragment meshes
    import trimesh
    frag = tmp_path / "frags"
    frag.mkdir()
    box = trimesh.creation.box((1.0, 0.5, 0.4))
    a = trimesh.intersections.slice_mesh_plane(box, [1, 0, 0], [0, 0, 0], cap=True)
    b = trimesh.intersections.slice_mesh_plane(box, [-1, 0, 0], [0, 0, 0], cap=True)
    a.export(str(frag / "a.obj"))
    b.apply_translation([0.3, 0.2, 0.1])
    b.export(str(frag / "b.stl"))
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    res = subprocess.run([sys.executable, os.path.join(root, "bin", "assemble"), str(frag)],
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    assert "checkpoint 'mating'" in res.stdout
    for f in ("assembled.ply", "poses.json", "before_after.png"):
        assert os.path.isfile(os.path.join(str(frag) + "_assembled", f))


def test_checkpoint_dirs_resolve_from_shipped_names():
    from jax_assembly.train.checkpoint import resolve_checkpoint_dir
    assert resolve_checkpoint_dir("mating") == os.path.abspath(pretrained_path("mating"))
    with pytest.raises(FileNotFoundError, match="shipped: "):
        resolve_checkpoint_dir("no-such-checkpoint")


def _assert_same_outputs(got, want, pts, mask):
    """Poses of one checkpoint on one input computed twice (another machine, another batch
    shape): equal up to float32 roundings relative to the outputs' size, over the network's
    depth and its sums of ``N`` points (independent roundings: ``sqrt(N)``), times the
    conditioning of the parts' PCA frames (``1 / gap``): 1.2e-4 for the mating reference's
    translations (a slower machine differed by 1.5e-5), 1e-3 changes nothing a test should
    let through."""
    c = pts[mask] - pts[mask].mean(-2, keepdims=True)
    w = np.linalg.eigvalsh(np.einsum("pni,pnj->pij", c, c).astype(np.float64))
    gap = float(np.min(np.diff(w, axis=-1) / w[:, -1:]))
    for g, w_, what in zip(got, want, ("rotations", "translations")):
        atol = float32_atol(max(1e-3, float(np.max(np.abs(w_)))), depth=8, width=int(np.sqrt(pts.shape[-2])),
                            conditioning=1 / gap)
        chex.assert_trees_all_close(np.asarray(g), w_, rtol=0.0, atol=atol, custom_message=what)


def test_export_writes_a_loadable_checkpoint_with_its_reference(tmp_path):
    from jax_assembly.train.export import export_checkpoint
    dest = export_checkpoint("mating", "copy", "bin/train --config configs/mating.py", root=str(tmp_path),
                             note="a copy")
    assert dest == os.path.join(str(tmp_path), "copy")
    assert "bin/train --config configs/mating.py" in open(os.path.join(dest, "README.md")).read()
    params, config = ja.load_checkpoint(os.path.join(dest, "checkpoint"))
    shipped, shipped_config = ja.load_checkpoint("mating")
    assert set(params["gen"]) == {"encoder", "head"}  # the recipe has no part correlation
    assert config == shipped_config
    chex.assert_trees_all_equal(params, shipped)      # every leaf, bit for bit: a copy
    new, old = (np.load(os.path.join(d, "reference.npz")) for d in (dest, os.path.dirname(pretrained_path("mating"))))
    np.testing.assert_array_equal(new["points"], old["points"])
    # the written reference is what the parameters read back give, and what the shipped ones gave
    R, t = ja.assemble(params, new["points"], new["mask"], config)
    _assert_same_outputs((R, t), (new["rot"], new["trans"]), new["points"], new["mask"])
    _assert_same_outputs((new["rot"], new["trans"]), (old["rot"], old["trans"]), new["points"], new["mask"])


def test_export_samples_redraws_the_stored_samples_and_keeps_the_checkpoint(tmp_path):
    """``python -m jax_assembly.train.export NAME`` on a copy of a shipped checkpoint and a
    tiny benchmark: samples.npz is drawn from the test split, with ids; the checkpoint's
    files are left byte for byte."""
    import dataclasses
    import shutil

    from jax_assembly.train.data import ensure_benchmark
    from jax_assembly.train.export import SAMPLE_KEYS, main
    _, config = ja.load_checkpoint("mating")
    data = dataclasses.replace(config.data, root=str(tmp_path / "data"), categories=("Box", "Cup"), num_shapes=10,
                               cuts_per_shape=1)
    ensure_benchmark(data, log=lambda *_: None, progress=False)
    root = tmp_path / "pretrained"
    shutil.copytree(os.path.dirname(pretrained_path("mating")), root / "mating")
    main(["mating", "--per-category", "1", "--data-root", data.root, "--root", str(root)])
    s = np.load(root / "mating" / "samples.npz")
    assert set(s.files) == set(SAMPLE_KEYS)
    chex.assert_shape(s["points"], (2, 2, config.data.num_points, 3))
    assert sorted(s["category"].tolist()) == ["Box", "Cup"]
    test_shapes, other_shapes = _split_shapes(data)
    assert {i.rsplit("/", 1)[0] for i in s["sample_id"]} <= test_shapes
    assert not {i.rsplit("/", 1)[0] for i in s["sample_id"]} & other_shapes
    assert _tree_bytes(root / "mating" / "checkpoint") == _tree_bytes(pretrained_path("mating"))
    new, old = (np.load(os.path.join(d, "reference.npz")) for d in (root / "mating", os.path.dirname(pretrained_path("mating"))))
    _assert_same_outputs((new["rot"], new["trans"]), (old["rot"], old["trans"]), old["points"], old["mask"])


def _tree_bytes(folder):
    out = {}
    for d, _, files in os.walk(folder):
        for f in files:
            with open(os.path.join(d, f), "rb") as fh:
                out[os.path.relpath(os.path.join(d, f), folder)] = fh.read()
    return out


def _split_shapes(dcfg):
    """``(test, train or val)`` shape ids (``<subset>/<Category>/<shape_id>``) of a benchmark,
    from the split function alone (no data needed)."""
    from jax_assembly.data.generate import plan_shapes, split_shapes
    planned = plan_shapes(dcfg.num_shapes, list(dcfg.categories) or None)
    train, val, test = split_shapes(planned, dcfg.val_fraction, dcfg.gen_seed, dcfg.test_fraction)
    ids = lambda items: {f"{dcfg.subset_name}/{c}/{sid}" for c, _, sid in items}
    return ids(test), ids(train) | ids(val)


CHANCE_GD = np.pi / 2 + 2 / np.pi   # mean geodesic distance between two Haar-random rotations (2.207 rad)
GD_MARGIN = 0.55                     # the shipped model: 1.47 rad on these samples; the two before it 1.71, 1.83
MIN_PA = 0.15                        # chance: 0.67 % (random rotations); the shipped model: 26.8 % (the one before it too; the one before that 12.5 %)


def _score_shipped(name):
    """The shipped model's mean metrics on its 28 stored test-split samples (2 per category,
    objects never trained on), and those of the same rotations with every part at the centre."""
    from jax_assembly.metrics import object_metrics
    params, config = ja.load_checkpoint(name)
    s = np.load(os.path.join(os.path.dirname(pretrained_path(name)), "samples.npz"))
    assert s["points"].shape[0] == 28 and len(set(s["category"].tolist())) == 14
    R, t = ja.assemble(params, s["points"], s["mask"], config)
    score = lambda t: {k: float(np.mean(v))
                       for k, v in object_metrics(s["points"], s["mask"], R, t, s["rot"], s["trans"]).items()}
    return s, score(t), score(np.zeros_like(np.asarray(t)))


def test_shipped_mating_model_is_far_from_chance_on_held_out_samples():
    _, m, _ = _score_shipped("mating")
    assert m["gd"] < CHANCE_GD - GD_MARGIN, m
    assert m["pa"] >= MIN_PA, m


FRACTURE_MAX_GD = 2.10               # the shipped model: 1.98 rad on these samples; the one before it 2.04; the paper-architecture one 2.13


def test_shipped_fracture_model_is_better_than_chance_on_held_out_samples():
    """28 test-split samples of 2..8 pieces stored with the checkpoint. The fracture model is
    far from the goal (test PA 4.5 %), so what is checked is where it beats chance: rotations
    (GD below random rotations by a margin) and translations (RMSE(T) below putting every piece
    at the object's centre: 18.3e-2 against 18.8e-2 here, so only a sanity check). The shipped
    model before the recipe (the paper's architecture after 250 steps: GD 2.13 rad, RMSE(T)
    19.4e-2) fails both. PA is not asserted: 5.0 % on these samples against 1.8 % for random
    rotations rests on too few pieces."""
    s, m, centre = _score_shipped("fracture")
    assert s["mask"].sum(1).max() > 2  # multi-part samples
    assert m["gd"] < FRACTURE_MAX_GD < CHANCE_GD, m
    assert m["rmse_t"] < centre["rmse_t"], (m, centre)
