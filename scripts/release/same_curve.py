#!/usr/bin/env python3
"""Same run, same curve: the release's training step and this project's, 50 steps from the same weights.

Usage (from the repository root, in this project's environment; the release's side runs in a
torch CPU environment of its own, named by ``--torch-python``)::

    python scripts/release/same_curve.py RELEASE_DIR --torch-python TORCH_VENV/bin/python

``RELEASE_DIR`` is a checkout of the paper's public release (the folder holding
``BreakingBad/``), imported with the stand-ins of ``make_fixture.py`` (whose loader this script
reuses) and edited nowhere. One command drives three processes that exchange npz files in a
scratch folder (``--work``):

1. here: a fixed, seeded list of batches (:func:`make_batches`: bar-like objects cut into 2 to
   4 parts of 64 points each, every part centred and turned by a known random rotation, padded
   to 4 parts with zeros as the release's loader pads), and the same batches reordered
   (:func:`reorder`), ``batches.npz``;
2. the torch environment: the release's ``VNNModel`` (``VN_DGCNN`` + ``Ori_Regressor``), built
   by its own constructor from ``torch.manual_seed(0)``, its weights rounded to float16 (so that
   the test fixture can hold them at half the size; every value is then exact in float32 and
   float64), saved as ``init.npz``; then 50 steps of its training step --
   ``BaseModel.loss_function`` around ``VNNModel._loss_function`` (the rotation and translation
   losses, weights 1, mean over objects), ``backward``, and the Adam of
   ``BaseModel.configure_optimizers`` (``weight_decay = 0``) -- per learning rate, in float32, in
   float64, and in float64 on each reordering of the batches, ``torch.npz``;
3. this environment, once per precision: the same weights through
   ``jax_assembly.release.from_release_vnn`` and the same runs of ``release.vnn_train_step``
   with ``optax.adam`` (batch norm in train mode over the valid parts, the release's losses),
   ``jax_float32.npz``, ``jax_float64.npz``;

then ``docs/results/release/same_curve.json`` (the curves, the per-step relative differences,
the tolerances and their rule, the command, the versions, the machine), ``same_curve.png``
beside it, and the test fixture ``tests/data/release_same_curve.npz`` (the initial weights and
the first batches, which ``tests/test_release_curve.py`` reruns).

Batch ``s % 10`` is step ``s``'s. The loss of a step is the one the release logs as
``train/loss``: that of the weights the step starts from, in train mode.

Learning rates: 1e-5 is the release's rate for its first 50 steps (its cosine schedule steps per
epoch and holds epoch 0 at ``min_lr = lr / 100``, the value ``CosineAnnealingWarmupRestarts``
sets at construction; an epoch of the everyday set is hundreds of steps); 1e-3 is its configured
rate, which the schedule reaches at epoch 1. Changed from the release's defaults, for a run of
minutes on a 2-core CPU: ``pc_feat_dim = 8`` (512), ``n_knn = 8`` (20; an attribute of
``VN_DGCNN``, set after construction), and ``check_equiv = False`` (True: a diagnostic that runs
a second, rotated forward pass in train mode under ``no_grad``; it changes the batch norms'
running averages, not the loss or the gradient).

Tolerances (:func:`tolerance`): float64, twice the running maximum of how far each side's run
is from the same side's run on reordered batches (the same run in exact arithmetic); float32,
twice the running maximum of how far each side's float32 run is from its float64 run.
"""
from __future__ import annotations

import argparse
import copy
import importlib
import importlib.util
import json
import os
import platform
import shlex
import subprocess
import sys
import tempfile
import time
import types

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(os.path.dirname(HERE))
SEED = 0
STEPS = 50
N_BATCHES = 10            # the batches cycle: each is seen 5 times in 50 steps
B, P, N = 2, 4, 64        # objects per batch, parts per object (padded), points per part
K = 8                     # n_knn
FEAT = 8                  # pc_feat_dim
CFG_LR = 1e-3             # configs/_base_/schedules/adam_cosine.py
LRS = (1e-5, 1e-3)        # the release's rate in epoch 0 (min_lr = CFG_LR / 100), and from epoch 1 on
BETAS, ADAM_EPS = (0.9, 0.999), 1e-8   # torch.optim.Adam's defaults, which the release keeps (checked)
REORDERINGS = 2           # reordered copies of the batches (float64 runs only)
VARIANTS = {"float32": ("plain",),
            "float64": ("plain",) + tuple(f"reordered{r}" for r in range(1, REORDERINGS + 1))}
