import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest
import trimesh
from PIL import Image
from scipy.spatial.transform import Rotation

from jax_assembly import plots, render


def _png(path):
    """``[H, W, 3]`` float RGB in [0, 1] of a written PNG."""
    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"), float) / 255.0


def _colour_count(img, rgb, smin):
    """Pixels equal to ``s * rgb`` (a shaded part colour) for some ``s`` in ``[smin, 1]``."""
    rgb = np.asarray(rgb, float)
    s = img @ rgb / (rgb @ rgb)
    resid = np.abs(img - s[..., None] * rgb).max(-1)
    return int(((resid < 0.04) & (s > smin) & (s < 1.02)).sum())


def _blobs(centres, n=300, seed=0):
    rng = np.random.default_rng(seed)
    return np.stack([c + 0.3 * rng.normal(size=(n, 3)) for c in np.asarray(centres, float)])


def test_part_colors_fixed_distinct_and_prefix_stable():
    c = render.part_colors(30)
    assert c.shape == (30, 3) and c.dtype == float
    assert np.all((c >= 0) & (c <= 1))
    np.testing.assert_array_equal(render.part_colors(7), c[:7])
    np.testing.assert_array_equal(render.part_colors(30), c)
    # tab10 first
    np.testing.assert_allclose(c[0], [0x1F / 255, 0x77 / 255, 0xB4 / 255])
    np.testing.assert_allclose(c[1], [0xFF / 255, 0x7F / 255, 0x0E / 255])
    d = np.abs(c[:, None] - c[None]).max(-1) + np.eye(30)
    assert d.min() > 0.05
    assert render.part_colors(0).shape == (0, 3)


def test_render_panels_size_and_part_colours(tmp_path):
    pts = _blobs([[-2, 0, 0], [0, 0, 0], [2, 0, 0]])
    path = tmp_path / "sub" / "panels.png"
    out = render.render_panels(path, [pts, pts[::-1]], ["a", "b"], suptitle="s", dpi=50, panel_size=3.0)
    assert out == path and path.stat().st_size > 0
    img = _png(path)
    assert img.shape == (150, 300, 3)
    assert img.var() > 0
    for k, rgb in enumerate(render.part_colors(3)):
        assert _colour_count(img, rgb, smin=0.5) > 20, k
    # only the colours of the 3 parts appear
    assert _colour_count(img, render.part_colors(4)[3], smin=0.5) == 0


def test_masked_part_is_not_drawn_and_does_not_move_limits(tmp_path):
    pts = _blobs([[-1, 0, 0], [1, 0, 0], [50, 50, 50]])
    mask = np.array([True, True, False])
    ax = render.render_parts(None, pts, mask)
    ref = render.render_parts(None, pts[:2])
    far = render.render_parts(None, pts)
    for get in ("get_xlim", "get_ylim", "get_zlim"):
        np.testing.assert_allclose(getattr(ax, get)(), getattr(ref, get)())
    assert getattr(far, "get_xlim")()[1] > 40  # the padded part would have moved them
    lo, hi = render.part_bounds(pts, mask)
    assert hi.max() < 10 and lo.min() > -10

    path = render.render_panels(tmp_path / "m.png", [pts], ["masked"], masks=[mask], dpi=60)
    img = _png(path)
    colours = render.part_colors(3)
    assert _colour_count(img, colours[0], smin=0.5) > 20
    assert _colour_count(img, colours[1], smin=0.5) > 20
    assert _colour_count(img, colours[2], smin=0.3) == 0


