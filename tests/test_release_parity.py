"""Parity with the public release: its own modules (run on CPU torch by
``scripts/release/make_fixture.py``, stored in ``tests/data/release_parity.npz``) against this
project's layers, through the converter of :mod:`jax_assembly.release`.

Every module is compared forward (all outputs) and backward (the gradient of the fixture's
scalar loss ``sum_o sum(out_o * w_o)`` with respect to every input), in eval mode (running
averages) and, for modules with batch norm, in train mode (batch statistics, and the updated
running averages). Tolerances are :func:`jax_assembly.testing.float32_atol` of the reference's
own scale, the depth of the module (layers of sums) and its widest sum, times the
conditioning of its batch norms (:func:`_bn_conditioning`); the largest error measured is 15 %
of its bound (docs/research/release-parity.md lists them). The whole encoder is also compared
in float64 on both sides (the fixture runs the release in float64 too), and its input gradient
only there: in float32, isolated entries of that gradient sit at leaky-ReLU kinks (a dot
product within rounding of zero takes the other branch; measured: 2 or 3 of 288 entries above
a tenth of the float32 bound, the largest 3.5e-3 of the gradient's scale, the median 3e-6),
while in float64 they agree to 0.4 % of the float64 bound (2.7e-10 absolute).

The checks fail on a deliberately broken layer (``test_parity_fails_on_a_broken_layer``,
:data:`BROKEN`): a leaky-ReLU slope of 0.25 instead of 0.2 (error 0.17), its direction map
transposed (1.9), its epsilon at this project's 1e-6 instead of the release's 1e-9 (1.3e-4,
against a tolerance of 6e-6), the batch norm with per-part statistics (this project's
stateless ``vn.norm_apply(..., "instance")``: 0.70) or with batch statistics in eval mode (1.9),
the edge feature ``[x_j, x_i]`` instead of ``[x_j - x_i, x_i]`` (2.7), the kNN graph without
the point itself, the 6D rotation with its vectors as columns (this project's MLP head's
convention before it read the rows too) instead of the release's rows (1.7), the discriminator's edge feature ``[x_j - x_i,
x_i]`` instead of its ``[x_j, x_i]`` (0.041 against 1.0e-3) and the VN regressor's invariant
features flattened coordinate-major (0.16 against 4.0e-3).

The two large modules (VN_Regressor, the Discriminator) are stored without their weights: the
fixture records a seed and their state dicts' names, shapes and kinds, and :func:`_state_dict`
draws them again with the fixture script's ``seeded_state`` (numpy only).
"""
from __future__ import annotations

import functools
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jax_assembly import batch_norm, geometry, graph, release, vn
from jax_assembly.config import ModelConfig
from jax_assembly.model import init_params
from jax_assembly.model.correlation import dense_G
from jax_assembly.model.encoder import vn_encoder_apply
from jax_assembly.model.heads import MLPPoseHead
from jax_assembly.testing import float32_atol

FAST_COMPILE = {"xla_backend_optimization_level": 0}
"""The parity checks run each function once: compile it fast (half the time), not for speed."""
FIXTURE = os.path.join(os.path.dirname(__file__), "data", "release_parity.npz")


@functools.lru_cache(maxsize=1)
def _fixture():
    z = np.load(FIXTURE)
    return {k: z[k] for k in z.files}, json.loads(str(z["meta"]))


def _entry(name):
    arrays, meta = _fixture()
    out = {"meta": meta["modules"][name]}
    for key, a in arrays.items():
        if key.startswith(name + "."):
            kind, rest = key[len(name) + 1:].split(".", 1)
            out.setdefault(kind, {})[rest] = a.astype(np.float32) if a.dtype == np.float16 else a
    return out


def _seq(d):
    return [d[str(i)] for i in range(len(d))] if d else []


def vn_layout(x):
    """Release ``[B, C, 3, *rest]`` -> this project's ``[B, *rest, C, 3]``."""
    x = np.asarray(x)
    return np.transpose(x, (0,) + tuple(range(3, x.ndim)) + (1, 2))