FIXTURE_STEPS = 3         # steps the test reruns (the fixture holds their batches)
SAFETY = 2.0              # tolerance = SAFETY x the running maximum of the measured spread (tolerance())
FLOOR_ULPS = 64           # ... but at least this many roundings of the loss

OUT_JSON = os.path.join(REPO, "docs", "results", "release", "same_curve.json")
OUT_FIXTURE = os.path.join(REPO, "tests", "data", "release_same_curve.npz")


# ----------------------------------------------------------------------------- the batches
def _rotation(rng):
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def make_batches(n_batches=N_BATCHES, b=B, p=P, n=N, seed=SEED):
    """Bar-like objects: a bar along x (length 1, section 0.2 x 0.1, bent a little so that it has
    no symmetry) cut at random into 2 to ``p`` parts; each part's ``n`` points centred and turned
    by a random rotation ``Q`` (ground truth: rotation ``Q^T``, translation the centroid; the
    release's ``R p + t``). Padded parts: zero points, identity, zero translation, valid 0.
    Every array float32 (both sides read these very numbers)."""
    rng = np.random.default_rng(seed)
    pts = np.zeros((n_batches, b, p, n, 3), np.float32)
    rot = np.tile(np.eye(3, dtype=np.float32), (n_batches, b, p, 1, 1))
    trans = np.zeros((n_batches, b, p, 3), np.float32)
    valid = np.zeros((n_batches, b, p), np.float32)
    for i in range(n_batches):
        for j in range(b):
            parts = int(rng.integers(2, p + 1))
            edges = np.concatenate([[-0.5], np.sort(rng.uniform(-0.5, 0.5, parts - 1)), [0.5]])
            for q in range(parts):
                y = rng.uniform([edges[q], -0.1, -0.05], [edges[q + 1], 0.1, 0.05], (n, 3))
                y[:, 1] += 0.1 * np.sin(4 * y[:, 0])
                c = y.mean(0)
                Q = _rotation(rng)
                pts[i, j, q] = (y - c) @ Q.T
                rot[i, j, q], trans[i, j, q], valid[i, j, q] = Q.T, c, 1.0
    return {"points": pts, "valid": valid, "rot": rot, "trans": trans}


def reorder(batches, seed):
    """The same batches with the objects, the valid parts of each object (padded parts stay
    last, as the release's loader puts them) and the points of each part in another order:
    the same loss and gradient in exact arithmetic, other roundings (every sum over points,
    neighbours, parts and objects runs in another order)."""
    rng = np.random.default_rng(seed)
    out = {k: v.copy() for k, v in batches.items()}
    for i in range(len(out["points"])):
        objects = rng.permutation(out["points"].shape[1])
        for k in out:
            out[k][i] = out[k][i][objects]
        for j in range(out["points"].shape[1]):
            nv = int(out["valid"][i, j].sum())
            parts = np.concatenate([rng.permutation(nv), np.arange(nv, out["points"].shape[2])])
            for k in out:
                out[k][i, j] = out[k][i, j][parts]
            for q in range(nv):
                out["points"][i, j, q] = out["points"][i, j, q][rng.permutation(out["points"].shape[3])]
    return out


# ----------------------------------------------------------------------------- the release's side (torch)
class _Cfg(dict):
    """A yacs ``CfgNode`` stand-in: a dict with attribute access."""

    def __getattr__(self, name):
        try:
            return self[name]
        except KeyError:
            raise AttributeError(name) from None


