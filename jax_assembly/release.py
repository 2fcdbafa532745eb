"""The public release's networks in this project: its weights in this project's parameter
layout, and its forward passes built from this project's layers.

Converter (numpy only, no torch)
--------------------------------
:func:`from_release` turns a release state dict (``{name: array}``, e.g. ``{k: v.numpy() for
k, v in module.state_dict().items()}``) of one release module into ``(params, stats)``:
``params`` in the layout this project's layers read (:mod:`jax_assembly.vn`, the VN-DGCNN of
:mod:`jax_assembly.model.encoder`, the MLP pose head of :mod:`jax_assembly.model.heads`), and
``stats`` the batch-norm running averages in the same tree shape as the norm layers (see
:mod:`jax_assembly.batch_norm`). :func:`to_release` is the inverse. One table per release
module class (:data:`MODULES`: the VN layers, VN_DGCNN, Ori_Regressor, VN_Regressor,
MLPDecoder and the Discriminator) drives both. A release model's VN_DGCNN (``encoder.*``) and
Ori_Regressor (``pose_predictor.*``) load with ``prefix="encoder."`` and so on; the VN_DGCNN
gives ``{"encoder": ..., "g_proj": ...}``, the parameters ``init_params(...)["gen"]`` holds
under those names for ``encoder="vn"``.

Release-structured forward passes
---------------------------------
``*_apply`` below run the release's modules as the release composes them, with batch norm
(:mod:`jax_assembly.batch_norm`; ``train=True``: statistics of the batch of parts, ``False``:
the running averages) and the release's epsilon (:data:`RELEASE_EPS`), from this project's
own layers (``vn.linear_apply``, ``vn.directional_leaky_relu``, ``graph.knn``,
``graph.edge_linear``, ``vn.mean_pool``, ``correlation.dense_G``). Inputs are batches of parts
in this project's layout: points ``[B, N, 3]``, vector features ``[B, ..., C, 3]``.
``tests/test_release_parity.py`` compares them, and this project's own encoder, with the
release (the fixture of ``scripts/release/make_fixture.py``); docs/research/release-parity.md
lists what is covered and where this project differs.

Training step
-------------
:func:`vnn_loss` is the release's training loss (``VNNModel._loss_function`` with the weights
and the mean over objects of ``BaseModel.loss_function``): VN_DGCNN on every part, Ori_Regressor
on its ``F``, the 6D rotation of :func:`release_rotation`, :func:`pose_losses`, batch norm in
train mode over the valid parts. :func:`from_release_vnn` converts a whole ``VNNModel`` state
dict (``encoder.*``, ``pose_predictor.*``), and :func:`vnn_train_step` is one optimiser step
(the release trains with ``torch.optim.Adam``; pass ``optax.adam`` with its hyper-parameters).
``scripts/release/same_curve.py`` runs 50 such steps beside the release's own
(docs/results/release/same_curve.json); ``tests/test_release_curve.py`` reruns the first ones.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax

from . import batch_norm, geometry, graph, vn
from .model.correlation import dense_G

__all__ = ["RELEASE_EPS", "MODULES", "from_release", "to_release", "block_apply", "edge_block_apply",
           "std_feature_apply", "vn_dgcnn_apply", "ori_regressor_apply", "mlp_decoder_apply", "vn_regressor_apply",
           "discriminator_apply", "ALIASES", "release_rotation",
           "pose_losses", "VNN_PARTS", "from_release_vnn", "to_release_vnn", "vnn_loss", "vnn_train_step"]

RELEASE_EPS = 1e-9
"""``EPS`` of the release's ``vn_layers.py``: added to ``|d|^2`` in its leaky ReLU and to the
vector norms in its batch norm (this project's :data:`jax_assembly.vn.EPS` is 1e-6)."""
SLOPE = 0.2


# ----------------------------------------------------------------------------- tables
# Each entry: (release name, "p" | "s" (params or running statistics), path in the tree, transpose).
def _bn(rel, ppath, spath):
    """A batch norm: its affine map at ``ppath`` (``gamma``, ``beta``), its running stats at ``spath``."""
    return [(rel + "weight", "p", ppath + ("gamma",), False), (rel + "bias", "p", ppath + ("beta",), False),
            (rel + "running_mean", "s", spath + ("mean",), False), (rel + "running_var", "s", spath + ("var",), False)]


def _vn_block(rel, path):
    """VNLinearLeakyReLU -> vn.block_init's ``{"lin", "dir", "norm"}``; its running stats at ``path``."""
    return [(rel + "map_to_feat.weight", "p", path + ("lin", "w"), False),
            (rel + "map_to_dir.weight", "p", path + ("dir", "w"), False)] + _bn(rel + "batchnorm.bn.", path + ("norm",), path)


def _std(rel, path):
    return _vn_block(rel + "vn1.", path + ("b1",)) + _vn_block(rel + "vn2.", path + ("b2",)) + [
        (rel + "vn_lin.weight", "p", path + ("frame", "w"), False)]


def _dense(rel, path):
    return [(rel + "weight", "p", path + ("kernel",), True), (rel + "bias", "p", path + ("bias",), False)]


def _mlp_bn(rel, path):
    """``nn.BatchNorm1d`` of an MLP -> a Flax LayerNorm's ``{"scale", "bias"}`` (its stats at ``path``)."""
    return [(rel + "weight", "p", path + ("scale",), False), (rel + "bias", "p", path + ("bias",), False),
            (rel + "running_mean", "s", path + ("mean",), False), (rel + "running_var", "s", path + ("var",), False)]


def _vn_dgcnn():
    e = ("encoder",)
    entries = []
    for i in range(1, 7):
        entries += _vn_block(f"conv{i}.", e + (f"conv{i}",))
    entries += _std("VnInv.", e + ("std",))
    entries += [("linear0.weight", "p", ("g_proj", "w"), False), ("linear0.bias", "p", ("g_proj", "b"), False)]
    return entries


def _ori_regressor():
    """Ori_Regressor -> the MLP pose head's tree (``MLPPoseHead((512, 256), 128)``)."""
    return (_dense("fc_layers.0.", ("Dense_0",)) + _mlp_bn("fc_layers.1.", ("LayerNorm_0",))
            + _dense("fc_layers.3.", ("Dense_1",)) + _mlp_bn("fc_layers.4.", ("LayerNorm_1",))
            + [e for head in ("rot", "trans") for e in
               _dense(f"{head}_head.0.", (head, "Dense_0")) + _mlp_bn(f"{head}_head.1.", (head, "LayerNorm_0"))
               + _dense(f"{head}_head.3.", (head, "Dense_1"))])


def _vn_regressor():
    """VN_Regressor (``regressor='vnn'``): two VNLinear + VNLeakyReLU pairs (``fc0``/``relu0``,
    ``fc1``/``relu1``), the rotation's VNLinear (``rot``), a VNStdFeature (``std``) and the
    translation's Linear on its invariant features (``trans``). A release-structured tree of its
    own: this project's VN head (:func:`jax_assembly.model.heads.vn_head_init`) takes each
    nonlinearity's direction from the block's input and normalises, the release's from the
    linear map's output, without a norm."""
    return ([("fc_layers.0.map_to_feat.weight", "p", ("fc0", "w"), False),
             ("fc_layers.1.map_to_dir.weight", "p", ("relu0", "dir"), False),
             ("fc_layers.2.map_to_feat.weight", "p", ("fc1", "w"), False),
             ("fc_layers.3.map_to_dir.weight", "p", ("relu1", "dir"), False),
             ("rot_head.map_to_feat.weight", "p", ("rot", "w"), False)]
            + _std("VnInv.", ("std",)) + _dense("trans_head.", ("trans",)))


def _discriminator():
    """Discriminator: the release's ``DGCNN_cls(output_channels=1)`` (``dgcnn.*``) and a tanh.
    Its 1x1 convolutions become ``{"w": [out, in]}``, its batch norms ``bn1``..``bn7``, its
    linear layers Dense trees (``linear1`` without a bias)."""
    entries = []
    for i in range(1, 6):
        entries.append((f"dgcnn.conv{i}.0.weight", "p", (f"conv{i}", "w"), "conv2d" if i < 5 else "conv1d"))
    for i in range(1, 8):
        entries += _bn(f"dgcnn.bn{i}.", (f"bn{i}",), (f"bn{i}",))
    entries.append(("dgcnn.linear1.weight", "p", ("linear1", "kernel"), True))
    for i in range(2, 6):
        entries += _dense(f"dgcnn.linear{i}.", (f"linear{i}",))
    return entries


MODULES = {
    "VNLinear": [("map_to_feat.weight", "p", ("w",), False)],
    "VNLeakyReLU": [("map_to_dir.weight", "p", ("dir",), False)],
    "VNMaxPool": [("map_to_dir.weight", "p", ("dir",), False)],
    "VNBatchNorm": _bn("bn.", (), ()),
    "VNLinearLeakyReLU": _vn_block("", ()),
    "VNStdFeature": _std("", ()),
    "VN_DGCNN": _vn_dgcnn(),
    "Ori_Regressor": _ori_regressor(),
    "MLPDecoder": _dense("fc_layers.0.", ("Dense_0",)) + _mlp_bn("fc_layers.1.", ("BatchNorm_0",))
                  + _dense("fc_layers.3.", ("Dense_1",)),
    "VN_Regressor": _vn_regressor(),
    "Discriminator": _discriminator(),
}
"""Per release module class: ``(release name, "p" | "s", tree path, layout)`` for every array;
the layout is ``False`` (as stored), ``True`` (transposed: a Linear's ``[out, in]`` weight as a
Dense kernel) or ``"conv2d"`` / ``"conv1d"`` (a 1x1 convolution's ``[out, in, 1(, 1)]`` weight
as ``[out, in]``)."""

ALIASES = {"Discriminator": {f"dgcnn.conv{i}.1.": f"dgcnn.bn{i}." for i in range(1, 6)}}
"""Second names of the same tensors in a release state dict: ``DGCNN_cls`` registers each of
its batch norms ``bn1``..``bn5`` twice (as an attribute and inside ``conv1``..``conv5``), and
``state_dict()`` lists both. :func:`from_release` checks that the two agree, :func:`to_release`
writes both (``load_state_dict`` wants every name)."""

_IDENTITY = {"gamma": 1.0, "beta": 0.0, "scale": 1.0, "bias": 0.0, "mean": 0.0, "var": 1.0}


def _set(tree, path, value):
    for key in path[:-1]:
        tree = tree.setdefault(key, {})
    tree[path[-1]] = value


def _get(tree, path):
    for key in path:
        tree = tree[key]
    return tree


def from_release(state_dict, cls, prefix=""):
    """``(params, stats)`` of the release module ``cls`` (a key of :data:`MODULES`) from its state
    dict (``prefix`` + the module's own names). Arrays become float32 numpy arrays (``jnp.asarray``
    them, or pass them to jitted functions as they are). A module whose batch norms were removed
    (no ``*.bn.*`` / norm entries) gets identity norm parameters and running statistics (mean 0,
    variance 1), which is what this project's stateless norm layers expect to find."""
    if cls not in MODULES:
        raise KeyError(f"no converter for release module {cls!r}; known: {sorted(MODULES)}")
    trees = {"p": {}, "s": {}}
    missing = []
    for name, kind, path, transpose in MODULES[cls]:
        key = prefix + name
        if key not in state_dict:
            if path[-1] in _IDENTITY and (".bn." in key or key.startswith("bn.")):
                missing.append((kind, path))
                continue
            raise KeyError(f"release state dict has no {key!r} (module {cls}, prefix {prefix!r})")
        a = np.asarray(state_dict[key], np.float32)
        for alias, target in ALIASES.get(cls, {}).items():
            other = prefix + alias + name[len(target):] if name.startswith(target) else None
            if other in state_dict and not np.array_equal(np.asarray(state_dict[other], np.float32), a):
                raise ValueError(f"release state dict: {other!r} differs from {key!r}, the same tensor in {cls}")
        _set(trees[kind], path, _from_layout(a, transpose))
    for kind, path in missing:   # identity norms, sized like the layer they normalise
        width = _norm_width(trees["p"], path[:-2] if kind == "p" else path[:-1])
        _set(trees[kind], path, np.full((width,), _IDENTITY[path[-1]], np.float32))
    return trees["p"], trees["s"]


def _from_layout(a, layout):
    if layout in ("conv2d", "conv1d"):
        return a.reshape(a.shape[:2])
    return np.ascontiguousarray(a.T) if layout else a


def _to_layout(a, layout):
    if layout == "conv2d":
        return a.reshape(a.shape + (1, 1))
    if layout == "conv1d":
        return a.reshape(a.shape + (1,))
    return np.ascontiguousarray(a.T) if layout else a


def _norm_width(params, block_path):
    """Channels normalised by the norm of the VN block at ``block_path``: its output width."""
    owner = _get(params, block_path)
    if "lin" in owner:
        return owner["lin"]["w"].shape[0]
    raise KeyError(f"cannot size the missing norm of {block_path}")


def to_release(params, stats, cls, prefix=""):
    """The inverse of :func:`from_release`: a release state dict ``{name: float32 array}``
    (batch norms also get ``num_batches_tracked = 0``), loadable with
    ``module.load_state_dict({k: torch.from_numpy(v) for k, v in sd.items()})``."""
    if cls not in MODULES:
        raise KeyError(f"no converter for release module {cls!r}; known: {sorted(MODULES)}")
    out = {}
    for name, kind, path, transpose in MODULES[cls]:
        a = np.asarray(_get(params if kind == "p" else stats, path), np.float32)
        out[prefix + name] = _to_layout(a, transpose)
        if name.endswith("running_var"):
            out[prefix + name[:-len("running_var")] + "num_batches_tracked"] = np.asarray(0, np.int64)
    for alias, target in ALIASES.get(cls, {}).items():
        for key in [k for k in out if k.startswith(prefix + target)]:
            out[prefix + alias + key[len(prefix + target):]] = out[key]
    return out


# ----------------------------------------------------------------------------- forward passes
def _vn_bn(params, stats, y, train, mask):
    return batch_norm.vn_apply(params, stats, y, train, mask, norm_eps=RELEASE_EPS)


def _leaky(y, d):
    return vn.directional_leaky_relu(y, d, SLOPE, -1, RELEASE_EPS)


def block_apply(params, stats, x_xCx3, train, mask=None):
    """VNLinearLeakyReLU: ``leaky(bn(W x), U x)`` with the batch norm's statistics over every
    leading axis of ``x`` (``[B, ..., C, 3]``) -> ``(out, new_stats)``."""
    y, s = _vn_bn(params["norm"], stats, vn.linear_apply(params["lin"], x_xCx3), train, mask)
    return _leaky(y, vn.linear_apply(params["dir"], x_xCx3)), s


def edge_block_apply(params, stats, x_BxNxCx3, idx_BxNxk, train, mask=None):
    """VNLinearLeakyReLU on the edge features ``[x_j - x_i, x_i]`` of the kNN graphs ``idx``,
    both maps applied before the gather (``graph.edge_linear``) -> ``([B, N, k, O, 3], new_stats)``."""
    edge = jax.vmap(graph.edge_linear, in_axes=(None, 0, 0))
    y, s = _vn_bn(params["norm"], stats, edge(params["lin"]["w"], x_BxNxCx3, idx_BxNxk), train, mask)
    return _leaky(y, edge(params["dir"]["w"], x_BxNxCx3, idx_BxNxk)), s


def std_feature_apply(params, stats, x_BxCx3, train, mask=None):
    """VNStdFeature (``normalize_frame=False``): ``(x Z^T [B, C, 3], Z [B, 3, 3], new_stats)``,
    the frame ``Z``'s rows its three vectors (the release returns ``Z^T``)."""
    z, s1 = block_apply(params["b1"], stats["b1"], x_BxCx3, train, mask)
    z, s2 = block_apply(params["b2"], stats["b2"], z, train, mask)
    frame = vn.linear_apply(params["frame"], z)
    return jnp.einsum("...cd,...kd->...ck", x_BxCx3, frame), frame, {"b1": s1, "b2": s2}


def vn_dgcnn_apply(params, stats, pts_BxNx3, k, train, mask_B=None):
    """VN_DGCNN on a batch of parts -> ``(F [B, f, 3], G [B, f, f], inv [B, f, 3], new_stats)``.

    ``params = {"encoder", "g_proj"}`` and ``stats = {"encoder"}`` as :func:`from_release` gives
    them (the parameter tree ``encoder="vn"`` uses); ``k`` is the release's ``n_knn``. ``mask_B`` keeps padded parts out
    of the batch statistics.
    """
    enc, stats = params["encoder"], stats["encoder"]
    knn = jax.vmap(functools.partial(graph.knn, k=k))
    knn_v = jax.vmap(functools.partial(graph.knn_vectors, k=k))
    new = {}
    e, new["conv1"] = edge_block_apply(enc["conv1"], stats["conv1"], pts_BxNx3[:, :, None, :], knn(pts_BxNx3),
                                       train, mask_B)
    h, new["conv2"] = block_apply(enc["conv2"], stats["conv2"], e, train, mask_B)
    x1 = jnp.mean(h, axis=2)                                                   # B x N x c x 3
    e, new["conv3"] = edge_block_apply(enc["conv3"], stats["conv3"], x1, knn_v(x1), train, mask_B)
    h, new["conv4"] = block_apply(enc["conv4"], stats["conv4"], e, train, mask_B)
    x2 = jnp.mean(h, axis=2)
    e, new["conv5"] = edge_block_apply(enc["conv5"], stats["conv5"], x2, knn_v(x2), train, mask_B)
    x3 = jnp.mean(e, axis=2)
    h, new["conv6"] = block_apply(enc["conv6"], stats["conv6"], jnp.concatenate([x1, x2, x3], axis=-2), train, mask_B)
    m = vn.mean_pool(h, axis=1)                                                # B x feat x 3
    F = jnp.concatenate([m, m], axis=-2)      # the mean over points of [h, mean(h)]
    inv, _, new["std"] = std_feature_apply(enc["std"], stats["std"], F, train, mask_B)
    return F, dense_G(params["g_proj"], inv), inv, {"encoder": new}


def _dense_apply(p, x):
    return x @ p["kernel"] + p["bias"]


def _mlp_bn_act(p_dense, p_norm, stats, x, train, mask):
    y, s = batch_norm.apply({"gamma": p_norm["scale"], "beta": p_norm["bias"]}, stats, _dense_apply(p_dense, x),
                            train, mask)
    return jax.nn.leaky_relu(y, SLOPE), s


def ori_regressor_apply(params, stats, F_Bxfx3, train, mask_B=None):
    """Ori_Regressor: ``(r6 [B, 2, 3], t [B, 3], new_stats)``. ``r6`` is the 6-vector scaled to
    unit length, its rows the two vectors the release orthonormalises
    (:func:`release_rotation`). ``params`` in the MLP pose head's layout (:func:`from_release`),
    with batch norm where that head has LayerNorm."""
    x = F_Bxfx3.reshape(F_Bxfx3.shape[0], -1)
    new = {"rot": {}, "trans": {}}
    h, new["LayerNorm_0"] = _mlp_bn_act(params["Dense_0"], params["LayerNorm_0"], stats["LayerNorm_0"], x, train, mask_B)
    h, new["LayerNorm_1"] = _mlp_bn_act(params["Dense_1"], params["LayerNorm_1"], stats["LayerNorm_1"], h, train, mask_B)
    out = {}
    for head in ("rot", "trans"):
        p, s = params[head], stats[head]
        z, new[head]["LayerNorm_0"] = _mlp_bn_act(p["Dense_0"], p["LayerNorm_0"], s["LayerNorm_0"], h, train, mask_B)
        out[head] = _dense_apply(p["Dense_1"], z)
    r6 = out["rot"] / jnp.maximum(jnp.linalg.norm(out["rot"], axis=-1, keepdims=True), 1e-12)
    return r6.reshape(-1, 2, 3), out["trans"], new


def mlp_decoder_apply(params, stats, G_Bxfxf, n_points, train, mask_B=None):
    """MLPDecoder: the row mean of ``G``, Linear, batch norm, LeakyReLU, Linear ->
    ``(points [B, n_points, 3], new_stats)``."""
    h, s = _mlp_bn_act(params["Dense_0"], params["BatchNorm_0"], stats["BatchNorm_0"], jnp.mean(G_Bxfxf, axis=1),
                       train, mask_B)
    return _dense_apply(params["Dense_1"], h).reshape(-1, n_points, 3), {"BatchNorm_0": s}


def vn_regressor_apply(params, stats, F_BxCx3, train, mask_B=None):
    """VN_Regressor (``regressor='vnn'``, 512 channels in): ``(r6 [B, 2, 3], t [B, 3], new_stats)``.

    Two VNLinear + VNLeakyReLU (the direction from the linear map's output, no norm), the
    rotation's two vectors from a VNLinear (not normalised: :func:`release_rotation` takes
    them), and the translation from a Linear on the VNStdFeature's invariant features,
    flattened as the release flattens ``[B, C, 3]``. Batch norm only in the std feature's blocks."""
    f = F_BxCx3
    for i in (0, 1):
        f = vn.leaky_relu_apply(params[f"relu{i}"], vn.linear_apply(params[f"fc{i}"], f), SLOPE, eps=RELEASE_EPS)
    r6 = vn.linear_apply(params["rot"], f)
    inv, _, s = std_feature_apply(params["std"], stats["std"], f, train, mask_B)
    return r6, _dense_apply(params["trans"], inv.reshape(inv.shape[0], -1)), {"std": s}


def discriminator_apply(params, stats, pts_BxNx3, train, mask_B=None, k=20):
    """The release's Discriminator, ``(tanh(DGCNN_cls(x)) + 1) / 2``: ``(score [B, 1], new_stats)``.

    ``DGCNN_cls``: four EdgeConvs on dynamic kNN graphs (``k`` = its 20; the first on the points,
    then on the features), each a 1x1 convolution of the edge feature ``[x_j, x_i]`` (the
    neighbour itself, not ``x_j - x_i``: the release's ``get_graph_feature`` of ``dgcnn.py``),
    batch norm over parts, points and neighbours, LeakyReLU 0.2 and the max over the neighbours;
    a 1x1 convolution of the four concatenated (512 -> 128), batch norm, LeakyReLU; max and mean
    over the points; three Linear layers (the first two with batch norm and LeakyReLU, the
    dropout of the release left out: it is random in train mode and the identity in eval mode)
    and two more. ``mask_B`` keeps padded clouds out of the batch statistics."""
    knn = jax.vmap(functools.partial(graph.knn, k=k))
    new = {}

    def bn_act(i, y):
        y, new[f"bn{i}"] = batch_norm.apply(params[f"bn{i}"], stats[f"bn{i}"], y, train, mask_B)
        return jax.nn.leaky_relu(y, SLOPE)

    x, feats = pts_BxNx3, []
    for i in range(1, 5):
        w = params[f"conv{i}"]["w"]                                   # [O, 2C]: neighbour half, centre half
        c = x.shape[-1]
        nb = jax.vmap(graph.gather_neighbors)(x @ w[:, :c].T, knn(x))  # B x N x k x O
        x = jnp.max(bn_act(i, nb + (x @ w[:, c:].T)[:, :, None, :]), axis=2)
        feats.append(x)
    h = bn_act(5, jnp.concatenate(feats, axis=-1) @ params["conv5"]["w"].T)   # B x N x 128
    h = jnp.concatenate([jnp.max(h, axis=1), jnp.mean(h, axis=1)], axis=-1)
    h = bn_act(6, h @ params["linear1"]["kernel"])
    h = bn_act(7, _dense_apply(params["linear2"], h))
    for i in (3, 4, 5):
        h = _dense_apply(params[f"linear{i}"], h)
    return (jnp.tanh(h) + 1.0) / 2.0, new


def release_rotation(r6_xx2x3):
    """The release's rotation from its two predicted vectors (rows of ``r6``): its ``bgs``,
    Gram-Schmidt with the orthonormal vectors as *rows*, i.e. ``geometry.rotation_6d_to_matrix(r6)``
    transposed (this project's MLP head reads the rows too). The normalisations are the release's
    ``F.normalize``, ``v / max(|v|, 1e-12)``; ``geometry.gram_schmidt`` divides by
    ``sqrt(|v|^2 + 1e-12)`` instead, which differs by ``5e-13 / |v|^2`` relative: below a float32
    rounding, 1e-11 of a float64 rotation here (docs/research/release-parity.md, "Same run,
    same curve")."""
    def normalize(v):
        return v / jnp.maximum(jnp.linalg.norm(v, axis=-1, keepdims=True), 1e-12)

    a1, a2 = r6_xx2x3[..., 0, :], r6_xx2x3[..., 1, :]
    b1 = normalize(a1)
    b2 = normalize(a2 - jnp.sum(b1 * a2, axis=-1, keepdims=True) * b1)
    return jnp.stack([b1, b2, jnp.cross(b1, b2)], axis=-2)


def pose_losses(R_BxPx3x3, t_BxPx3, R_gt, t_gt, mask_BxP, rot_loss="geo"):
    """The release's trained losses: ``(rot [B], trans [B], total)``. Per object, the mean over
    its valid parts of the geodesic distance (``"geo"``, clipped at 1e-6 as
    :func:`geometry.geodesic_distance` with ``eps=1e-6``) or the mean absolute difference of the
    matrices (``"L1"``), and of the squared translation error; ``total`` is the mean over objects
    of their sum. (This project's :mod:`jax_assembly.losses` average over all valid parts of the
    batch instead, which weights objects by their number of parts.)"""
    m = mask_BxP.astype(t_BxPx3.dtype)
    per_object = lambda v: jnp.sum(v * m, axis=1) / jnp.sum(m, axis=1)
    if rot_loss == "geo":
        r = geometry.geodesic_distance(R_gt, R_BxPx3x3, eps=1e-6)
    elif rot_loss == "L1":
        r = jnp.mean(jnp.abs(R_gt - R_BxPx3x3), axis=(-2, -1))
    else:
        raise ValueError(f"unknown rot_loss {rot_loss!r}; expected 'geo' or 'L1'")
    rot, trans = per_object(r), per_object(jnp.sum((t_gt - t_BxPx3) ** 2, axis=-1))
    return rot, trans, jnp.mean(rot + trans)


# ----------------------------------------------------------------------------- the training step
VNN_PARTS = (("encoder", "VN_DGCNN"), ("pose_predictor", "Ori_Regressor"))
"""The release ``VNNModel``'s trained submodules: attribute (state-dict prefix) and class."""


def from_release_vnn(state_dict):
    """``(params, stats)`` of a release ``VNNModel`` (``regressor='original'``) from its state
    dict: ``{"encoder": <VN_DGCNN tree>, "pose_predictor": <Ori_Regressor tree>}`` each, the
    trees of :func:`from_release`."""
    params, stats = {}, {}
    for attr, cls in VNN_PARTS:
        params[attr], stats[attr] = from_release(state_dict, cls, prefix=attr + ".")
    return params, stats


def to_release_vnn(params, stats):
    """The inverse of :func:`from_release_vnn`: a ``VNNModel`` state dict ``{name: array}``."""
    out = {}
    for attr, cls in VNN_PARTS:
        out.update(to_release(params[attr], stats[attr], cls, prefix=attr + "."))
    return out


def vnn_loss(params, stats, pts_BxPxNx3, valid_BxP, R_gt_BxPx3x3, t_gt_BxPx3, k, train=True, rot_loss="geo"):
    """The release's training loss of a batch of objects -> ``(total, (rot [B], trans [B], new_stats))``.

    As ``VNNModel._loss_function`` and ``BaseModel.loss_function`` compose it: VN_DGCNN
    (``n_knn = k``) on every valid part, Ori_Regressor on its ``F`` (the pose does not read
    the correlation), :func:`release_rotation`, the per-object means of :func:`pose_losses`,
    both weighted 1 (``rot_loss_w``, ``trans_loss_w``), and the mean over objects. Padded
    parts (``valid = False``) are computed and kept out of the batch statistics and the loss,
    as the release leaves them out of its batch. ``params``/``stats`` from :func:`from_release_vnn`.
    """
    B, P, N, _ = pts_BxPxNx3.shape
    mask = valid_BxP.reshape(B * P).astype(bool)
    F, _, _, s_enc = vn_dgcnn_apply(params["encoder"], stats["encoder"], pts_BxPxNx3.reshape(B * P, N, 3), k, train,
                                    mask)
    r6, t, s_pose = ori_regressor_apply(params["pose_predictor"], stats["pose_predictor"], F, train, mask)
    R = release_rotation(r6).reshape(B, P, 3, 3)
    rot, trans, total = pose_losses(R, t.reshape(B, P, 3), R_gt_BxPx3x3, t_gt_BxPx3, valid_BxP, rot_loss)
    return total, (rot, trans, {"encoder": s_enc, "pose_predictor": s_pose})


def vnn_train_step(optimizer, k, rot_loss="geo"):
    """One training step of the release's model, as a pure function (jit it):
    ``step(params, stats, opt_state, batch) -> (params, stats, opt_state, (loss, rot, trans))``.

    ``batch = (points [B, P, N, 3], valid [B, P], R_gt [B, P, 3, 3], t_gt [B, P, 3])``; ``loss``
    is the loss of the weights the step starts from (what the release logs as ``train/loss``),
    and the running statistics come from the same forward pass. ``optimizer`` is an optax
    transformation over ``params`` (the running statistics are not trained), e.g.
    ``optax.adam(1e-3)``, the release's ``torch.optim.Adam(lr=1e-3)``."""
    def step(params, stats, opt_state, batch):
        grad_fn = jax.value_and_grad(vnn_loss, has_aux=True)
        (loss, (rot, trans, new_stats)), grads = grad_fn(params, stats, *batch, k, True, rot_loss)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), new_stats, opt_state, (loss, rot, trans)
    return step
