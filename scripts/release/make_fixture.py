#!/usr/bin/env python3
"""Write the release-parity fixture: the public release's own modules run on CPU torch.

Usage (in a virtual environment with torch and numpy, not this project's)::

    python scripts/release/make_fixture.py RELEASE_DIR [--out tests/data/release_parity.npz]

``RELEASE_DIR`` is a checkout of the paper's public release (the folder holding
``BreakingBad/``). The release's files are imported from there and never edited: before
the import this script puts stand-ins into ``sys.modules`` for what the modules import but
do not use here (``pytorch_lightning``, whose ``LightningModule`` becomes ``torch.nn.Module``;
matplotlib when it is absent; the CUDA and pytorch3d helpers of ``utils/loss.py``), and
after it replaces the ``torch`` name of the two modules that hard-code
``torch.device('cuda')`` by a proxy whose ``device()`` is the CPU.

For every module the fixture holds, under ``<module>.<kind>.<name>``:

* ``p``: the module's state dict before any forward pass (parameters and batch-norm
  running statistics), with random values that float16 represents exactly (they are
  stored as float16 to keep the file small and read back as the same float32 values).
  The two large modules (``VN_Regressor``, 2.4 M parameters; the ``Discriminator``, 0.46 M)
  store no ``p``: their state dicts are drawn by :func:`seeded_state` from a seed and the
  list of names, shapes and kinds in ``meta`` (``"seeded"``), and the tests draw them again;
* ``x``: the inputs; ``w``: one fixed random tensor per output;
* ``ye`` / ``ge``: outputs and input gradients of ``sum_o sum(out_o * w_o)`` in eval mode;
* ``y`` / ``g``: the same in train mode (batch statistics), run after eval mode;
* ``s``: the batch-norm running statistics after the train-mode pass;
* ``ye64``, ``ge64``, ``y64``, ``g64`` (the encoder): the same run in float64.

``meta`` is a JSON string: per module the constructor arguments, which release module it is,
and the modes recorded. ``tests/test_release_parity.py`` reads it.
"""
from __future__ import annotations

import argparse
import copy
import importlib
import importlib.util
import json
import os
import sys
import types

import numpy as np
try:
    import torch
except ModuleNotFoundError:   # --help works without it; a run needs torch (CPU) in its own venv
    torch = None

SEED = 0
B, N, K = 3, 32, 8          # parts per batch, points per part, neighbours


# ----------------------------------------------------------------------------- importing the release
class _CpuTorch(types.ModuleType):
    """``torch`` with ``device(...)`` pinned to the CPU (the release hard-codes 'cuda')."""

    def __init__(self):
        super().__init__("torch")

    def __getattr__(self, name):
        return getattr(torch, name)

    @staticmethod
    def device(*args, **kwargs):
        return torch.device("cpu")


def _stub(name, **attrs):
    mod = types.ModuleType(name)
    mod.__dict__.update(attrs)
    sys.modules[name] = mod
    return mod


def load_release(root):
    """The release's ``vn_layers``, ``dgcnn``, ``modules``, ``utils`` (models/vnn) and
    ``loss`` (utils) modules, imported from ``root`` without running its package ``__init__``s."""
    base = os.path.join(root, "BreakingBad", "multi_part_assembly")
    vnn_dir = os.path.join(base, "models", "vnn")
    if not os.path.isfile(os.path.join(vnn_dir, "vn_layers.py")):
        raise SystemExit(f"{root} is not a checkout of the release: no {vnn_dir}/vn_layers.py")
    if "pytorch_lightning" not in sys.modules and importlib.util.find_spec("pytorch_lightning") is None:
        _stub("pytorch_lightning", LightningModule=torch.nn.Module)
    if importlib.util.find_spec("matplotlib") is None:
        _stub("matplotlib")
        _stub("matplotlib.pyplot")
        _stub("mpl_toolkits")
        _stub("mpl_toolkits.mplot3d", Axes3D=None)
    pkg = _stub("release_vnn")
    pkg.__path__ = [vnn_dir]
    mods = {name: importlib.import_module(f"release_vnn.{name}") for name in ("vn_layers", "dgcnn", "modules", "utils")}
    for name in ("dgcnn", "modules"):
        mods[name].torch = _CpuTorch()
    # utils/loss.py: only _valid_mean is used; its CUDA chamfer and pytorch3d imports are stand-ins
    upkg = _stub("release_utils")
    upkg.__path__ = [os.path.join(base, "utils")]
    _stub("release_utils.transforms", rot_pc=None, transform_pc=None)
    _stub("release_utils.chamfer", chamfer_distance=None)
    _stub("release_utils.rotation", Rotation3D=None)
    mods["loss"] = importlib.import_module("release_utils.loss")
    return mods