def release_cfg():
    """The release's VNN configuration (configs/_base_/models/vnn.py, loss/vnn_loss.py,
    schedules/adam_cosine.py, default_exp.py) with the changes listed in the module docstring."""
    model = _Cfg(name="vnn", rot_type="rmat", encoder="vn_dgcnn", regressor="original", point_loss="point",
                 translation_embedding=False, check_equiv=False, with_corr=True, with_adv=False, rot_loss="geo",
                 pointloss="L2", pc_feat_dim=FEAT, close_eps=0.05, GoverD=3)
    loss = _Cfg(noise_dim=0, trans_loss_w=1.0, rot_loss_w=1.0, recons_loss_w=1.0, point_loss_w=1.0,
                embedding_loss_w=1.0, adv_loss_w=0.1, adv_G_loss_w=0.1, adv_D_loss_w=0.1)
    return _Cfg(model=model, loss=loss, data=_Cfg(dataset="geometry", max_num_part=P, data_keys=("part_ids",),
                                                  num_pc_points=N),
                optimizer=_Cfg(lr=CFG_LR, weight_decay=0.0, warmup_ratio=0.0, clip_grad=False, lr_scheduler="cosine",
                               lr_decay_factor=100.0),
                exp=_Cfg(num_epochs=1000, batch_size=32))


def load_vnn_model(root):
    """The release's ``VNNModel`` class (models/vnn/network.py, on the real ``BaseModel`` of
    models/modules/base_model.py and the real scheduler of utils/lr.py), imported with
    ``make_fixture.load_release``'s stand-ins and a few more for what those files import and
    the training step does not use (pytorch3d, pointnet2_ops, scipy where it is absent, the
    other names of ``multi_part_assembly.utils``)."""
    sys.path.insert(0, HERE)
    import make_fixture
    import torch
    rel = make_fixture.load_release(root)
    stub = make_fixture._stub

    def unused(*args, **kwargs):
        raise NotImplementedError("a stand-in: the training step does not use it")

    stub("pytorch3d")
    stub("pytorch3d.transforms", quaternion_to_matrix=unused)
    stub("pointnet2_ops", pointnet2_utils=types.SimpleNamespace(furthest_point_sample=unused))
    if importlib.util.find_spec("scipy") is None:
        stub("scipy")
        stub("scipy.spatial")
        stub("scipy.spatial.transform", Rotation=None)
        stub("scipy.optimize", linear_sum_assignment=unused)
    base_dir = os.path.join(root, "BreakingBad", "multi_part_assembly")

    def from_file(name, *path):
        spec = importlib.util.spec_from_file_location(name, os.path.join(base_dir, *path))
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        return mod

    lr_mod = from_file("release_lr", "utils", "lr.py")
    names = ["_get_clones", "chamfer_distance", "rot_pc", "transform_pc", "Rotation3D", "shape_cd_loss",
             "colorize_part_pc", "filter_wd_parameters", "trans_l2_loss", "rot_points_cd_loss", "rot_cosine_loss",
             "rot_points_l2_loss", "calc_part_acc", "calc_connectivity_acc", "trans_metrics", "rot_metrics"]
    stub("multi_part_assembly").__path__ = []
    stub("multi_part_assembly.utils", _valid_mean=rel["loss"]._valid_mean,
         CosineAnnealingWarmupRestarts=lr_mod.CosineAnnealingWarmupRestarts, **{n: unused for n in names})
    base = from_file("release_base_model", "models", "modules", "base_model.py")
    stub("multi_part_assembly.models", BaseModel=base.BaseModel, build_encoder=unused, StocasticPoseRegressor=unused)
    network = importlib.import_module("release_vnn.network")
    return network.VNNModel, torch


class _Rmat:
    """``Rotation3D`` of rotation matrices, as ``BaseModel.forward_pass`` makes of ``part_quat``
    (the batches hold the matrices themselves; ``to_rmat`` is all the loss calls)."""

    def __init__(self, rmat):
        self.rmat = rmat

    def to_rmat(self):
        return self.rmat


