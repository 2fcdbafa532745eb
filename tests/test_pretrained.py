"""The shipped checkpoints load by name and reproduce their stored reference outputs."""
import json
import os
import subprocess
import sys

import chex
import numpy as np
import pytest

import jax_assembly as ja
from jax_assembly.model import moves_network_poses
from jax_assembly.pretrained import available, pretrained_path, reference_input
from jax_assembly.testing import float32_atol

NAMES = available()


def test_the_two_benchmark_checkpoints_are_shipped():
    assert {"mating", "fracture"} <= set(NAMES)


@pytest.mark.parametrize("name", NAMES)
def test_checkpoint_loads_and_matches_reference(name):
    """The network's poses match the stored ones to float32 roundings; the final poses of a
    model with a geometric solve (contact ICP, the search over starts, the greedy pairs) or an
    object stage match to the part-accuracy threshold instead: those stages make discrete
    choices (top-K contact points, the best of 48 starts) that a rounding can flip. Measured
    on the mating_object reference: 8 inputs moved by 4 float32 roundings changed the
    network's rotations by at most 3.9e-5 but the final ones by up to 7.7e-2, while the
    largest per-part chamfer to the unmoved result stayed 3.0e-4 (threshold 1e-2). The check
    fails with the solve skipped (largest per-part chamfer 2.7e-2 for mating_contact, 1.3e-2
    for mating_object) and with the object stage skipped (1.9e-2)."""
    from jax_assembly.metrics import PA_THRESHOLD
    from jax_assembly.train.export import reference_outputs
    params, config = ja.load_checkpoint(name)
    ref = np.load(os.path.join(os.path.dirname(pretrained_path(name)), "reference.npz"))
    pts, mask = reference_input(config)
    np.testing.assert_array_equal(pts, ref["points"])
    out = reference_outputs(params, config, pts, mask)
    _assert_same_outputs((out["net_rot"], out["net_trans"]), (ref["net_rot"], ref["net_trans"]), pts, mask)
    if moves_network_poses(config):
        cd = _part_chamfers(pts, (out["rot"], out["trans"]), (ref["rot"], ref["trans"]))
        assert np.all(cd[mask] < PA_THRESHOLD), f"{name}: per-part chamfer to the stored assembly {cd[mask]}"
    else:
        _assert_same_outputs((out["rot"], out["trans"]), (ref["rot"], ref["trans"]), pts, mask)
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
    # the best shipped model for two fragments (pretrained.best_for: mating_object today)
    assert f"checkpoint '{ja.pretrained.best_for(2)}'" in res.stdout
    out = str(frag) + "_assembled"
    for f in ("assembled.ply", "poses.json", "before_after.png"):
        assert os.path.isfile(os.path.join(out, f))
    # the written poses are rotations and give the written mesh (whether the shipped model
    # assembles this box is not asserted; tests/test_assemble.py checks the files restore a
    # known object when the poses are right)
    doc = json.load(open(os.path.join(out, "poses.json")))
    assert doc["checkpoint"].startswith("mating") and sorted(doc["poses"]) == ["a.obj", "b.stl"]
    posed = []
    for name in ("a.obj", "b.stl"):
        R, t = np.array(doc["poses"][name]["R"]), np.array(doc["poses"][name]["t"])
        chex.assert_trees_all_close((R @ R.T, np.linalg.det(R)), (np.eye(3), 1.0), atol=float32_atol(1.0, depth=3, width=3))
        posed.append(trimesh.load(str(frag / name), process=False).vertices @ R.T + t)
    written = trimesh.load(os.path.join(out, "assembled.ply"), process=False).vertices
    size = float(np.ptp(np.concatenate(posed), axis=0).max())
    chex.assert_trees_all_close(np.asarray(written), np.concatenate(posed), rtol=0.0, atol=float32_atol(size, depth=2, width=3))


def test_checkpoint_dirs_resolve_from_shipped_names():
    from jax_assembly.train.checkpoint import resolve_checkpoint_dir
    assert resolve_checkpoint_dir("mating") == os.path.abspath(pretrained_path("mating"))
    with pytest.raises(FileNotFoundError, match="shipped: "):
        resolve_checkpoint_dir("no-such-checkpoint")