# ----------------------------------------------------------------------------- seeded weights
def _kind(name, shape, is_bn):
    """What a state-dict entry is, for :func:`seeded_state`: ``[kind, fan_in]``."""
    leaf = name.rsplit(".", 1)[-1]
    if leaf in ("running_mean", "running_var"):
        return [leaf, 0]
    if is_bn:
        return ["bn_" + leaf, 0]
    return ["linear", int(np.prod(shape[1:])) if len(shape) > 1 else max(int(shape[0]), 1)]


def seeded_state(spec, seed):
    """A state dict ``{name: float32 array}`` drawn from ``spec`` (``[[name, shape, kind, fan_in],
    ...]``, in order) and ``seed``, in numpy only (the tests call it without torch).

    The draws are the raw 64-bit outputs of ``numpy.random.PCG64(seed)`` (a fixed stream, the same
    on every platform and numpy version), their top 10 bits ``u`` in ``[0, 1024)``, mapped to
    values that float16 represents exactly: running means ``u / 1024``, running variances
    ``1/4 + u / 512``, batch-norm scales ``1/2 + u / 1024`` and shifts ``(u - 512) / 2048``, linear
    weights and biases ``(u - 512) / 512 * 2^-p`` with ``2^p`` the power of two nearest
    ``sqrt(fan_in)``."""
    bits = np.random.PCG64(seed)
    out = {}
    for name, shape, kind, fan_in in spec:
        n = int(np.prod(shape)) if len(shape) else 1
        u = (bits.random_raw(n) >> np.uint64(54)).astype(np.float64)
        if kind == "running_mean":
            v = u / 1024
        elif kind == "running_var":
            v = 0.25 + u / 512
        elif kind == "bn_weight":
            v = 0.5 + u / 1024
        elif kind == "bn_bias":
            v = (u - 512) / 2048
        elif kind == "linear":
            v = (u - 512) / 512 * 2.0 ** -round(np.log2(np.sqrt(fan_in)))
        else:
            raise ValueError(f"unknown kind {kind!r} of {name}")
        out[name] = v.astype(np.float32).reshape(shape)
    return out