def torch_side(root, work, steps, lrs):
    VNNModel, torch = load_vnn_model(os.path.abspath(root))
    torch.set_num_threads(1)
    torch.manual_seed(SEED)
    model = VNNModel(release_cfg())
    model.encoder.n_knn = K
    with torch.no_grad():
        for t in model.state_dict().values():
            if t.is_floating_point():
                t.copy_(t.half().float())
    np.savez(os.path.join(work, "init.npz"), **{k: v.detach().numpy().copy() for k, v in model.state_dict().items()})
    data = dict(np.load(os.path.join(work, "batches.npz")))
    out = {"torch": np.array(torch.__version__)}
    for lr in lrs:
        for dtype, tdt in (("float32", torch.float32), ("float64", torch.float64)):
            for variant in VARIANTS[dtype]:
                m = copy.deepcopy(model).to(tdt)
                m.train()
                opt = m.configure_optimizers()[0][0]    # Adam, its lr set to min_lr by the epoch scheduler
                assert isinstance(opt, torch.optim.Adam) and tuple(opt.defaults["betas"]) == BETAS
                assert opt.defaults["eps"] == ADAM_EPS and opt.defaults["weight_decay"] == 0.0
                out["schedule_epoch0_lr"] = np.array(opt.param_groups[0]["lr"])
                for group in opt.param_groups:
                    group["lr"] = lr
                curve = []
                t0 = time.perf_counter()
                for s in range(steps):
                    i = s % N_BATCHES
                    batch = {"part_pcs": torch.from_numpy(data[f"{variant}.points"][i]).to(tdt),
                             "part_valids": torch.from_numpy(data[f"{variant}.valid"][i]),
                             "part_rot": _Rmat(torch.from_numpy(data[f"{variant}.rot"][i]).to(tdt)),
                             "part_trans": torch.from_numpy(data[f"{variant}.trans"][i])}
                    opt.zero_grad()
                    loss_dict = m.loss_function(batch, optimizer_idx=-1, mode="train")
                    loss_dict["loss"].backward()
                    opt.step()
                    curve.append([loss_dict[k].item() for k in ("loss", "rot_loss", "trans_loss")])
                tag = run_tag("torch", lr, dtype, variant)
                out[tag] = np.array(curve)
                out[tag + ".seconds"] = np.array(time.perf_counter() - t0)
                for k, v in m.state_dict().items():
                    out[f"{tag}.final.{k}"] = v.detach().numpy().copy()
                print(f"{tag}: {steps} steps in {float(out[tag + '.seconds']):.1f} s, loss {curve[0][0]:.5f} -> "
                      f"{curve[-1][0]:.5f}", flush=True)
    np.savez(os.path.join(work, "torch.npz"), **out)


# ----------------------------------------------------------------------------- this project's side (jax)
def jax_side(work, dtype, steps, lrs):
    import jax
    if dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    if REPO not in sys.path:
        sys.path.insert(0, REPO)
    from jax_assembly import release

    dt = np.dtype(dtype)
    init = dict(np.load(os.path.join(work, "init.npz")))
    data = dict(np.load(os.path.join(work, "batches.npz")))
    params0, stats0 = jax.tree_util.tree_map(lambda a: jnp.asarray(a, dt), release.from_release_vnn(init))
    step = jax.jit(release.vnn_train_step(adam(), K))
    out = {"jax": np.array(jax.__version__)}
    for lr in lrs:
        for variant in VARIANTS[dtype]:
            batches = [tuple(jnp.asarray(data[f"{variant}.{key}"][i], dt if key != "valid" else np.float32)
                             for key in ("points", "valid", "rot", "trans")) for i in range(N_BATCHES)]
            params, stats = params0, stats0
            opt_state = adam().init(params)
            opt_state.hyperparams["learning_rate"] = jnp.asarray(lr, dt)
            curve = []
            t0 = time.perf_counter()
            for s in range(steps):
                params, stats, opt_state, (loss, rot, trans) = step(params, stats, opt_state, batches[s % N_BATCHES])
                curve.append([float(loss), float(jnp.mean(rot)), float(jnp.mean(trans))])
                if s == 0:
                    t_first = time.perf_counter() - t0
            tag = run_tag("jax", lr, dtype, variant)
            out[tag] = np.array(curve)
            out[tag + ".seconds"] = np.array(time.perf_counter() - t0)
            out[tag + ".first_step_seconds"] = np.array(t_first)
            for k, v in release.to_release_vnn(jax.device_get(params), jax.device_get(stats)).items():
                out[f"{tag}.final.{k}"] = np.asarray(v)
            print(f"{tag}: {steps} steps in {float(out[tag + '.seconds']):.1f} s (the first {t_first:.1f} s), loss "
                  f"{curve[0][0]:.5f} -> {curve[-1][0]:.5f}", flush=True)
    np.savez(os.path.join(work, f"jax_{dtype}.npz"), **out)


