"""Configuration: frozen (hashable) dataclasses, usable as static jit arguments.

A config file is a Python module with a ``get_config()`` returning a
:class:`Config` (see ``configs/``). ``override(config, ["model.k=10", ...])``
applies ``--set`` style overrides; unknown keys raise a ``KeyError`` that lists
the valid ones.
"""
from __future__ import annotations

import ast
import dataclasses
import importlib.util
import json
import os
from dataclasses import dataclass, field
from typing import Any, Tuple

__all__ = [
    "ModelConfig", "DataConfig", "LossConfig", "TrainConfig", "Config",
    "override", "to_dict", "from_dict", "load_config_file", "to_json", "MODEL_SECTIONS", "migrate_config",
    "REMOVED", "REMOVED_SETTINGS", "REMOVED_AT",
]


@dataclass(frozen=True)
class ModelConfig:
    """Network architecture (paper sections 4.1-4.4), one section per stage of the pipeline.

    The keys stay flat (``--set model.refine_iters=10``); :data:`MODEL_SECTIONS` names the
    fields of each stage, in this order: ``encoder`` (one centred part -> ``F_i``, ``inv_i``),
    ``pose_head`` (``F`` -> ``H_i`` -> ``R_i``, ``t_i``), ``contact_head`` (per-point contact
    logits), ``solve`` (inference: the geometric solve on the contact points), ``object``
    (inference: a pose for the assembled object) and ``training`` (the modules only the
    training losses read). See :func:`jax_assembly.model.forward` for their composition.
    """

    # -- encoder (jax_assembly.model.encoder): one centred part -> F_i (equivariant), inv_i (invariant)
    encoder: str = "vn"              # "vn" (VN-DGCNN) | "fa" (frame-averaged point network) | "dgcnn" (baseline)
    k: int = 20                      # neighbours per point, self included
    edge_channels: int = 21          # VN encoder: vector channels of the edge convolutions (64 // 3)
    feat_dim: int = 512              # channels of the last point-wise layer; F has 2 * feat_dim
    norm: str = "instance_rms"       # VN norm of per-point layers (jax_assembly.vn.norm_apply); "batch": the
                                     # release's batch norm, running averages in params["stats"] (model.norm_state)
    norm_eps: float = 1e-5           # VN encoder: epsilon of its norm layers
    dgcnn_channels: int = 64         # baseline: scalar channels of the edge convolutions
    frame: str = "pca"               # fa encoder: "pca" (equivariant frame averaging) | "none" (raw coordinates)
    fa_channels: int = 64            # fa encoder: channels of its two edge convolutions
    fa_width: int = 256              # fa encoder: channels of its point-wise layer (pooled by max and mean)
    encoder_chunk: int = 0           # >0: encode parts this many at a time, rematerialised (less memory)

    # -- pose head (jax_assembly.model.heads, .correlation): F -> H_i -> R_i, t_i
    corr: bool = True                # part correlation H_i (False: the "w/o Corr" ablation)
    corr_residual: bool = False      # H_i = F_i + correlation (keeps the part's own features)
    rot_head: str = "mlp"            # "mlp" (paper, not equivariant) | "vn" (Gram-Schmidt) | "vn_svd" (SVD)
    head_trans: str = "invariant"    # VN heads' translation: "invariant" (MLP) | "vector" (t = -R u, u equivariant) | "canonical" (MLP on R h)
    head_norm: str = "layer_rms"     # VN norm of per-part layers (VN pose head; the VN encoder's std-feature head)
    regressor_widths: Tuple[int, ...] = (512, 256)
    head_hidden: int = 128
    vn_head_channels: Tuple[int, ...] = (256, 64)

    # -- contact head (fa encoder's point features): per-point logits of "touches another part"
    contact_head: bool = False       # invariant logits, trained by loss.contact on labels read off the ground truth
    contact_mlp: int = 0             # 0 = a linear map of each point's feature; >0 = an MLP of this width on the
                                     # point's feature next to the part's pooled feature

    # -- geometric solve (jax_assembly.solve.icp; inference only, needs contact_head): the network's
    #    poses finished on the parts' predicted contact points
    refine_iters: int = 0            # rounds of soft-match ICP between the parts' contact points; 0 = off
    refine_fraction: float = 0.15    # the fraction of a part's points (top contact logits) it aligns
    refine_consensus: bool = False   # then move the refined assembly by the rigid motion that best maps it onto
                                     # the network's (every part votes for the absolute pose)
    refine_starts: int = 0           # >1 searches, the ICP run from this many turns of the moving parts (the
                                     # network's pose first) and the best-meeting result kept
    refine_greedy: bool = False      # the search registers every pair of parts by their contact points and grows
                                     # the assembly from the anchor along the best-meeting pairs, instead of
                                     # searching every part where the network put it; needs refine_starts > 1
    refine_prior: float = 0.1        # the search's penalty per radian of turn from the network's relative
                                     # rotations (0: the contact points alone decide)
    refine_overlap: float = 0.0      # greedy assembly or registration: penalty for a pair whose registration lays
                                     # the moving part's outer surface (low contact logits) onto the other part (0 = off)
    refine_register: bool = False    # instead of the ICP: every pair of parts registered on their contact points
                                     # alone (seeded trimmed ICP), the parts placed along a spanning tree from the
                                     # largest that lays one part per wall (solve.assemble_contacts); the network
                                     # poses the largest part only (and any part the tree does not reach)

    # -- object stage (jax_assembly.model.object_pose; inference only)
    object_pose: bool = False        # a second network poses the union of the parts as the first stages placed
                                     # them (a model trained with data.whole_object, joined by
                                     # jax_assembly.train.attach_object_pose): the assembly's orientation comes
                                     # from the whole object, not its largest part

    # -- training: modules only the training losses read
    recon: bool = True               # canonical reconstruction decoder from G_i
    recon_points: int = 512
    recon_widths: Tuple[int, ...] = (512, 512)
    te: bool = True                  # translation-embedding branch
    te_frame: str = "input"          # "input": sum_i H_i as the paper writes it | "assembled": sum_i H_i R_i^T
    adv: bool = True                 # discriminator on assembled point clouds
    disc_widths: Tuple[int, ...] = (64, 128, 256)
    disc_points: int = 1024          # points of the assembled shape the discriminator sees

    @property
    def f(self) -> int:
        """Vector channels of F_i and H_i."""
        return 2 * self.feat_dim