def _bn_conditioning(stats, params=None):
    """How much batch norms can amplify a rounding of their input: ``1 / sqrt(var + eps)`` at the
    smallest running variance; with ``params``, the product over the chain of layers of
    ``max |gamma| / sqrt(min var + eps)`` (at least 1 each), for a whole network's gradient."""
    flat = jax.tree_util.tree_flatten_with_path(stats)[0]
    v = [float(np.min(a)) for path, a in flat if getattr(path[-1], "key", None) == "var"]
    if params is None:
        return 1.0 / np.sqrt(min(v) + batch_norm.EPS) if v else 1.0
    g = [float(np.max(np.abs(a))) for path, a in jax.tree_util.tree_flatten_with_path(params)[0]
         if getattr(path[-1], "key", None) in ("gamma", "scale")]
    return float(np.prod([max(1.0, max(g) / np.sqrt(x + batch_norm.EPS)) for x in v]))


FLOAT64_EPS = float(np.finfo(np.float64).eps)


def compare(got, want, depth, width, conditioning=1.0, what="", float64=False):
    """``got`` against the release's ``want``, within the float32 (or float64) bound of the module's sums."""
    got, want = np.asarray(got, np.float64), np.asarray(want, np.float64)
    assert got.shape == want.shape, f"{what}: shape {got.shape} != release {want.shape}"
    atol = float32_atol(np.max(np.abs(want)) + 1e-30, depth=depth, width=width, conditioning=conditioning)
    if float64:
        atol *= FLOAT64_EPS / np.finfo(np.float32).eps
    err = float(np.max(np.abs(got - want)))
    assert err <= atol, f"{what}: max error {err:.3g} > atol {atol:.3g} (scale {np.max(np.abs(want)):.3g})"
    return err


def run_parity(name, fn, to_inputs, to_outputs, depth, width, modes=None, conditioning=1.0, grad_inputs=None,
               stats_map=None):
    """Compare ``fn(train, *inputs) -> (outputs, new_stats)`` with the release module ``name``.

    ``to_inputs`` maps the fixture's inputs to this project's, ``to_outputs`` the release's
    outputs (a list) to the layout ``fn`` returns (a list); gradients of the release's loss
    are compared in this project's input layout, for the inputs listed in ``grad_inputs``.
    """
    e = _entry(name)
    xs = [jnp.asarray(a) for a in to_inputs(_seq(e["x"]))]
    ws = to_outputs(_seq(e["w"]))
    grad_inputs = tuple(range(len(xs))) if grad_inputs is None else grad_inputs
    modes = tuple(modes or e["meta"]["modes"])

    def loss(train, *args):
        outs, stats = fn(train, *args)
        return sum(jnp.sum(o * w) for o, w in zip(outs, ws)), (outs, stats)

    def all_modes(*args):  # one compilation for every mode
        if not grad_inputs:
            return [((), loss(mode == "train", *args)[1]) for mode in modes]
        return [jax.grad(functools.partial(loss, mode == "train"), argnums=grad_inputs, has_aux=True)(*args)
                for mode in modes]

    results = jax.jit(all_modes, compiler_options=FAST_COMPILE)(*xs)
    errs = {}
    for mode, (grads, (outs, stats)) in zip(modes, results):
        tag = "" if mode == "train" else "e"
        want_y, want_g = to_outputs(_seq(e["y" + tag])), to_inputs(_seq(e["g" + tag]))
        for i, (o, w) in enumerate(zip(outs, want_y)):
            errs[f"{mode} out{i}"] = compare(o, w, depth, width, conditioning, f"{name} {mode} output {i}")
        for i, g in zip(grad_inputs, grads):
            errs[f"{mode} grad{i}"] = compare(g, want_g[i], depth + 1, width, conditioning,
                                              f"{name} {mode} input gradient {i}")
        if mode == "train" and "s" in e:
            flat = {".".join(str(getattr(k, "key", k)) for k in path): v
                    for path, v in jax.tree_util.tree_flatten_with_path(stats)[0]}
            assert flat, f"{name}: train mode returned no running statistics"
            for key, got in flat.items():
                compare(got, e["s"][stats_map[key]], depth, width, conditioning, f"{name} running {key}")
    return errs