# ----------------------------------------------------------------------------- recording
class Fixture:
    def __init__(self):
        self.arrays, self.meta = {}, {}
        self.gen = torch.Generator().manual_seed(SEED + 1)

    def randn(self, *shape, scale=1.0):
        return torch.randn(tuple(shape), generator=self.gen) * scale

    def randomise(self, module):
        """Random parameters and running statistics, each exactly representable in float16."""
        with torch.no_grad():
            for name, t in module.state_dict().items():
                if name.endswith("num_batches_tracked"):
                    continue
                leaf = name.rsplit(".", 1)[-1]
                if leaf == "running_mean":
                    v = torch.rand(t.shape, generator=self.gen) * 1.5
                elif leaf == "running_var":
                    v = 0.3 + torch.rand(t.shape, generator=self.gen) * 1.5
                elif leaf == "weight" and t.ndim == 1:          # batch-norm scale
                    v = 0.5 + torch.rand(t.shape, generator=self.gen)
                elif leaf == "bias" and t.ndim == 1 and _is_bn(module, name):
                    v = (torch.rand(t.shape, generator=self.gen) - 0.5) * 0.4
                else:                                           # linear weights and biases
                    fan_in = t.shape[1] if t.ndim > 1 else max(t.shape[0], 1)
                    v = (torch.rand(t.shape, generator=self.gen) * 2 - 1) / np.sqrt(fan_in)
                t.copy_(v.half().float())

    def randomise_seeded(self, module, seed):
        """:func:`seeded_state` values for every entry of ``module``'s state dict; returns the
        ``{"seed", "spec"}`` that draws them again (pass it to :meth:`record` as ``seeded``)."""
        spec, seen = [], set()
        for k, t in module.state_dict().items():   # a module registered twice appears under two names: once
            if k.endswith("num_batches_tracked") or t.data_ptr() in seen:
                continue
            seen.add(t.data_ptr())
            spec.append([k, list(t.shape), *_kind(k, t.shape, _is_bn(module, k))])
        values = seeded_state(spec, seed)
        with torch.no_grad():
            for k, v in values.items():
                module.state_dict()[k].copy_(torch.from_numpy(v))
        return {"seed": seed, "spec": spec}

    def record(self, name, module, inputs, fn=None, modes=("eval", "train"), float64=False, **meta):
        """Run ``fn(*inputs)`` (default ``module(*inputs)``) and store everything under ``name``.

        With ``float64``, the same module, weights and inputs are run again in float64 (outputs
        and gradients stored as ``y64``, ``g64``, ``ye64``, ``ge64``): a deep network's float32
        input gradient has isolated entries at leaky-ReLU kinks (a dot product within rounding
        of zero), which a float64 comparison does not have."""
        initial = copy.deepcopy(module.state_dict())
        self._run(name, module, inputs, fn, modes, "", meta)
        if float64:
            module.load_state_dict(initial)
            module.double()
            self._run(name, module, [x.double() if x.is_floating_point() else x for x in inputs], fn, modes, "64",
                      meta, record=False)
            module.float()

    def _run(self, name, module, inputs, fn, modes, suffix, meta, record=True):
        fn = fn or module
        if record:
            for k, v in module.state_dict().items():
                if "seeded" not in meta:
                    self._put(f"{name}.p.{k}", v, half=not k.endswith("num_batches_tracked"))
            for i, x in enumerate(inputs):
                self._put(f"{name}.x.{i}", x)
            weights = None
        else:
            weights = [torch.from_numpy(self.arrays[f"{name}.w.{i}"]).double() for i in range(meta["_n"])]
        for mode in modes:
            module.train(mode == "train")
            xs = [x.clone().requires_grad_(x.is_floating_point()) for x in inputs]
            out = fn(*xs)
            out = list(out) if isinstance(out, (tuple, list)) else [out]
            if weights is None:
                weights = [self.randn(*o.shape) for o in out]
                for i, w in enumerate(weights):
                    self._put(f"{name}.w.{i}", w)
            loss = sum((o * w).sum() for o, w in zip(out, weights))
            diff = [x for x in xs if x.requires_grad]
            grads = torch.autograd.grad(loss, diff, allow_unused=True) if diff else []
            tag = ("" if mode == "train" else "e") + suffix
            for i, o in enumerate(out):
                self._put(f"{name}.y{tag}.{i}", o)
            gi = iter(grads)
            for i, x in enumerate(xs):
                if x.requires_grad:
                    g = next(gi)
                    self._put(f"{name}.g{tag}.{i}", torch.zeros_like(x) if g is None else g)
            if mode == "train" and record:
                for k, v in module.state_dict().items():
                    if k.rsplit(".", 1)[-1] in ("running_mean", "running_var"):
                        self._put(f"{name}.s.{k}", v)
        module.eval()
        meta["_n"] = len(weights)
        self.meta[name] = dict({k: v for k, v in meta.items() if k != "_n"}, modes=list(modes),
                               n_outputs=len(weights), float64=suffix == "64" or self.meta.get(name, {}).get("float64", False))

    def _put(self, key, t, half=False):
        a = t.detach().cpu().numpy().copy()   # a state-dict tensor changes in place in train mode
        if half:
            h = a.astype(np.float16)
            assert np.array_equal(h.astype(a.dtype), a), key
            a = h
        elif a.dtype == np.float64 and not key.split(".")[1].endswith("64"):
            a = a.astype(np.float32)
        self.arrays[key] = a


def _is_bn(module, name):
    owner = module
    for part in name.split(".")[:-1]:
        owner = getattr(owner, part)
    return isinstance(owner, torch.nn.modules.batchnorm._BatchNorm)


def _no_bn(module):
    """The module with every ``nn.BatchNorm*`` replaced by the identity (a runtime change)."""
    for name, child in list(module.named_children()):
        if isinstance(child, torch.nn.modules.batchnorm._BatchNorm):
            setattr(module, name, torch.nn.Identity())
        else:
            _no_bn(child)
    return module


def _points(fix, b, n):
    """Centred anisotropic random parts ``[b, 3, n]`` (the release's layout)."""
    x = fix.randn(b, n, 3) * torch.tensor([1.0, 0.6, 0.3])
    x = x - x.mean(1, keepdim=True)
    return x.transpose(1, 2).contiguous()