def test_mesh_boxes_render_shaded_and_face_budget(tmp_path):
    boxes = [trimesh.creation.box(extents=(1, 1, 1)).apply_translation((1.3 * i, 0, 0)) for i in range(2)]
    path = render.render_panels(tmp_path / "boxes.png", [boxes], ["boxes"], dpi=60)
    img = _png(path)
    assert img.shape == (240, 240, 3) and img.var() > 0
    for rgb in render.part_colors(2):
        assert _colour_count(img, rgb, smin=0.4) > 50

    # a large mesh is subsampled to the budget while the small boxes stay whole
    sphere = trimesh.creation.icosphere(subdivisions=3).apply_translation((0, 3, 0))  # 1280 faces
    ax = render.render_parts(None, boxes + [sphere], max_faces=500)
    (coll,) = ax.collections
    face_rgb = coll.get_facecolor()[:, :3]
    assert len(face_rgb) == 500
    for k, rgb in enumerate(render.part_colors(3)):
        on_colour = np.abs(np.cross(face_rgb, rgb)).max(-1) < 1e-6
        assert on_colour.sum() == (12 if k < 2 else 500 - 24), k
    ax = render.render_parts(None, boxes + [sphere], mask=[True, True, False], max_faces=500)
    assert len(ax.collections[0].get_facecolor()) == 24


def test_render_panels_shared_limits(tmp_path):
    pts = _blobs([[-1, 0, 0], [1, 0, 1]])
    panels, titles = [pts, 0.5 * pts], ["t", "t"]
    own = _png(render.render_panels(tmp_path / "own.png", panels, titles, dpi=40))
    # each panel frames its own parts: a scaled copy looks the same
    np.testing.assert_array_equal(own[:, :160], own[:, 160:])
    shared = _png(render.render_panels(tmp_path / "shared.png", panels, titles, dpi=40, share_limits=(0, -1)))
    np.testing.assert_array_equal(shared[:, :160], own[:, :160])
    def width(im):  # horizontal extent of the coloured (not grey text) pixels
        cols = np.nonzero((im.max(-1) - im.min(-1) > 0.15).any(0))[0]
        return cols.max() - cols.min()

    assert abs(width(shared[:, 160:]) / width(shared[:, :160]) - 0.5) < 0.1  # half size in one box


def test_mixed_lists_and_empty_panel(tmp_path):
    box = trimesh.creation.box()
    cloud = np.random.default_rng(0).normal(size=(100, 3)) + [3, 0, 0]
    ragged = [cloud, cloud[:10] - 3]
    path = render.render_panels(tmp_path / "mix.png", [[box, cloud], ragged, [cloud]],
                                ["mixed", "ragged", "all padded"], masks=[None, None, [False]], dpi=40)
    assert _png(path).shape == (160, 480, 3)
    assert render.part_bounds([cloud], [False]) is None
    # non-finite rows (e.g. padded points) are not drawn and do not enter the bounds
    holey = np.concatenate([_blobs([[0, 0, 0]], n=400)[0], [[np.nan, 0, 0], [np.inf, 9, 9]]])
    lo, hi = render.part_bounds([holey])
    np.testing.assert_array_equal(lo, holey[:-2].min(0))
    np.testing.assert_array_equal(hi, holey[:-2].max(0))
    render.render_panels(tmp_path / "holey.png", [[holey], [holey[-2:]]], ["nan", "no finite point"], dpi=60)
    assert _colour_count(_png(tmp_path / "holey.png"), render.part_colors(1)[0], smin=0.5) > 20


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match=r"\[P, N, 3\]"):
        render.render_parts(None, np.zeros((10, 3)))
    with pytest.raises(ValueError, match="mask must have shape"):
        render.render_parts(None, np.zeros((2, 5, 3)), mask=[True])
    with pytest.raises(ValueError, match="part 1"):
        render.render_parts(None, [np.zeros((4, 3)), np.zeros((4, 2))])
    with pytest.raises(ValueError, match="titles"):
        render.render_panels("unused.png", [np.zeros((1, 2, 3))], ["a", "b"])