def run_parity64(name, fn, params, to_inputs, to_outputs, depth, width, conditioning=1.0):
    """:func:`run_parity` in float64 on both sides: ``fn(train, params, *inputs)`` with the
    parameters cast to float64, against the release's float64 run of the same weights and
    inputs (``y64``/``g64``). Used where float32 input gradients meet leaky-ReLU kinks."""
    e = _entry(name)
    with jax.enable_x64(True):
        p64 = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64), params)
        xs = [jnp.asarray(a, jnp.float64) for a in to_inputs(_seq(e["x"]))]
        ws = [jnp.asarray(w, jnp.float64) for w in to_outputs(_seq(e["w"]))]
        modes = tuple(e["meta"]["modes"])

        def loss(train, *args):
            outs, _ = fn(train, p64, *args)
            return sum(jnp.sum(o * w) for o, w in zip(outs, ws)), outs

        def all_modes(*args):
            return [jax.grad(functools.partial(loss, mode == "train"), argnums=tuple(range(len(xs))),
                             has_aux=True)(*args) for mode in modes]

        results = jax.jit(all_modes, compiler_options=FAST_COMPILE)(*xs)
        for mode, (grads, outs) in zip(modes, results):
            tag = ("" if mode == "train" else "e") + "64"
            want_y, want_g = to_outputs(_seq(e["y" + tag])), to_inputs(_seq(e["g" + tag]))
            assert all(np.asarray(o).dtype == np.float64 for o in outs)
            for i, (o, w) in enumerate(zip(outs, want_y)):
                compare(o, w, depth, width, conditioning, f"{name} float64 {mode} output {i}", float64=True)
            for i, g in enumerate(grads):
                compare(g, want_g[i], depth + 1, width, conditioning, f"{name} float64 {mode} input gradient {i}",
                        float64=True)


def _stats_map(cls):
    """Release running-stat name of every stats leaf (``a.b.mean``) of ``cls``'s tree."""
    return {".".join(path): name for name, kind, path, _ in release.MODULES[cls] if kind == "s"}