MODEL_SECTIONS = {
    "encoder": ("encoder", "k", "edge_channels", "feat_dim", "norm", "norm_eps", "dgcnn_channels", "frame",
                "fa_channels", "fa_width", "encoder_chunk"),
    "pose_head": ("corr", "corr_residual", "rot_head", "head_trans", "head_norm", "regressor_widths", "head_hidden",
                  "vn_head_channels"),
    "contact_head": ("contact_head", "contact_mlp"),
    "solve": ("refine_iters", "refine_fraction", "refine_consensus", "refine_starts", "refine_greedy", "refine_prior",
              "refine_overlap", "refine_register"),
    "object": ("object_pose",),
    "training": ("recon", "recon_points", "recon_widths", "te", "te_frame", "adv", "disc_widths", "disc_points"),
}
"""The :class:`ModelConfig` fields of each stage of the pipeline, in declaration order (every field in
exactly one section; ``tests/test_config.py``)."""


@dataclass(frozen=True)
class DataConfig:
    """Dataset location, generation (if missing) and sampling."""

    task: str = "mating"             # "mating" (two-part) | "fracture" (multi-part)
    root: str = "data/synthetic"     # dataset root (Breaking Bad layout)
    subset: str = ""                 # subset folder; "" means the task name
    generate: bool = True            # generate the synthetic benchmark if root/subset is missing
    num_shapes: int = 120            # objects generated (all splits)
    categories: Tuple[str, ...] = () # categories generated (empty: all of jax_assembly.data.shapes.CATEGORIES)
    families: Tuple[str, ...] = ()   # shape families with no category generated beside the num_shapes category
                                     # shapes (jax_assembly.data.families.FAMILIES; canonical pose "none")
    family_shapes: int = 20          # shapes per family
    family_params: Tuple[str, ...] = ()  # "Family.name=value" overrides of the families' parameters
                                     # (jax_assembly.data.families.FAMILY_PARAMS), e.g. ("Blob.amplitude=0.4",);
                                     # --set splits on commas, so a list of names needs the literal form:
                                     # --set 'data.family_params=("Primitives.kinds=box,sphere",)'
    heldout_families: Tuple[str, ...] = ()  # families (or categories) of the benchmark whose every shape goes to
                                     # the "heldout" split instead of train/val/test: transfer to an unseen generator
    cuts_per_shape: int = 4          # samples per object
    val_fraction: float = 0.1        # objects per category held out for model selection (val split)
    test_fraction: float = 0.2       # objects per category held out for reporting (test split); 0: none
    gen_seed: int = 0
    min_parts: int = 2
    max_parts: int = 2
    num_points: int = 512            # points sampled per part
    rotation: str = "so3"            # training-time input rotations: "so3" | "z" | "none"
    eval_rotation: str = "so3"
    eval_split: str = "val"          # split of the periodic evaluation and best-checkpoint selection
    max_train_samples: int = 0       # 0 = all; K>0 trains on K objects (all their cuts), a fixed nested subset
    batch_size: int = 16
    eval_batch_size: int = 16
    layout: str = "auto"             # "auto" | "breaking_bad" | "nsm" | "folder"
    whole_object: bool = False       # every sample is its assembled object as one part of num_points points
                                     # (num_points // pieces per piece): trains the object-pose stage
                                     # (model.object_pose); see jax_assembly.data.AssemblyDataset

    @property
    def subset_name(self) -> str:
        return self.subset or self.task