def _part_chamfers(pts_PxNx3, poses, other_poses):
    """Per part: the chamfer distance (the metrics' definition) between its points posed by
    ``poses`` and by ``other_poses``, each ``(R [P, 3, 3], t [P, 3])``."""
    from jax_assembly import geometry
    posed = [np.einsum("pij,pnj->pni", R, pts_PxNx3) + t[:, None] for R, t in (poses, other_poses)]
    return np.asarray(geometry.chamfer_distance(*map(np.float32, posed)))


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
    # overrides change the shipped config, not the parameters
    dest = export_checkpoint("mating", "other", "cmd", root=str(tmp_path), overrides=["data.eval_batch_size=3"])
    params2, config2 = ja.load_checkpoint(dest + "/checkpoint")
    assert config2.data.eval_batch_size == 3 and config2.model == shipped_config.model
    chex.assert_trees_all_equal(params2, shipped)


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


def _score(s, R, t):
    """Mean over the objects of GD, RMSE(T) and PA (each a mean over the object's valid
    parts, as in :func:`jax_assembly.metrics.object_metrics`)."""
    from jax_assembly import geometry
    from jax_assembly.metrics import part_correct
    m = s["mask"]
    per_part = {"gd": np.asarray(geometry.geodesic_distance(R, s["rot"])),
                "rmse_t": np.sqrt(np.mean((np.asarray(t) - s["trans"]) ** 2, axis=-1)),
                "pa": np.asarray(part_correct(s["points"], R, t, s["rot"], s["trans"]))}
    return {k: float(np.mean(np.sum(v * m, 1) / m.sum(1))) for k, v in per_part.items()}


def _centre(s, R):
    """Translations that put every part's centroid at the object's centre (the origin of the
    assembled frame), with rotations ``R``."""
    return -np.einsum("bpij,bpj->bpi", np.asarray(R, np.float64), s["points"].mean(2))


def _score_shipped(name, random_draws=8, poses=None):
    """The shipped model's scores on its stored test-split samples (2 per category, objects
    never trained on), and the baselines' on the same samples: every part unturned
    (``identity``), turned by Haar-random rotations (``random``, the mean of
    ``random_draws`` draws), and the model's rotations with every part at the centre (``centre``).
    ``poses``: a list that receives the model's ``(R, t)``."""
    from scipy.spatial.transform import Rotation
    params, config = ja.load_checkpoint(name)
    s = dict(np.load(os.path.join(os.path.dirname(pretrained_path(name)), "samples.npz")))
    assert s["points"].shape[0] == 28 and len(set(s["category"].tolist())) == 14
    # held out: every sample's shape is in the test split that the generator's split function gives
    assert "sample_id" in s, "samples.npz without sample ids: re-export it (python -m jax_assembly.train.export NAME)"
    test_shapes, other_shapes = _split_shapes(config.data)
    shapes = {i.rsplit("/", 1)[0] for i in s["sample_id"].tolist()}
    assert len(set(s["sample_id"].tolist())) == 28 and shapes <= test_shapes and not shapes & other_shapes, shapes
    R, t = ja.assemble(params, s["points"], s["mask"], config)
    if poses is not None:
        poses.append((R, t))
    eye = np.broadcast_to(np.eye(3, dtype=np.float32), s["rot"].shape)
    B, P = s["mask"].shape
    rng = np.random.default_rng(0)
    draws = []
    for _ in range(random_draws):
        Rr = Rotation.random(B * P, random_state=rng).as_matrix().reshape(B, P, 3, 3).astype(np.float32)
        draws.append(_score(s, Rr, _centre(s, Rr)))
    base = {"identity": _score(s, eye, _centre(s, eye)),
            "random": {k: float(np.mean([d[k] for d in draws])) for k in draws[0]},
            "centre": _score(s, R, _centre(s, R))}
    return s, _score(s, R, t), base


GD_MARGIN = 0.15      # mating: GD at least 15 % below the better chance baseline's
PA_FACTOR = 5         # and PA at least 5x chance's (at least one part's worth)
TRANS_MARGIN = 0.05   # RMSE(T) at least 5 % below the centre predictor's


def test_shipped_mating_model_is_far_from_chance_on_held_out_samples():
    """The 28 stored test-split samples (generator 1.3): GD 1.66 rad against 2.14 for
    unturned parts and 2.2 for random rotations, PA 30.4 % against 1.8 % and 0 %, RMSE(T)
    11.0e-2 against 12.6e-2 with every part at the centre. What is not asserted: beating a
    model that knows each object's up-axis and guesses its azimuth (GD pi/2 on average; 1.60
    rad and PA 41 % on these samples, most of them surfaces of revolution)."""
    s, m, base = _score_shipped("mating")
    chance_gd = min(base["identity"]["gd"], base["random"]["gd"])
    chance_pa = max(base["identity"]["pa"], base["random"]["pa"], 1 / s["mask"].sum())
    assert m["gd"] < (1 - GD_MARGIN) * chance_gd, (m, base)
    assert m["pa"] > PA_FACTOR * chance_pa, (m, base)
    assert m["rmse_t"] < (1 - TRANS_MARGIN) * base["centre"]["rmse_t"], (m, base)