@functools.lru_cache(maxsize=1)
def _fixture_script():
    """``scripts/release/make_fixture.py`` as a module (numpy only here: its ``seeded_state``)."""
    import importlib.util
    path = os.path.join(os.path.dirname(__file__), "..", "scripts", "release", "make_fixture.py")
    spec = importlib.util.spec_from_file_location("release_make_fixture", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _state_dict(name):
    """The release module's initial state dict: stored (``p``), or drawn again from the seed
    and the list the fixture records for its two large modules (``seeded_state``)."""
    e = _entry(name)
    if "seeded" in e["meta"]:
        seeded = e["meta"]["seeded"]
        return _fixture_script().seeded_state(seeded["spec"], seeded["seed"])
    return e["p"]


def _convert(name, cls):
    return release.from_release(_state_dict(name), cls)


# ----------------------------------------------------------------------------- VN layers
def test_vn_linear():
    p, _ = _convert("vn_linear", "VNLinear")
    run_parity("vn_linear", lambda train, x: ([vn.linear_apply(p, x)], None),
               lambda xs: [vn_layout(xs[0])], lambda ys: [vn_layout(ys[0])], depth=1, width=5)


@pytest.mark.parametrize("name", ["vn_leaky_relu", "vn_leaky_relu_shared"])
def test_vn_leaky_relu(name):
    p, _ = _convert(name, "VNLeakyReLU")
    run_parity(name, lambda train, x: ([vn.leaky_relu_apply(p, x, eps=release.RELEASE_EPS)], None),
               lambda xs: [vn_layout(xs[0])], lambda ys: [vn_layout(ys[0])], depth=3, width=5)


@pytest.mark.parametrize("dim", [3, 4, 5])
def test_vn_batchnorm(dim):
    name = f"vn_batchnorm{dim}"
    p, s = _convert(name, "VNBatchNorm")
    e = _entry(name)
    fn = lambda train, x: (lambda o: ([o[0]], o[1]))(
        batch_norm.vn_apply(p, s, x, train, norm_eps=release.RELEASE_EPS))
    run_parity(name, fn, lambda xs: [vn_layout(xs[0])], lambda ys: [vn_layout(ys[0])], depth=3, width=6,
               conditioning=_bn_conditioning(s), stats_map=_stats_map("VNBatchNorm"))


@pytest.mark.parametrize("name", ["vn_linear_leaky_relu5", "vn_linear_leaky_relu4_shared", "vn_linear_leaky_relu3"])
def test_vn_linear_leaky_relu(name):
    p, s = _convert(name, "VNLinearLeakyReLU")
    fn = lambda train, x: (lambda o: ([o[0]], o[1]))(release.block_apply(p, s, x, train))
    run_parity(name, fn, lambda xs: [vn_layout(xs[0])], lambda ys: [vn_layout(ys[0])], depth=6,
               width=_entry(name)["meta"]["c_in"], conditioning=_bn_conditioning(s),
               stats_map=_stats_map("VNLinearLeakyReLU"))


# ----------------------------------------------------------------------------- pooling, kNN, edge features
def test_vn_max_pool():
    p, _ = _convert("vn_max_pool", "VNMaxPool")
    run_parity("vn_max_pool", lambda train, x: ([vn.max_pool_apply(p, x, axis=1)], None),
               lambda xs: [vn_layout(xs[0])], lambda ys: [vn_layout(ys[0])], depth=2, width=5)


def test_vn_mean_pool():
    run_parity("vn_mean_pool", lambda train, x: ([vn.mean_pool(x, axis=1)], None),
               lambda xs: [vn_layout(xs[0])], lambda ys: [vn_layout(ys[0])], depth=1, width=32)


@pytest.mark.parametrize("c", [1, 3])
def test_knn_edge_features(c):
    """``graph.knn`` (on the points, or ``knn_vectors`` on vector features flattened as the
    release flattens them) picks the release's neighbours in the release's order, and
    ``graph.edge_features`` is its ``get_graph_feature``."""
    name = f"graph_feature{c}"
    e = _entry(name)
    k = e["meta"]["k"]
    idx_release = e["ye"]["0"]
    x = jnp.asarray(vn_layout(e["x"]["0"]))                                    # B x N x C x 3
    idx = jax.vmap(functools.partial(graph.knn_vectors, k=k))(x)
    np.testing.assert_array_equal(np.asarray(idx), idx_release)

    def fn(train, x):
        return [idx.astype(jnp.float32), jax.vmap(graph.edge_features)(x, idx)], None

    # a point's gradient sums its 2 k edge entries as centre and those where it is a neighbour
    run_parity(name, fn, lambda xs: [vn_layout(xs[0])], lambda ys: [np.asarray(ys[0], np.float32), vn_layout(ys[1])],
               depth=1, width=2 * k)


# ----------------------------------------------------------------------------- invariant layer, encoder
def test_vn_std_feature():
    p, s = _convert("vn_std_feature", "VNStdFeature")

    def fn(train, pr, x):
        inv, frame, new = release.std_feature_apply(pr[0], pr[1], x, train)
        return [inv, jnp.swapaxes(frame, -1, -2)], new

    io = (lambda xs: [vn_layout(xs[0])], lambda ys: [vn_layout(ys[0]), ys[1]])
    kw = dict(depth=14, width=16, conditioning=_bn_conditioning(s))
    run_parity("vn_std_feature", lambda train, x: fn(train, (p, s), x), *io, stats_map=_stats_map("VNStdFeature"), **kw)


def _dgcnn_io():
    to_inputs = lambda xs: [np.transpose(xs[0], (0, 2, 1))]                    # [B, 3, N] -> [B, N, 3]
    to_outputs = lambda ys: [ys[0], ys[1]]                                      # F [B, f, 3], G [B, f, f]
    return to_inputs, to_outputs


def test_vn_dgcnn():
    """The release's VN_DGCNN (batch norm in train and eval mode) from this project's layers."""
    p, s = _convert("vn_dgcnn", "VN_DGCNN")
    k = _entry("vn_dgcnn")["meta"]["k"]

    def fn(train, pr, pts):
        F, G, _, new = release.vn_dgcnn_apply(pr[0], pr[1], pts, k, train)
        return [F, G], new

    kw = dict(depth=40, width=63, conditioning=_bn_conditioning(s))
    # float32: outputs and running statistics; the input gradient in float64 (module docstring)
    run_parity("vn_dgcnn", lambda train, pts: fn(train, (p, s), pts), *_dgcnn_io(), grad_inputs=(),
               stats_map=_stats_map("VN_DGCNN"), **kw)
    run_parity64("vn_dgcnn", fn, (p, s), *_dgcnn_io(), **dict(kw, conditioning=_bn_conditioning(s, p)))


def test_vn_dgcnn_is_this_projects_encoder(monkeypatch):
    """With the batch norms removed from the release's VN_DGCNN (``nn.Identity``), this
    project's own ``vn_encoder_apply`` (``norm="none"``, ``head_norm="none"``, the release's
    epsilon through :data:`jax_assembly.vn.EPS`) is the same function, outputs and gradient,
    and ``G = dense_G(g_proj, inv)`` is the release's ``linear0`` of the invariant feature."""
    e = _entry("vn_dgcnn_no_bn")
    p, _ = _convert("vn_dgcnn_no_bn", "VN_DGCNN")
    feat, k = e["meta"]["feat_dim"], e["meta"]["k"]
    cfg = ModelConfig(encoder="vn", k=k, edge_channels=21, feat_dim=feat, norm="none", head_norm="none")
    ref = jax.eval_shape(lambda: init_params(jax.random.PRNGKey(0), cfg))["gen"]   # shapes only
    assert jax.tree_util.tree_structure(ref["encoder"]) == jax.tree_util.tree_structure(p["encoder"])
    assert jax.tree_util.tree_structure(ref["g_proj"]) == jax.tree_util.tree_structure(p["g_proj"])
    for key in ("encoder", "g_proj"):
        assert [a.shape for a in jax.tree_util.tree_leaves(ref[key])] == \
            [b.shape for b in jax.tree_util.tree_leaves(p[key])], key
    monkeypatch.setattr(vn, "EPS", release.RELEASE_EPS)

    def fn(train, pr, pts):
        F, inv = jax.vmap(lambda x: vn_encoder_apply(pr["encoder"], x, cfg))(pts)
        return [F, dense_G(pr["g_proj"], inv)], None

    run_parity("vn_dgcnn_no_bn", lambda train, pts: fn(train, p, pts), *_dgcnn_io(), depth=40, width=63, grad_inputs=())
    run_parity64("vn_dgcnn_no_bn", fn, p, *_dgcnn_io(), depth=40, width=63)


def test_vn_dgcnn_with_batch_norm_is_this_projects_encoder(monkeypatch):
    """The release's VN_DGCNN with its batch norms, against this project's encoder with
    ``model.norm="batch"`` (the model's own path, :mod:`jax_assembly.model.norm_state`, in its
    channels-last layout): ``F`` and the six per-point layers' running averages in train mode
    (statistics of the batch), ``F`` in eval mode (the running averages). The std-feature head
    keeps ``model.head_norm`` here, so ``G`` is not compared."""
    from jax_assembly.model.norm_state import encode_parts_batch_norm
    e = _entry("vn_dgcnn")
    p, s = _convert("vn_dgcnn", "VN_DGCNN")
    cfg = ModelConfig(encoder="vn", k=e["meta"]["k"], edge_channels=21, feat_dim=e["meta"]["feat_dim"], norm="batch")
    monkeypatch.setattr(vn, "EPS", release.RELEASE_EPS)

    def fn(train, pts):
        F, _, new = encode_parts_batch_norm(p["encoder"], s, pts, jnp.ones(pts.shape[:1], bool), cfg, train)
        return [F], new

    run_parity("vn_dgcnn", fn, *_dgcnn_io(), grad_inputs=(), stats_map=_stats_map("VN_DGCNN"), depth=40, width=63,
               conditioning=_bn_conditioning(s))


# ----------------------------------------------------------------------------- heads
def test_ori_regressor():
    """Ori_Regressor from the MLP pose head's parameter tree (the converted weights have its
    structure), with batch norm where this project's head has LayerNorm."""
    e = _entry("ori_regressor")
    p, s = _convert("ori_regressor", "Ori_Regressor")
    f = 2 * e["meta"]["pc_feat_dim"]
    ref = jax.eval_shape(lambda: MLPPoseHead((512, 256), 128).init(jax.random.PRNGKey(0), jnp.zeros((f, 3))))["params"]
    assert jax.tree_util.tree_structure(ref) == jax.tree_util.tree_structure(p)
    assert all(a.shape == b.shape for a, b in zip(jax.tree_util.tree_leaves(ref), jax.tree_util.tree_leaves(p)))

    def fn(train, F):
        r6, t, new = release.ori_regressor_apply(p, s, F, train)
        return [r6, t], new

    run_parity("ori_regressor", fn, lambda xs: xs, lambda ys: ys, depth=12, width=512,
               conditioning=_bn_conditioning(s), stats_map=_stats_map("Ori_Regressor"))


def test_mlp_decoder():
    e = _entry("mlp_decoder")
    p, s = _convert("mlp_decoder", "MLPDecoder")

    def fn(train, G):
        pts, new = release.mlp_decoder_apply(p, s, G, e["meta"]["num_points"], train)
        return [pts], new

    run_parity("mlp_decoder", fn, lambda xs: xs, lambda ys: ys, depth=6, width=32,
               conditioning=_bn_conditioning(s), stats_map=_stats_map("MLPDecoder"))


def test_vn_regressor():
    """VN_Regressor (``regressor='vnn'``, 512 channels in, 2.4 M weights drawn from the
    fixture's seed): the rotation's two vectors and the translation, train and eval mode (the
    std feature's batch norms) in float32, the input gradient in float64 (leaky-ReLU kinks)."""
    p, s = _convert("vn_regressor", "VN_Regressor")
    assert p["fc0"]["w"].shape == (1024, 512) and p["trans"]["kernel"].shape == (1536, 3)

    def fn(train, pr, F):
        r6, t, new = release.vn_regressor_apply(pr[0], pr[1], F, train)
        return [r6, t], new

    io = (lambda xs: xs, lambda ys: ys)
    kw = dict(depth=24, width=1536, conditioning=_bn_conditioning(s))
    run_parity("vn_regressor", lambda train, F: fn(train, (p, s), F), *io, grad_inputs=(),
               stats_map=_stats_map("VN_Regressor"), **kw)
    run_parity64("vn_regressor", fn, (p, s), *io, **dict(kw, conditioning=_bn_conditioning(s, p)))


def test_vn_regressor_is_equivariant():
    """The ported VN_Regressor on the fixture's weights, under Haar-random rotations of its input:
    its two rotation vectors turn with the input, its translation does not (eval mode, and train
    mode, whose batch statistics are of invariant norms)."""
    from jax_assembly.testing import assert_equivariant, assert_invariant
    p, s = _convert("vn_regressor", "VN_Regressor")
    F = jnp.asarray(_entry("vn_regressor")["x"]["0"])
    for train in (False, True):
        out = lambda x: release.vn_regressor_apply(p, s, x, train)
        scale = float(jnp.max(jnp.abs(out(F)[0]))), float(jnp.max(jnp.abs(out(F)[1])))
        assert_equivariant(lambda x: out(x)[0], F, jax.random.PRNGKey(3),
                           atol=float32_atol(scale[0], depth=24, width=1536, conditioning=_bn_conditioning(s)))
        assert_invariant(lambda x: out(x)[1], F, jax.random.PRNGKey(4),
                         atol=float32_atol(scale[1], depth=24, width=1536, conditioning=_bn_conditioning(s)))


def test_discriminator():
    """The release's Discriminator (DGCNN_cls + tanh, k = 20, 0.46 M weights drawn from the
    fixture's seed; its dropout off in the fixture's train mode): the score, train mode (batch
    statistics over clouds, points and neighbours; the running averages) and eval mode, in
    float32, the input gradient in float64 (max pooling and LeakyReLU kinks)."""
    e = _entry("discriminator")
    p, s = _convert("discriminator", "Discriminator")
    k = e["meta"]["k"]

    def fn(train, pr, pts):
        score, new = release.discriminator_apply(pr[0], pr[1], pts, train, k=k)
        return [score], new

    io = (lambda xs: [np.transpose(xs[0], (0, 2, 1))], lambda ys: ys)
    kw = dict(depth=24, width=512, conditioning=_bn_conditioning(s))
    run_parity("discriminator", lambda train, pts: fn(train, (p, s), pts), *io, grad_inputs=(),
               stats_map=_stats_map("Discriminator"), **kw)
    run_parity64("discriminator", fn, (p, s), *io, **dict(kw, conditioning=_bn_conditioning(s, p)))


@pytest.mark.parametrize("rot_loss", ["geo", "L1"])
def test_pose_losses(rot_loss):
    """The release's 6D rotation (rows) and its trained losses (per-object means)."""
    name = f"pose_losses_{rot_loss}"

    def fn(train, r6, t, R_gt, t_gt, valid):
        R = release.release_rotation(r6)
        rot, trans, total = release.pose_losses(R, t, R_gt, t_gt, valid > 0, rot_loss)
        return [R, rot, trans, total], None

    run_parity(name, fn, lambda xs: xs, lambda ys: ys, depth=6, width=9, grad_inputs=(0, 1, 2, 3))


def test_project_pose_losses_are_the_releases_at_equal_part_counts():
    """``losses.rotation_loss + losses.translation_loss`` (means over all valid parts) is the
    release's total (per-object means, then over objects) when every object has as many valid
    parts, as on the probe (two each); with unequal counts it weights objects by their parts."""
    from jax_assembly import losses
    rng = np.random.default_rng(3)
    R, R_gt = (geometry.random_rotation(k, (3, 4)) for k in jax.random.split(jax.random.PRNGKey(3), 2))
    t, t_gt = (jnp.asarray(rng.normal(size=(3, 4, 3)), jnp.float32) for _ in range(2))
    ours = lambda m: float(losses.rotation_loss(R, R_gt, m) + losses.translation_loss(t, t_gt, m))
    theirs = lambda m: float(release.pose_losses(R, t, R_gt, t_gt, m)[2])
    equal = jnp.asarray([[1, 1, 0, 0], [0, 1, 1, 0], [1, 0, 0, 1]], bool)
    assert abs(ours(equal) - theirs(equal)) <= 1e-5 * abs(theirs(equal))
    unequal = jnp.asarray([[1, 1, 1, 1], [0, 1, 0, 0], [1, 0, 0, 1]], bool)
    assert abs(ours(unequal) - theirs(unequal)) > 1e-3


def test_converter_round_trip():
    """``to_release(from_release(sd))`` gives back every array of every converted module."""
    for name, cls in (("vn_dgcnn", "VN_DGCNN"), ("ori_regressor", "Ori_Regressor"), ("mlp_decoder", "MLPDecoder"),
                      ("vn_std_feature", "VNStdFeature"), ("vn_batchnorm4", "VNBatchNorm"),
                      ("vn_linear_leaky_relu5", "VNLinearLeakyReLU"), ("vn_linear", "VNLinear"),
                      ("vn_leaky_relu", "VNLeakyReLU"), ("vn_max_pool", "VNMaxPool"),
                      ("vn_regressor", "VN_Regressor"), ("discriminator", "Discriminator")):
        sd = _state_dict(name)
        back = release.to_release(*release.from_release(sd, cls), cls)
        aliases = {key for key in back for alias in release.ALIASES.get(cls, {}) if key.startswith(alias)}
        counts = {key for key in back if key.endswith("num_batches_tracked")}
        assert set(back) - aliases - (counts if "seeded" in _entry(name)["meta"] else set()) == set(sd), name
        for key in sd:
            np.testing.assert_array_equal(back[key], np.asarray(sd[key], back[key].dtype), err_msg=f"{name} {key}")
    # the Discriminator's batch norms under their second names (DGCNN_cls registers each twice)
    back = release.to_release(*_convert("discriminator", "Discriminator"), "Discriminator")
    assert back["dgcnn.conv1.0.weight"].shape == (64, 6, 1, 1) and back["dgcnn.conv5.0.weight"].shape == (128, 512, 1)
    np.testing.assert_array_equal(back["dgcnn.conv3.1.running_var"], back["dgcnn.bn3.running_var"])
    bad = dict(back, **{"dgcnn.conv2.1.weight": back["dgcnn.bn2.weight"] + 1.0})
    with pytest.raises(ValueError, match="differs"):
        release.from_release(bad, "Discriminator")
    sd = {"encoder." + k: v for k, v in _entry("vn_dgcnn")["p"].items()}
    p, _ = release.from_release(sd, "VN_DGCNN", prefix="encoder.")
    np.testing.assert_array_equal(p["g_proj"]["w"], sd["encoder.linear0.weight"])
    with pytest.raises(KeyError, match="no converter"):
        release.from_release(sd, "VN_Regressor_6d")


# ----------------------------------------------------------------------------- the checks can fail
def _broken_leaky(slope=0.2, transpose=False, eps=release.RELEASE_EPS):
    p, _ = _convert("vn_leaky_relu", "VNLeakyReLU")
    p = {"dir": p["dir"].T} if transpose else p
    return ("vn_leaky_relu", lambda train, x: ([vn.leaky_relu_apply(p, x, negative_slope=slope, eps=eps)], None),
            lambda xs: [vn_layout(xs[0])], lambda ys: [vn_layout(ys[0])], dict(depth=3, width=5))


def _broken_bn(per_sample=False, always_train=False):
    p, s = _convert("vn_batchnorm4", "VNBatchNorm")

    def fn(train, x):
        if per_sample:   # this project's stateless standardising norm: statistics of each part alone
            return [jax.vmap(lambda v: vn.norm_apply(p, v, "instance", eps=batch_norm.EPS))(x)], None
        out, new = batch_norm.vn_apply(p, s, x, train or always_train, norm_eps=release.RELEASE_EPS)
        return [out], None

    return ("vn_batchnorm4", fn, lambda xs: [vn_layout(xs[0])], lambda ys: [vn_layout(ys[0])],
            dict(depth=3, width=6, conditioning=_bn_conditioning(s), modes=("train",) if per_sample else ("eval",)))


def _broken_edges(no_difference=False, drop_self=False):
    e = _entry("graph_feature3")
    k = e["meta"]["k"]

    def fn(train, x):
        if drop_self:
            idx = jax.vmap(functools.partial(graph.knn_vectors, k=k + 1))(x)[..., 1:]
        else:
            idx = jax.vmap(functools.partial(graph.knn_vectors, k=k))(x)
        f = jax.vmap(graph.edge_features)(x, idx)
        if no_difference:
            f = f.at[..., :3, :].set(jax.vmap(graph.gather_neighbors)(x, idx))
        return [idx.astype(jnp.float32), f], None

    return ("graph_feature3", fn, lambda xs: [vn_layout(xs[0])],
            lambda ys: [np.asarray(ys[0], np.float32), vn_layout(ys[1])], dict(depth=1, width=2))


def _broken_rotation():

    def fn(train, r6, t, R_gt, t_gt, valid):
        R = geometry.rotation_6d_to_matrix(r6.reshape(r6.shape[:-2] + (6,)))   # columns, not the release's rows
        rot, trans, total = release.pose_losses(R, t, R_gt, t_gt, valid > 0, "geo")
        return [R, rot, trans, total], None

    return ("pose_losses_geo", fn, lambda xs: xs, lambda ys: ys, dict(depth=6, width=9, grad_inputs=(0, 1, 2, 3)))


def _broken_discriminator_edges():
    """The Discriminator's edge feature as DGCNN usually has it, ``[x_j - x_i, x_i]``, instead of the
    release's ``[x_j, x_i]``: the neighbour half of each 1x1 convolution sees ``x_j - x_i``."""
    p, s = _convert("discriminator", "Discriminator")
    gather = graph.gather_neighbors

    def fn(train, pts):
        graph.gather_neighbors = lambda y, idx: gather(y, idx) - y[:, None, :]
        try:
            score, new = release.discriminator_apply(p, s, pts, train)
        finally:
            graph.gather_neighbors = gather
        return [score], None

    return ("discriminator", fn, lambda xs: [np.transpose(xs[0], (0, 2, 1))], lambda ys: ys,
            dict(depth=24, width=512, conditioning=_bn_conditioning(s), grad_inputs=()))


def _broken_vn_regressor_flatten():
    """VN_Regressor's translation from the invariant features flattened coordinate-major
    (``[B, 3, C]``) instead of the release's ``[B, C, 3]``."""
    p, s = _convert("vn_regressor", "VN_Regressor")

    def fn(train, F):
        r6, _, _ = release.vn_regressor_apply(p, s, F, train)
        f = F
        for i in (0, 1):
            f = vn.leaky_relu_apply(p[f"relu{i}"], vn.linear_apply(p[f"fc{i}"], f), eps=release.RELEASE_EPS)
        inv, _, _ = release.std_feature_apply(p["std"], s["std"], f, train)
        t = jnp.swapaxes(inv, -1, -2).reshape(inv.shape[0], -1) @ p["trans"]["kernel"] + p["trans"]["bias"]
        return [r6, t], None

    return ("vn_regressor", fn, lambda xs: xs, lambda ys: ys,
            dict(depth=24, width=1536, conditioning=_bn_conditioning(s), grad_inputs=()))


BROKEN = {
    "leaky ReLU slope 0.25": lambda: _broken_leaky(slope=0.25),
    "leaky ReLU direction map transposed": lambda: _broken_leaky(transpose=True),
    "leaky ReLU eps 1e-6 (this project's vn.EPS) instead of 1e-9": lambda: _broken_leaky(eps=1e-6),
    "batch norm with per-part statistics (vn.norm_apply 'instance')": lambda: _broken_bn(per_sample=True),
    "batch norm in eval mode with batch statistics": lambda: _broken_bn(always_train=True),
    "edge feature [x_j, x_i] instead of [x_j - x_i, x_i]": lambda: _broken_edges(no_difference=True),
    "kNN without the point itself": lambda: _broken_edges(drop_self=True),
    "6D rotation with the vectors as columns": _broken_rotation,
    "discriminator edge feature [x_j - x_i, x_i] instead of [x_j, x_i]": _broken_discriminator_edges,
    "VN_Regressor translation features flattened [B, 3, C] instead of [B, C, 3]": _broken_vn_regressor_flatten,
}


@pytest.mark.parametrize("broken", sorted(BROKEN))
def test_parity_fails_on_a_broken_layer(broken):
    name, fn, to_inputs, to_outputs, kw = BROKEN[broken]()
    with pytest.raises(AssertionError):
        run_parity(name, fn, to_inputs, to_outputs, **kw)