def _assembly(P=8, N=512, seed=0):
    rng = np.random.default_rng(seed)
    sphere = rng.normal(size=(P * N * 4, 3))
    sphere /= np.linalg.norm(sphere, axis=1, keepdims=True)
    octant = (sphere[:, 0] > 0) + 2 * (sphere[:, 1] > 0) + 4 * (sphere[:, 2] > 0)
    whole = np.stack([sphere[octant == p % 8][:N] for p in range(P)])
    rot_gt = Rotation.random(P, random_state=seed).as_matrix()
    trans_gt = rng.normal(size=(P, 3)) * 0.1
    # inputs: x_in = R_gt^T (x - t_gt), so that the gt pose maps them back
    inputs = np.einsum("pnj,pji->pni", whole - trans_gt[:, None], rot_gt)
    return inputs, rot_gt, trans_gt


def test_assembly_comparison_poses_parts_and_is_deterministic(tmp_path):
    inputs, rot_gt, trans_gt = _assembly()
    mask = np.ones(len(inputs), bool)
    mask[2] = False  # (not the last part: colour 7 is tab10 grey, which antialiased text also yields)
    rot_pred = rot_gt @ Rotation.from_rotvec(np.full((8, 3), 0.2)).as_matrix()
    trans_pred = trans_gt + 0.05
    a = render.render_assembly_comparison(tmp_path / "a.png", inputs, mask, rot_pred, trans_pred,
                                          rot_gt, trans_gt, title="x", dpi=50)
    b = render.render_assembly_comparison(tmp_path / "b.png", inputs, mask, rot_pred, trans_pred,
                                          rot_gt, trans_gt, title="x", dpi=50)
    img = _png(a)
    assert img.shape == (200, 600, 3)
    np.testing.assert_array_equal(img, _png(b))
    colours = render.part_colors(8)
    for p in [0, 1, 3, 4, 5, 6]:
        assert _colour_count(img, colours[p], smin=0.5) > 5, p
    assert _colour_count(img, colours[2], smin=0.5) == 0

    # the posed panels are exactly those of the parts posed by hand with pts @ R.T + t
    pred = np.stack([inputs[p] @ rot_pred[p].T + trans_pred[p] for p in range(8)])
    gt = np.stack([inputs[p] @ rot_gt[p].T + trans_gt[p] for p in range(8)])
    c = render.render_panels(tmp_path / "c.png", [inputs, pred, gt], ["input parts", "prediction", "ground truth"],
                             suptitle="x", masks=[mask] * 3, share_limits=(1, 2), dpi=50)
    np.testing.assert_array_equal(_png(c)[:, 200:], img[:, 200:])

    # pred == gt: the two posed panels coincide below their titles
    same = render.render_assembly_comparison(tmp_path / "s.png", inputs, mask, rot_gt, trans_gt,
                                             rot_gt, trans_gt, dpi=50)
    img = _png(same)[40:]
    np.testing.assert_array_equal(img[:, 200:400], img[:, 400:])
    assert not np.array_equal(img[:, :200], img[:, 200:400])


def test_assembly_comparison_inputs_are_spread_apart(tmp_path):
    # identical overlapping inputs: spread out, every part colour is visible
    inputs = np.repeat(_blobs([[0, 0, 0]], n=400), 3, axis=0)
    eye, zero = np.tile(np.eye(3), (3, 1, 1)), np.zeros((3, 3))
    path = render.render_assembly_comparison(tmp_path / "o.png", inputs, None, eye, zero, eye, zero, dpi=50)
    left = _png(path)[:, :200]
    for rgb in render.part_colors(3):
        assert _colour_count(left, rgb, smin=0.5) > 20


def test_panels_draw_one_artist_each_and_cap_the_mesh_faces():
    """What keeps the renders fast (their wall-clock time belongs to bin/bench, not to a test
    on a loaded machine): all point clouds of a panel are one scatter, whatever the number of
    parts, and all meshes one collection of at most ``max_faces`` faces."""
    inputs, _, _ = _assembly()
    ax = render.render_parts(None, inputs)
    assert len(ax.collections) == 1
    assert len(ax.collections[0].get_offsets()) == inputs.shape[0] * inputs.shape[1]
    sphere = trimesh.creation.icosphere(subdivisions=5)          # 20480 faces each
    ax = render.render_parts(None, [sphere, sphere.copy().apply_translation([3, 0, 0])], max_faces=3000)
    assert len(ax.collections) == 1
    faces = len(ax.collections[0].get_facecolor())
    assert 2900 <= faces <= 3000, faces