def adam():
    """``optax.adam`` with torch's defaults; its learning rate in the state (one compilation for every rate)."""
    import optax
    return optax.inject_hyperparams(optax.adam)(learning_rate=CFG_LR, b1=BETAS[0], b2=BETAS[1], eps=ADAM_EPS)


SIDES = ("torch", "jax")


def run_tag(side, lr, dtype, variant):
    return f"{side}.lr{lr:g}.{dtype}.{variant}"


# ----------------------------------------------------------------------------- the comparison
def rel_diff(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return np.abs(a - b) / np.abs(b)


def tolerance(spread, dtype, safety=SAFETY, floor_ulps=FLOOR_ULPS):
    """Per step, the largest relative difference that the two sides' curves may show when they
    differ only in their roundings: ``max(safety * max(spread[:s + 1]), floor_ulps * eps)``.

    ``spread[s]`` is a measured distance, at step ``s``, between runs that differ only in their
    roundings (:func:`spreads`). If each side is within the spread of the exact curve, the two
    are at most twice it apart (``safety = 2``); a rounding difference, once grown through the
    Adam updates, persists, so the bound at step ``s`` is the running maximum up to ``s``; and
    one forward pass may differ by a few roundings of the loss (``floor_ulps`` of them)."""
    eps = float(np.finfo(dtype).eps)
    return np.maximum(safety * np.maximum.accumulate(np.asarray(spread, np.float64)), floor_ulps * eps)


def spreads(c):
    """The measured spreads from the curves ``c[(side, dtype, variant)]``.

    float64: the largest, over the two sides and the reorderings, of ``|run on reordered
    batches - run| / run`` (objects, parts and points in another order: every sum over them
    runs in another order, and nothing else changes). float32: the larger of the two sides'
    ``|float32 run - float64 run| / float64 run``, how far a float32 run drifts from the
    float64 one (the float32 check then says little beyond the float64 one: ``|jax32 -
    torch32|`` is at most the two drifts plus ``|jax64 - torch64|``)."""
    s64 = np.max([rel_diff(c[side, "float64", v], c[side, "float64", "plain"])
                  for side in SIDES for v in VARIANTS["float64"][1:]], axis=0)
    s32 = np.max([rel_diff(c[side, "float32", "plain"], c[side, "float64", "plain"]) for side in SIDES], axis=0)
    return {"float32": s32, "float64": s64}


def _tree_rel(a, b, keys):
    """``max |a - b| / max |b|`` over the arrays ``keys``."""
    num = max(float(np.max(np.abs(np.asarray(a[k], np.float64) - np.asarray(b[k], np.float64)))) for k in keys)
    den = max(float(np.max(np.abs(np.asarray(b[k], np.float64)))) for k in keys)
    return num / den


def _finals(npz, tag):
    pre = tag + ".final."
    return {k[len(pre):]: v for k, v in npz.items() if k.startswith(pre)}


def final_diffs(tz, jz, lr):
    """Relative differences of the final state dicts (plain batches), by kind of array. The
    biases before a batch norm have no effect on a train-mode loss (the batch mean removes
    them) and a zero gradient in exact arithmetic: Adam turns the roundings of that zero
    into steps of up to ``lr``, different on every side and precision."""
    f = {(side, dt): _finals(tz if side == "torch" else jz[dt], run_tag(side, lr, dt, "plain"))
         for side in ("torch", "jax") for dt in ("float32", "float64")}
    keys = sorted(k for k in f["jax", "float32"] if not k.endswith("num_batches_tracked"))
    pre_bn = {f"pose_predictor.{p}.bias" for p in ("fc_layers.0", "fc_layers.3", "rot_head.0", "trans_head.0")}
    stats = [k for k in keys if k.endswith(("running_mean", "running_var"))]
    groups = {"weights": [k for k in keys if k not in stats and k not in pre_bn],
              "biases before a batch norm": sorted(pre_bn), "running statistics": stats}
    pairs = {"jax64 vs torch64": (("jax", "float64"), ("torch", "float64")),
             "jax32 vs torch32": (("jax", "float32"), ("torch", "float32")),
             "torch32 vs torch64": (("torch", "float32"), ("torch", "float64")),
             "jax32 vs jax64": (("jax", "float32"), ("jax", "float64"))}
    return {g: {name: _tree_rel(f[a], f[b], ks) for name, (a, b) in pairs.items()} for g, ks in groups.items()}


def compare_run(tz, jz, lr):
    """One learning rate's curves, differences, spreads, tolerances and verdict."""
    npz = lambda side, dt: tz if side == "torch" else jz[dt]
    full = {(side, dt, v): npz(side, dt)[run_tag(side, lr, dt, v)]
            for side in SIDES for dt in VARIANTS for v in VARIANTS[dt]}
    c = {k: v[:, 0] for k, v in full.items()}
    run = {"lr": lr, "curves": {}, "rel_diff": {}, "spread": {}, "tolerance": {}, "worst": {}}
    for (side, dt, v), a in c.items():
        run["curves"][f"{side}{dt[-2:]}" + ("" if v == "plain" else f"_{v}")] = a.tolist()
    for side in SIDES:
        for dt in VARIANTS:
            parts = full[side, dt, "plain"]
            run["curves"][f"{side}{dt[-2:]}_rot"] = parts[:, 1].tolist()
            run["curves"][f"{side}{dt[-2:]}_trans"] = parts[:, 2].tolist()
    sp = spreads(c)
    ok = True
    for dt in VARIANTS:
        n = dt[-2:]
        tol = tolerance(sp[dt], dt)
        run["spread"][dt], run["tolerance"][dt] = sp[dt].tolist(), tol.tolist()
        worst, over = 0.0, 0.0
        for v in VARIANTS[dt]:
            cross = rel_diff(c["jax", dt, v], c["torch", dt, v])
            run["rel_diff"][f"jax{n}_vs_torch{n}" + ("" if v == "plain" else f"_{v}")] = cross.tolist()
            worst, over = max(worst, float(cross.max())), max(over, float(np.max(cross / tol)))
        plain = np.asarray(run["rel_diff"][f"jax{n}_vs_torch{n}"])
        run["worst"][dt] = {"jax_vs_torch": worst, "over_tolerance": over,
                            "first_step_above_1e-3": _first(plain > 1e-3)}
        ok &= over <= 1.0
    for side in SIDES:
        for v in VARIANTS["float64"][1:]:
            run["rel_diff"][f"{side}64_vs_itself_{v}"] = rel_diff(c[side, "float64", v],
                                                                  c[side, "float64", "plain"]).tolist()
        run["rel_diff"][f"{side}32_vs_{side}64"] = rel_diff(c[side, "float32", "plain"],
                                                            c[side, "float64", "plain"]).tolist()
    run["passed"] = bool(ok)
    run["final_state_rel_diff"] = final_diffs(tz, jz, lr)
    run["seconds"] = {run_tag(side, lr, dt, v): float(npz(side, dt)[run_tag(side, lr, dt, v) + ".seconds"])
                      for (side, dt, v) in full}
    return run


def _first(flags):
    idx = np.flatnonzero(flags)
    return int(idx[0]) if len(idx) else None


def write_results(work, out_json, fixture, command, lrs, wall, load0):
    tz = dict(np.load(os.path.join(work, "torch.npz")))
    jz = {dt: dict(np.load(os.path.join(work, f"jax_{dt}.npz"))) for dt in ("float32", "float64")}
    runs = {f"lr={lr:g}": compare_run(tz, jz, lr) for lr in lrs}
    result = {
        "what": "the release's VNNModel (VN_DGCNN + Ori_Regressor) training step and this project's "
                "(jax_assembly.release.vnn_train_step with optax.adam), 50 steps from the same initial weights and "
                "the same batches, at two learning rates; loss = the train-mode loss of the weights each step starts "
                "from (the release's train/loss)",
        "command": command,
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "processor": platform.machine(),
                    "load_average_at_start": load0, "note": "a shared 2-core CPU, no GPU"},
        "versions": {"torch": str(tz["torch"]), "jax": str(jz["float32"]["jax"]), "numpy": np.__version__,
                     "python": platform.python_version()},
        "setup": {"steps": int(len(tz[run_tag("torch", lrs[0], "float32", "plain")])), "batches": N_BATCHES,
                  "reorderings": REORDERINGS,
                  "objects_per_batch": B, "max_parts": P, "points": N, "n_knn": K, "pc_feat_dim": FEAT,
                  "learning_rates": list(lrs), "betas": list(BETAS), "adam_eps": ADAM_EPS, "weight_decay": 0.0,
                  "rot_loss": "geo", "seed": SEED,
                  "release_schedule_epoch0_lr": float(tz["schedule_epoch0_lr"]),
                  "initial_weights": "the release's own initialisation (torch.manual_seed(0)), rounded to float16",
                  "release_changes": {"pc_feat_dim": "8 (512)", "n_knn": "8 (20)", "check_equiv": "False (True)",
                                      "lr": "1e-5 = the release's rate in epoch 0 (its cosine schedule starts at "
                                            "min_lr = lr / 100); 1e-3 = its configured rate, from epoch 1"}},
        "tolerance_rule": {
            "float64_spread": "spread[s] = max over the two sides and the reorderings of |run on reordered batches - "
                              "run| / run at step s (objects, parts and points in another order: the same run in "
                              "exact arithmetic, other roundings)",
            "float32_spread": "spread[s] = max over the two sides of |float32 run - float64 run| / float64 run",
            "tolerance": f"tol[s] = max({SAFETY:g} * max(spread[:s+1]), {FLOOR_ULPS} * eps), per precision",
            "checks": "|jax - torch| / torch <= tol at every step: float64 on the plain and on every reordered "
                      "batches, float32 on the plain ones"},
        "runs": runs,
        "passed": all(r["passed"] for r in runs.values()),
        "wall_seconds": wall,
        "fixture": os.path.relpath(os.path.abspath(fixture), REPO),
        "fixture_steps": FIXTURE_STEPS,
    }
    os.makedirs(os.path.dirname(os.path.abspath(out_json)), exist_ok=True)
    with open(out_json, "w") as f:
        json.dump(result, f, indent=1)
        f.write("\n")
    plot(result, os.path.splitext(out_json)[0] + ".png")
    write_fixture(work, fixture, out_json, tz)
    for name, r in runs.items():
        for dt, w in r["worst"].items():
            print(f"{name} {dt}: jax vs torch worst {w['jax_vs_torch']:.3g} ({w['over_tolerance']:.2f} of the "
                  f"tolerance; first step above 1e-3: {w['first_step_above_1e-3']})")
    print(f"passed: {result['passed']}")
    return result