FRACTURE_GD_MARGIN = 0.07     # the shipped model: 9.9 % below; with its rotations transposed: 4.8 % below
FRACTURE_TRANS_MARGIN = 0.01  # the shipped model: 2.3 % below; with no translation: 0 %


def test_shipped_fracture_model_is_better_than_chance_on_held_out_samples():
    """28 test-split samples of 2..8 pieces stored with the checkpoint (generator 1.3). The
    fracture model is far from the goal (test PA 4.5 %), so what is checked is where it beats
    chance, by a relative margin: rotations (GD 1.98 rad against 2.24 for unturned pieces and
    2.2 for random rotations: at least 7 % below) and translations (RMSE(T) 18.1e-2 against
    18.6e-2 with every piece at the object's centre: at least 1 % below, so only a sanity
    check). PA is not asserted: 4.3 % against 1.8 % for unturned or random rotations rests on
    too few pieces."""
    s, m, base = _score_shipped("fracture")
    assert s["mask"].sum(1).max() > 2  # multi-part samples
    chance_gd = min(base["identity"]["gd"], base["random"]["gd"])
    assert m["gd"] < (1 - FRACTURE_GD_MARGIN) * chance_gd, (m, base)
    assert m["rmse_t"] < (1 - FRACTURE_TRANS_MARGIN) * base["centre"]["rmse_t"], (m, base)


def _anchored_pa(s, R, t, anchor=None):
    """PA* of the poses ``(R, t)`` on the stored samples ``s`` (the largest part moved to its pose in
    ``s["rot"], s["trans"]`` with the whole prediction, the others scored; ``anchor``: that part,
    by default the largest)."""
    from jax_assembly import metrics
    pts, mask = s["points"], s["mask"]
    anchor = metrics.anchor_index(pts, mask) if anchor is None else anchor
    Ra, ta = metrics.anchored_poses(R, t, s["rot"], s["trans"], anchor)
    ok = np.asarray(metrics.part_correct(pts, Ra, ta, s["rot"], s["trans"]))
    scored = np.asarray(mask).copy()
    scored[np.arange(len(scored)), np.asarray(anchor)] = False
    return float(ok[scored].mean())


def test_shipped_contact_model_assembles_parts_relative_to_each_other():
    """``mating_contact`` on its 28 stored test-split samples: in its shipped config (the contact
    refinement with its search) the smaller part lands right relative to the largest (anchored
    PA*) clearly more often than from the same network's own poses, and the network itself is as
    far from chance as ``mating``. (Test split: PA* 55.3 % against 34.5 %.)"""
    import dataclasses
    poses = []
    s, m, base = _score_shipped("mating_contact", poses=poses)
    chance_gd = min(base["identity"]["gd"], base["random"]["gd"])
    assert m["gd"] < (1 - GD_MARGIN) * chance_gd, (m, base)
    params, config = ja.load_checkpoint("mating_contact")
    assert config.model.refine_iters > 0 and config.model.refine_starts > 1
    plain = dataclasses.replace(config, model=dataclasses.replace(config.model, refine_iters=0))
    pts, mask = s["points"], s["mask"]
    refined, own = _anchored_pa(s, *poses[0]), _anchored_pa(s, *ja.assemble(params, pts, mask, plain))
    assert refined >= own + 0.1, (refined, own)