SYMMETRIC_MODES = ("none", "part", "object")
SYMMETRY_POINTS = 1024
"""Points of the whole assembled object on which :func:`jax_assembly.losses.best_symmetry`
tests a turn (fewer when the object has fewer)."""


@dataclass(frozen=True)
class LossConfig:
    """Loss weights (paper section 4.5)."""

    rot: float = 1.0                 # geodesic rotation
    trans: float = 1.0               # L2 translation (squared distance)
    trans_dist: float = 0.0          # translation distance, not squared (gradient of unit size)
    point: float = 1.0               # chamfer on re-posed points
    recon: float = 1.0               # canonical reconstruction chamfer
    embed: float = 0.1               # translation embedding
    adv: float = 0.05                # generator adversarial term L_G; 0 also stops training the discriminator
    contact: float = 0.0             # model.contact_head: class-balanced cross-entropy of the contact logits
    contact_radius: float = 0.04     # a point is a contact point within this distance of another part's points
                                     # (objects have unit size; 512 points per part are ~0.04 apart)
    azimuth_free: Tuple[str, ...] = ()  # categories whose pose losses take the best rotation of the whole
                                     # predicted object about z first (surfaces of revolution have no azimuth)
    symmetric: str = "none"          # "part" | "object": pose losses take the closest of the turns that map the
                                     # assembled object onto itself first, per part or per object (quarter
                                     # turns about z, flips; see jax_assembly.losses.best_symmetry); "none"
    sym_tolerance: float = 1.25      # a turn maps the object onto itself when it moves the GT points (at
                                     # SYMMETRY_POINTS) no more than this times resampling does
                                     # (jax_assembly.losses.self_symmetric)

    def __post_init__(self):
        if self.symmetric not in SYMMETRIC_MODES:
            raise ValueError(f"unknown loss.symmetric {self.symmetric!r}; expected one of {SYMMETRIC_MODES}")
        if self.sym_tolerance < 1.0:
            raise ValueError(f"loss.sym_tolerance={self.sym_tolerance} < 1 would refuse the identity too: a turn "
                             "qualifies when it moves the points no more than tolerance x resampling does")


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation, logging, evaluation and checkpointing."""

    steps: int = 3000
    lr: float = 1e-4                 # paper: Adam 1e-4
    disc_lr: float = 1e-4
    schedule: str = "constant"       # "constant" | "cosine"
    final_lr_fraction: float = 0.01  # cosine decays to lr * this
    warmup_steps: int = 0
    clip_norm: float = 0.0           # 0 disables global-norm clipping
    seed: int = 0
    log_every: int = 25
    eval_every: int = 500
    eval_samples: int = 0            # 0 = whole validation split during periodic eval
    ckpt_every: int = 500
    keep_checkpoints: int = 2
    prefetch: int = 2
    init_from: str = ""              # warm start: a run dir / checkpoint / shipped name whose parameters
                                     # initialise a new run (fresh optimisers, step 0); a resumable
                                     # checkpoint in the work dir takes precedence
    init_partial: bool = False       # warm start into a larger model: parameters the checkpoint lacks
                                     # (a new head) keep their initialisation; every parameter it has
                                     # must still match


@dataclass(frozen=True)
class Config:
    name: str = "default"
    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    train: TrainConfig = field(default_factory=TrainConfig)


# ----------------------------------------------------------------------------- (de)serialisation
def to_dict(config) -> dict:
    """Nested plain dict (tuples become lists), JSON-serialisable."""
    return json.loads(to_json(config))


def to_json(config) -> str:
    return json.dumps(dataclasses.asdict(config), sort_keys=True)


def _build(cls, d):
    kwargs = {}
    defaults = cls()
    names = {f.name for f in dataclasses.fields(cls)}
    for key, value in d.items():
        if key not in names:
            continue  # tolerate keys of other versions
        default = getattr(defaults, key)
        if dataclasses.is_dataclass(default):
            kwargs[key] = _build(type(default), value)
        elif isinstance(default, tuple):
            kwargs[key] = tuple(value)
        else:
            kwargs[key] = value
    return cls(**kwargs)


def from_dict(d: dict) -> Config:
    """Inverse of :func:`to_dict`, for the stored configs of every version (:func:`migrate_config`
    first; unknown keys are ignored, missing ones take defaults)."""
    return _build(Config, migrate_config(d))


# ----------------------------------------------------------------------------- stored configs of earlier versions
REMOVED_AT = "c93e1e6"
"""The last commit with the options of :data:`REMOVED` (``git checkout c93e1e6`` runs a config that
sets one; docs/research gives each lead's figures and where it stopped)."""

REMOVED = {
    "model.pool": "mean",                 # VN encoder pooling: "attention" (probe.md)
    "model.features": "duplicate",        # VN encoder: "covariance" second half of F (probe.md)
    "model.edge_cross": False,            # VN encoder: x_j x x_i edge channel (probe.md)
    "model.fa_mlp": (),                   # fa encoder: per-branch MLP before the read-outs (mating.md)
    "model.fa_branches": "average",       # fa encoder: "hypotheses", one pose per branch (symmetry.md)
    "model.part_context": 0,              # cross-part attention in the fa encoder (together.md)
    "model.pair_match": 0,                # pair head: which part a contact point meets (together.md)
    "model.contact_pool": False,          # contact-weighted pooling of the fa branches (together.md)
    "model.trans_context": 0,             # VN head: inter-part translation context (ablations.md)
}
"""Options removed with the leads that stopped, each with the value at which it was off (its default)."""

REMOVED_SETTINGS = ("model.part_context_heads", "loss.branch", "loss.pair_contact")
"""Removed settings that acted only through an option of :data:`REMOVED` (its heads, its loss weight):
inert whenever that option was off, so dropped at any value."""


def _plain(value):
    return tuple(value) if isinstance(value, list) else value


def _removed_error(items) -> str:
    return (f"{', '.join(items)}: removed (its lead stopped, docs/research says why); the last commit "
            f"with {'it' if len(items) == 1 else 'them'} is {REMOVED_AT} (git checkout {REMOVED_AT})")


def migrate_config(d: dict) -> dict:
    """A stored config (the nested dict of :func:`to_dict`) of any earlier version, in the current
    layout: every option of :data:`REMOVED` at the value where it was off is dropped, and so is every
    setting of :data:`REMOVED_SETTINGS`; an option of :data:`REMOVED` that was on raises a
    ``ValueError`` that names it and the commit where it lived. The sections and the other keys
    (flat within their section, as they always were) pass unchanged; ``d`` is not modified."""
    out = {k: dict(v) if isinstance(v, dict) else v for k, v in d.items()}
    on = []
    for key, off in REMOVED.items():
        section, name = key.split(".")
        stored = out.get(section, {})
        if isinstance(stored, dict) and name in stored and _plain(stored[name]) != off:
            on.append(f"{key}={stored[name]!r}")
    if on:
        raise ValueError(f"this config sets {_removed_error(on)}")
    for key in (*REMOVED, *REMOVED_SETTINGS):
        section, name = key.split(".")
        if isinstance(out.get(section), dict):
            out[section].pop(name, None)
    return out


# ----------------------------------------------------------------------------- overrides
def _valid_keys(config) -> list:
    keys = []
    for f in dataclasses.fields(config):
        v = getattr(config, f.name)
        if dataclasses.is_dataclass(v):
            keys += [f"{f.name}.{g.name}" for g in dataclasses.fields(v)]
        else:
            keys.append(f.name)
    return keys


def _parse_value(text: str, current: Any):
    try:
        value = ast.literal_eval(text)
    except (ValueError, SyntaxError):
        value = text  # bare strings: --set model.rot_head=vn
    if isinstance(current, bool):
        if isinstance(value, str) and value.lower() in ("true", "false"):
            value = value.lower() == "true"
        if not isinstance(value, bool):
            raise ValueError(f"expected true/false, got {text!r}")
    elif isinstance(current, float) and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    elif isinstance(current, tuple) and isinstance(value, str):  # --set data.categories=Bracket,Mug
        value = tuple(v.strip() for v in value.split(",") if v.strip())
    elif isinstance(current, tuple) and isinstance(value, (list, tuple, int)):
        value = tuple(value) if isinstance(value, (list, tuple)) else (value,)
    if current is not None and not isinstance(value, type(current)):
        raise ValueError(f"expected {type(current).__name__}, got {text!r}")
    return value


def override(config: Config, assignments) -> Config:
    """Apply ``key=value`` strings (dotted keys, Python literals) to a config."""
    for item in assignments:
        if "=" not in item:
            raise ValueError(f"--set expects key=value, got {item!r}")
        key, text = item.split("=", 1)
        key = key.strip()
        valid = _valid_keys(config)
        if key in REMOVED or key in REMOVED_SETTINGS:
            raise KeyError(f"--set {_removed_error([key])}")
        if key not in valid:
            raise KeyError(f"unknown config key {key!r}; valid keys: {', '.join(valid)}")
        if "." in key:
            section, name = key.split(".", 1)
            sub = getattr(config, section)
            try:
                value = _parse_value(text, getattr(sub, name))
            except ValueError as e:
                raise ValueError(f"bad value for {key}: {e}") from None
            config = dataclasses.replace(config, **{section: dataclasses.replace(sub, **{name: value})})
        else:
            config = dataclasses.replace(config, **{key: _parse_value(text, getattr(config, key))})
    return config


def load_config_file(path: str) -> Config:
    """Import a Python config file and call its ``get_config()``.

    ``path:arg`` passes ``arg`` to ``get_config(arg)`` (e.g. ``configs/no_corr.py:fracture_paper``).
    """
    arg = None
    if ":" in os.path.basename(path):
        path, arg = path.rsplit(":", 1)
    path = os.path.abspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"config file not found: {path}")
    spec = importlib.util.spec_from_file_location(f"_ja_config_{abs(hash(path))}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    if not hasattr(module, "get_config"):
        raise AttributeError(f"{path} defines no get_config()")
    config = module.get_config() if arg is None else module.get_config(arg)
    if not isinstance(config, Config):
        raise TypeError(f"{path}: get_config() must return jax_assembly.config.Config, got {type(config).__name__}")
    return config