def test_rendering_leaves_the_users_backend_alone(tmp_path):
    code = (
        "import sys, matplotlib, numpy as np\n"
        "from jax_assembly import render\n"
        f"render.render_panels({str(tmp_path / 'h.png')!r}, [np.ones((1, 4, 3))], ['a'], dpi=20)\n"
        "assert 'matplotlib.pyplot' not in sys.modules\n"
        "assert matplotlib.get_backend() == 'svg', matplotlib.get_backend()\n"
    )
    env = dict(os.environ, MPLBACKEND="svg", JAX_PLATFORMS="cpu")
    env.pop("DISPLAY", None)
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "h.png").stat().st_size > 0


def _write_metrics(path, rng):
    with open(path, "w") as f:
        for step in range(10, 501, 10):
            f.write(json.dumps({"step": step, "split": "train", "loss": float(np.exp(-step / 200) + 0.1 * rng.random()),
                                "loss/rot": 0.5, "lr": 1e-4, "time": 0.1 * step}) + "\n")
            if step % 100 == 0:
                f.write(json.dumps({"step": step, "split": "val", "pa": step / 1000,
                                    "cd": float("nan") if step == 200 else 0.004}) + "\n")
        f.write("\n")  # blank lines are skipped


def test_plot_training_curves(tmp_path):
    path = tmp_path / "metrics.jsonl"
    _write_metrics(path, np.random.default_rng(0))
    out = plots.plot_training_curves(path, tmp_path / "curves.png")
    img = _png(out)
    # default keys loss, loss/rot, lr, pa, cd (not step/time): 3 x 2 grid of 4x3 inch subplots
    assert img.shape == (600, 1200, 3) and img.var() > 0
    assert _colour_count(img, render.part_colors(2)[1], smin=0.9) > 20  # val series (C1 = tab10 orange)
    out = plots.plot_training_curves(path, tmp_path / "two.png", keys=["loss", "pa"])
    assert _png(out).shape == (300, 800, 3)
    with pytest.raises(ValueError, match=r"metrics\.jsonl.*'nope'"):
        plots.plot_training_curves(path, tmp_path / "x.png", keys=["nope"])


def test_plot_training_curves_bad_files(tmp_path):
    empty = tmp_path / "empty.jsonl"
    empty.write_text("")
    with pytest.raises(ValueError, match="empty.jsonl"):
        plots.plot_training_curves(empty, tmp_path / "x.png")
    blank = tmp_path / "blank.jsonl"
    blank.write_text("\n  \n")
    with pytest.raises(ValueError, match="blank.jsonl"):
        plots.plot_training_curves(blank, tmp_path / "x.png")
    bad = tmp_path / "bad.jsonl"
    bad.write_text('{"step": 1, "loss": 1.0}\n{"step": 2, "loss": \n')
    with pytest.raises(ValueError, match="bad.jsonl:2"):
        plots.plot_training_curves(bad, tmp_path / "x.png")
    nostep = tmp_path / "nostep.jsonl"
    nostep.write_text('{"loss": 1.0}\n')
    with pytest.raises(ValueError, match="nostep.jsonl:1"):
        plots.plot_training_curves(nostep, tmp_path / "x.png")
    only_time = tmp_path / "time.jsonl"
    only_time.write_text('{"step": 1, "time": 1.0}\n')
    with pytest.raises(ValueError, match="time.jsonl"):
        plots.plot_training_curves(only_time, tmp_path / "x.png")
    assert not (tmp_path / "x.png").exists()