def write_fixture(work, fixture, out_json, tz):
    """The test's inputs: the initial weights (float16, exact) and the first batches."""
    init = dict(np.load(os.path.join(work, "init.npz")))
    data = dict(np.load(os.path.join(work, "batches.npz")))
    arrays = {}
    for k, v in init.items():
        if v.dtype.kind == "f":
            h = v.astype(np.float16)
            assert np.array_equal(h.astype(v.dtype), v), k
            v = h
        arrays[f"init.{k}"] = v
    for key in ("points", "valid", "rot", "trans"):
        arrays[f"batch.{key}"] = data[f"plain.{key}"][:FIXTURE_STEPS]
    meta = dict(steps=FIXTURE_STEPS, k=K, betas=list(BETAS), adam_eps=ADAM_EPS, seed=SEED,
                results=os.path.relpath(os.path.abspath(out_json), REPO), torch=str(tz["torch"]))
    os.makedirs(os.path.dirname(os.path.abspath(fixture)), exist_ok=True)
    np.savez_compressed(fixture, meta=np.array(json.dumps(meta, sort_keys=True)), **arrays)
    print(f"wrote {out_json}, its .png and {fixture} ({os.path.getsize(fixture) / 1e6:.2f} MB)")


def plot(result, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    runs = result["runs"]
    fig, axes = plt.subplots(2, len(runs), figsize=(5.2 * len(runs), 6.0), sharex=True, squeeze=False,
                             gridspec_kw={"height_ratios": [3, 2]})
    for col, (name, r) in enumerate(runs.items()):
        c, d, t = r["curves"], r["rel_diff"], r["tolerance"]
        steps = np.arange(len(c["torch32"]))
        a, b = axes[0, col], axes[1, col]
        a.plot(steps, c["torch64"], "-", color="C0", lw=2.5, alpha=0.45, label="release (torch), float64")
        a.plot(steps, c["jax64"], "--", color="C0", lw=1.2, label="this project (jax), float64")
        a.plot(steps, c["torch32"], "-", color="C3", lw=1.0, alpha=0.7, label="release, float32")
        a.plot(steps, c["jax32"], ":", color="C3", lw=1.2, label="this project, float32")
        a.set_title(f"{name}: same weights, same batches", fontsize=10)
        a.set_ylabel("training loss (geodesic + translation)")
        a.grid(alpha=0.3)
        a.legend(fontsize=7)
        floor = 1e-17
        b.semilogy(steps, np.maximum(d["jax64_vs_torch64"], floor), "o-", ms=2.5, color="C0", lw=1,
                   label="jax64 vs torch64")
        b.semilogy(steps, t["float64"], "-", color="C0", lw=0.8, alpha=0.6, label="float64 tolerance")
        b.semilogy(steps, np.maximum(d["jax32_vs_torch32"], floor), "s-", ms=2.5, color="C3", lw=1,
                   label="jax32 vs torch32")
        b.semilogy(steps, t["float32"], "-", color="C3", lw=0.8, alpha=0.6, label="float32 tolerance")
        b.semilogy(steps, np.maximum(d["torch64_vs_itself_reordered1"], floor), "-", color="0.5", lw=0.8,
                   label="release64 vs itself, reordered")
        b.set_xlabel("step")
        b.set_ylabel("relative difference")
        b.set_ylim(1e-16, 10)
        b.grid(alpha=0.3)
        b.legend(fontsize=7, ncol=2, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


# ----------------------------------------------------------------------------- driver
def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("release", nargs="?", help="checkout of the public release (the folder holding BreakingBad/)")
    ap.add_argument("--torch-python", default=os.environ.get("TORCH_PYTHON"),
                    help="python of a virtual environment with torch (CPU) and numpy (default: $TORCH_PYTHON)")
    ap.add_argument("--out", default=OUT_JSON, help="the JSON (the PNG goes beside it; default %(default)s)")
    ap.add_argument("--fixture", default=OUT_FIXTURE, help="the test fixture (initial weights, first batches)")
    ap.add_argument("--work", help="scratch folder for the exchanged npz files (default: a temporary one)")
    ap.add_argument("--steps", type=int, default=STEPS)
    ap.add_argument("--lr", type=float, nargs="+", default=list(LRS),
                    help="Adam's learning rates (default %(default)s)")
    ap.add_argument("--side", choices=("torch", "jax"), help=argparse.SUPPRESS)   # internal: one side's process
    ap.add_argument("--dtype", choices=("float32", "float64"), default="float32", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)

    if args.side == "torch":
        return torch_side(args.release, args.work, args.steps, args.lr)
    if args.side == "jax":
        return jax_side(args.work, args.dtype, args.steps, args.lr)
    if not args.release or not args.torch_python:
        ap.error("needs RELEASE_DIR and --torch-python (a python with torch CPU): see docs/research/release-parity.md")
    command = "python scripts/release/same_curve.py " + " ".join(shlex.quote(a) for a in (argv or sys.argv[1:]))
    load0 = list(os.getloadavg())
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        work = args.work or tmp
        os.makedirs(work, exist_ok=True)
        plain = make_batches()
        arrays = {f"plain.{k}": v for k, v in plain.items()}
        for r in range(1, REORDERINGS + 1):
            arrays.update({f"reordered{r}.{k}": v for k, v in reorder(plain, seed=SEED + r).items()})
        np.savez(os.path.join(work, "batches.npz"), **arrays)
        me = os.path.abspath(__file__)
        common = ["--work", work, "--steps", str(args.steps), "--lr", *map(repr, args.lr)]
        env = dict(os.environ, OMP_NUM_THREADS="1")
        subprocess.run([args.torch_python, me, os.path.abspath(args.release), "--side", "torch", *common],
                       check=True, env=env)
        for dtype in ("float32", "float64"):
            subprocess.run([sys.executable, me, "--side", "jax", "--dtype", dtype, *common], check=True,
                           env=dict(env, JAX_PLATFORMS="cpu"))
        write_results(work, args.out, args.fixture, command, args.lr, time.perf_counter() - t0, load0)


if __name__ == "__main__":
    main()