def build(rel):
    vl, md, ut = rel["vn_layers"], rel["modules"], rel["utils"]
    fix = Fixture()
    torch.manual_seed(SEED)

    # --- VN layers on [B, C, 3, N] (dim 4) or [B, C, 3, N, K] (dim 5) or [B, C, 3] (dim 3)
    m = vl.VNLinear(5, 7); fix.randomise(m)
    fix.record("vn_linear", m, [fix.randn(B, 5, 3, N)], modes=("eval",), cls="VNLinear", c_in=5, c_out=7)
    m = vl.VNLeakyReLU(5); fix.randomise(m)
    fix.record("vn_leaky_relu", m, [fix.randn(B, 5, 3, N)], modes=("eval",), cls="VNLeakyReLU", c=5, share=False)
    m = vl.VNLeakyReLU(5, share_nonlinearity=True); fix.randomise(m)
    fix.record("vn_leaky_relu_shared", m, [fix.randn(B, 5, 3, N)], modes=("eval",), cls="VNLeakyReLU", c=5, share=True)
    for dim, shape in ((3, (B * 4, 6, 3)), (4, (B, 6, 3, N)), (5, (B, 6, 3, N, K))):
        m = vl.VNBatchNorm(6, dim=dim); fix.randomise(m)
        fix.record(f"vn_batchnorm{dim}", m, [fix.randn(*shape)], cls="VNBatchNorm", c=6, dim=dim)
    m = vl.VNLinearLeakyReLU(4, 6, dim=5); fix.randomise(m)
    fix.record("vn_linear_leaky_relu5", m, [fix.randn(B, 4, 3, N, K)], cls="VNLinearLeakyReLU", c_in=4, c_out=6,
               dim=5, share=False)
    m = vl.VNLinearLeakyReLU(6, 5, dim=4, share_nonlinearity=True); fix.randomise(m)
    fix.record("vn_linear_leaky_relu4_shared", m, [fix.randn(B, 6, 3, N)], cls="VNLinearLeakyReLU", c_in=6, c_out=5,
               dim=4, share=True)
    m = vl.VNLinearLeakyReLU(8, 4, dim=3); fix.randomise(m)
    fix.record("vn_linear_leaky_relu3", m, [fix.randn(B * 2, 8, 3)], cls="VNLinearLeakyReLU", c_in=8, c_out=4,
               dim=3, share=False)

    # --- pooling over the points (last axis)
    m = vl.VNMaxPool(5); fix.randomise(m)
    fix.record("vn_max_pool", m, [fix.randn(B, 5, 3, N)], modes=("eval",), cls="VNMaxPool", c=5)
    m = torch.nn.Module()
    fix.record("vn_mean_pool", m, [fix.randn(B, 5, 3, N)], fn=vl.mean_pool, modes=("eval",), cls="mean_pool")

    # --- kNN and edge features: on points ([B, 1, 3, N]) and on vector features ([B, 3, 3, N])
    for c in (1, 3):
        x = fix.randn(B, c, 3, N)
        graph = lambda x: (md.knn(x.reshape(B, -1, N), K), md.get_graph_feature(x, k=K))
        fix.record(f"graph_feature{c}", torch.nn.Module(), [x], fn=graph, modes=("eval",),
                   cls="knn+get_graph_feature", c=c, k=K)

    # --- the invariant layer: VN std feature on per-part features [B', C, 3] (dim 3, as in VN_DGCNN)
    m = vl.VNStdFeature(16, dim=3, normalize_frame=False); fix.randomise(m)
    fix.record("vn_std_feature", m, [fix.randn(B * 2, 16, 3)], cls="VNStdFeature", c=16, dim=3)

    # --- the encoder: VN_DGCNN(feat_dim) with n_knn = K, on centred random parts [B, 3, N]
    feat = 8
    m = md.VN_DGCNN(feat); m.n_knn = K; fix.randomise(m)
    pts = _points(fix, B, N)
    fix.record("vn_dgcnn", m, [pts], cls="VN_DGCNN", feat_dim=feat, k=K, float64=True)
    m = _no_bn(md.VN_DGCNN(feat)); m.n_knn = K; fix.randomise(m)
    fix.record("vn_dgcnn_no_bn", m, [pts], modes=("eval",), cls="VN_DGCNN, every nn.BatchNorm replaced by nn.Identity",
               feat_dim=feat, k=K, float64=True)

    # --- the pose regressor (the release's default 'original') and the decoder
    m = md.Ori_Regressor(feat); fix.randomise(m)
    fix.record("ori_regressor", m, [fix.randn(B * 2, 2 * feat, 3)], cls="Ori_Regressor", pc_feat_dim=feat)
    m = md.MLPDecoder(feat, 16); fix.randomise(m)
    fix.record("mlp_decoder", m, [fix.randn(B * 2, 2 * feat, 2 * feat)], cls="MLPDecoder", feat_dim=feat, num_points=16)

    # --- losses and the 6D rotation: VNNModel.recover_R_from_6d and compute_rot/trans_loss,
    # composed from the release's bgs, new_get_6d_rot_loss and _valid_mean as VNNModel composes them
    Bl, P = 3, 4
    valids = torch.tensor([[1, 1, 0, 0], [1, 1, 1, 1], [1, 1, 1, 0]], dtype=torch.float32)
    q = torch.nn.functional.normalize(fix.randn(Bl, P, 4), dim=-1)
    rot_gt = _quat_to_rmat(q)

    def pose_losses(r6, trans, rot_gt, trans_gt, valids, tp):
        R = ut.bgs(r6.reshape(-1, 2, 3).permute(0, 2, 1)).permute(0, 2, 1).reshape(Bl, P, 3, 3)
        rot_loss = rel["loss"]._valid_mean(ut.new_get_6d_rot_loss(rot_gt, R, tp), valids)
        trans_loss = rel["loss"]._valid_mean((trans_gt - trans).pow(2).sum(-1), valids)
        return R, rot_loss, trans_loss, (rot_loss + trans_loss).mean()

    for tp in ("geo", "L1"):
        fix.record(f"pose_losses_{tp}", torch.nn.Module(),
                   [fix.randn(Bl, P, 2, 3), fix.randn(Bl, P, 3), rot_gt, fix.randn(Bl, P, 3), valids],
                   fn=lambda *a, tp=tp: pose_losses(*a, tp=tp), modes=("eval",),
                   cls="bgs + new_get_6d_rot_loss + _valid_mean (VNNModel.compute_rot_loss/compute_trans_loss)",
                   rot_loss=tp)

    # --- the VN regressor (regressor='vnn'; its 512 channels are fixed in the code) and the
    # discriminator (DGCNN_cls + tanh, k = 20 fixed): seeded weights, not stored
    m = md.VN_Regressor(feat)
    seeded = fix.randomise_seeded(m, SEED + 2)
    fix.record("vn_regressor", m, [fix.randn(B * 2, 512, 3)], cls="VN_Regressor", seeded=seeded, float64=True)
    m = md.Discriminator(N)
    for dp in (m.dgcnn.dp1, m.dgcnn.dp2):   # dropout is random in train mode: off (p = 0), a runtime change
        dp.p = 0.0
    seeded = fix.randomise_seeded(m, SEED + 3)
    fix.record("discriminator", m, [_points(fix, B + 1, N)], cls="Discriminator (DGCNN_cls, dropout p = 0)",
               seeded=seeded, k=m.dgcnn.k, float64=True)
    return fix


def _quat_to_rmat(q):
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1).reshape(q.shape[:-1] + (3, 3))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("release", help="checkout of the public release (the folder holding BreakingBad/)")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "..", "..", "tests", "data",
                                                  "release_parity.npz"))
    args = ap.parse_args(argv)
    if torch is None:
        sys.exit("this script needs torch (CPU) in its own virtual environment: see docs/research/release-parity.md")
    torch.set_num_threads(1)
    fix = build(load_release(os.path.abspath(args.release)))
    meta = dict(modules=fix.meta, seed=SEED, torch=torch.__version__, B=B, N=N, K=K)
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    np.savez_compressed(args.out, meta=np.array(json.dumps(meta, sort_keys=True)), **fix.arrays)
    size = os.path.getsize(args.out)
    print(f"wrote {args.out}: {len(fix.meta)} modules, {len(fix.arrays)} arrays, {size / 1e6:.2f} MB")
    print("covered:", ", ".join(sorted(fix.meta)))


if __name__ == "__main__":
    main()