def test_shipped_object_model_poses_whole_objects_and_keeps_the_contact_stage():
    """``mating_object``: its first stage is the shipped ``mating_contact`` (same parameters and
    refinement settings; the parts placed by the greedy assembly with its overlap penalty instead
    of the search part by part); its object model, on the 28 stored test samples assembled by their
    ground truth (1024 points, 512 per piece) and turned by Haar-random rotations, places the
    whole object (PA of the one part) far more often than ``mating``'s network does on the same
    clouds, the weights it was warm-started from (75.0 % against 42.9 % here; on the validation
    split 74.3 % against 46.4 %)."""
    import dataclasses

    import jax
    from scipy.spatial.transform import Rotation

    from jax_assembly.metrics import part_correct
    from jax_assembly.model import forward, object_stage_config
    params, config = ja.load_checkpoint("mating_object")
    first, first_config = ja.load_checkpoint("mating_contact")
    assert config.model.object_pose
    # the first stage's network and refinement settings, grown pair by pair with the overlap penalty
    # (model.refine_greedy, model.refine_overlap) where mating_contact searches part by part
    assert config.model.refine_greedy and config.model.refine_overlap == 1.0 and not first_config.model.refine_greedy
    assert dataclasses.replace(config.model, object_pose=False, refine_greedy=False, refine_overlap=0.0) == first_config.model
    for key in ("encoder", "head"):
        for a, b in zip(jax.tree_util.tree_leaves(params["gen"][key]), jax.tree_util.tree_leaves(first["gen"][key])):
            np.testing.assert_array_equal(a, b)
    s = dict(np.load(os.path.join(os.path.dirname(pretrained_path("mating_object")), "samples.npz")))
    assert s["mask"].all() and s["points"].shape[1:] == (2, 512, 3)
    y = (np.einsum("bpij,bpnj->bpni", s["rot"], s["points"]) + s["trans"][:, :, None]).reshape(-1, 1024, 3)
    Q = Rotation.random(len(y), random_state=np.random.default_rng(0)).as_matrix().astype(np.float32)
    c = y.mean(1, keepdims=True)
    x = np.einsum("bij,bnj->bni", Q, y - c)[:, None]
    gt_rot, gt_trans = np.swapaxes(Q, -1, -2)[:, None], c
    ones = np.ones((len(y), 1), bool)
    mating, _ = ja.load_checkpoint("mating")

    def whole_pa(gen):
        out = forward({"gen": gen}, x, ones, object_stage_config(config))
        return float(np.mean(np.asarray(part_correct(x, out["rot"], out["trans"], gt_rot, gt_trans))))

    pa_object, pa_mating = whole_pa(params["gen"]["object"]), whole_pa(mating["gen"])
    assert pa_object >= 0.6 and pa_object >= pa_mating + 0.1, (pa_object, pa_mating)


def test_shipped_register_model_places_pieces_relative_to_each_other():
    """``fracture_register``: the shipped ``fracture`` network with a contact head, every pair of
    pieces registered on the predicted contact points and the pieces placed along the exclusive
    tree (``model.refine_register``). On the first 4 of its stored test-split samples (Bottle,
    Bowl, Box, Bracket: 3-5 pieces, held out; the registration of all 14 costs four times as long)
    pieces land right relative to the largest one (PA*) at least as often as from the same
    network's own poses, and the registration, not the network, places most of them. (Test split:
    PA* 5.06 % against the network's 2.00 %, the README's table; on these 4 samples 1 of the 10
    scored pieces against 0, on all 14 also 1 of 49 against 0: too few to assert a margin, which
    the test split measures.)"""
    import dataclasses

    from jax_assembly import metrics
    params, config = ja.load_checkpoint("fracture_register")
    assert config.model.refine_register and config.model.contact_head
    s = dict(np.load(os.path.join(os.path.dirname(pretrained_path("fracture_register")), "samples.npz")))
    assert len(set(s["category"].tolist())) == 14 and s["mask"].sum(1).max() > 2
    test_shapes, other_shapes = _split_shapes(config.data)
    shapes = {i.rsplit("/", 1)[0] for i in s["sample_id"].tolist()}
    assert shapes <= test_shapes and not shapes & other_shapes, shapes
    s = {k: v[:4] for k, v in s.items()}
    assert s["mask"][:, 5:].sum() == 0
    s.update({k: s[k][:, :5] for k in ("points", "mask", "rot", "trans")})  # 5 part slots hold them
    pts, mask = s["points"], s["mask"]
    plain = dataclasses.replace(config, model=dataclasses.replace(config.model, refine_register=False,
                                                                  refine_overlap=0.0))
    R, t = ja.assemble(params, pts, mask, config)
    Rn, tn = ja.assemble(params, pts, mask, plain)
    registered, own = _anchored_pa(s, R, t), _anchored_pa(s, Rn, tn)
    assert registered >= own, (registered, own)
    # relative to the largest part, the registration moved most pieces away from the network's place
    anchor = metrics.anchor_index(pts, mask)
    Rb, tb = metrics.anchored_poses(Rn, tn, s["rot"], s["trans"], anchor)
    still = _anchored_pa(dict(s, rot=np.asarray(Rb), trans=np.asarray(tb)), R, t, anchor)
    assert still < 0.5, still
