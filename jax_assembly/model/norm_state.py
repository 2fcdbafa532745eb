"""The VN encoder with batch norm (``model.norm="batch"``): the release's normalisation, with state.

The other ``model.norm`` modes (:func:`jax_assembly.vn.norm_apply`) are stateless, with
statistics of one part. With ``"batch"`` the six per-point layers of the VN-DGCNN
(``conv1`` .. ``conv6``) are :func:`jax_assembly.batch_norm.vn_apply`, as the public release
trains them (its ``VNBatchNorm``):

* **train mode** (the training step): the statistics of the vector norms are those of the whole
  batch's valid parts (every part, point and neighbour at once, per channel; padded part slots
  excluded by the mask; the translation embedding's whole shapes are normalised with the parts'
  statistics and add nothing to them), and every layer's running averages are updated
  (PyTorch's momentum 0.1, unbiased variance);
* **eval mode** (evaluation, :func:`jax_assembly.assemble`): the running averages, a fixed
  per-channel affine map of the norms, so a part's output depends on that part alone.

The running averages live in the parameter tree as ``params["stats"]`` (``{"encoder": {"conv1":
{"mean", "var"}, ...}}``), beside ``gen`` and ``disc``: no optimiser trains them, the train step
replaces them, and the checkpoint, export and inference carry them with the parameters. Norms are
rotation invariant, so the batch statistics do not change when every part of the batch is turned
by its own rotation, and the encoder stays equivariant in both modes.

The std-feature head inside the encoder keeps ``model.head_norm`` (per part); the release batch
normalises it too, so ``F`` is the release's VN_DGCNN feature and ``inv`` is not
(docs/research/release-parity.md).
"""
from __future__ import annotations

import jax

from .. import batch_norm
from .encoder import vn_encoder_apply

__all__ = ["NORM_LAYERS", "AXIS", "uses_batch_norm", "init_stats", "encode_parts_batch_norm"]

NORM_LAYERS = ("conv1", "conv2", "conv3", "conv4", "conv5", "conv6")
"""The VN encoder's layers that ``model.norm="batch"`` batch-normalises."""
AXIS = "parts"
"""The vmapped axis (the batch's parts) the batch statistics are taken over."""


def uses_batch_norm(cfg) -> bool:
    return cfg.norm == "batch"


def init_stats(cfg) -> dict:
    """Running averages at PyTorch's start (mean 0, variance 1) for every layer of :data:`NORM_LAYERS`."""
    width = {name: cfg.edge_channels for name in NORM_LAYERS[:-1]} | {"conv6": cfg.feat_dim}
    return {"encoder": {name: batch_norm.init(width[name])[1] for name in NORM_LAYERS}}


class _Layers:
    """The norm modes of one part's encoder pass: layer ``name`` -> a callable that batch-normalises
    with that layer's running averages (and, in train mode, the statistics over :data:`AXIS`),
    collecting the updated averages in ``self.new``."""

    def __init__(self, stats, train, mask, eps):
        self.stats, self.train, self.mask, self.eps, self.new = stats, train, mask, eps, {}

    def __call__(self, name):
        def norm(params, x, vec_axis):
            out, self.new[name] = batch_norm.vn_apply(params, self.stats[name], x, self.train, self.mask,
                                                      eps=self.eps, vec_axis=vec_axis,
                                                      axis_name=AXIS if self.train else None)
            return out
        return norm


def encode_parts_batch_norm(enc_params, stats, pts_XxNx3, mask_X, cfg, train):
    """The VN encoder with batch norm on a flat batch of centred parts ``[X, N, 3]`` (``mask_X``:
    the parts whose points enter the statistics) -> ``(F [X, f, 3], inv [X, f, 3], new_stats)``
    (``new_stats is stats`` in eval mode)."""
    def one(pts_Nx3, valid):
        layers = _Layers(stats["encoder"], train, valid, cfg.norm_eps)
        F, inv = vn_encoder_apply(enc_params, pts_Nx3, cfg, norm=layers)
        return F, inv, layers.new

    F, inv, new = jax.vmap(one, axis_name=AXIS)(pts_XxNx3, mask_X)
    if not train:
        return F, inv, stats
    # the statistics are sums over the whole mapped axis: one value, repeated along it
    return F, inv, {"encoder": jax.tree_util.tree_map(lambda a: a[0], new)}
