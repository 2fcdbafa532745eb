"""Ship a trained run as a named checkpoint of the package (``jax_assembly/pretrained/<name>/``)."""
from __future__ import annotations

import json
import os
import shutil

import jax
import jax.numpy as jnp
import numpy as np

from .. import pretrained
from ..config import override
from ..batch import BATCH_KEYS
from ..model import assemble, forward
from .checkpoint import load_checkpoint, resolve_checkpoint_dir, save_params
from .evaluate import TABLE_COLUMNS

__all__ = ["export_checkpoint", "attach_object_pose", "export_samples", "pick_samples", "SAMPLE_KEYS"]

SAMPLE_KEYS = BATCH_KEYS + ("category", "sample_id")
"""What ``samples.npz`` holds: the batch arrays, each object's category and its sample id
(``<subset>/<Category>/<shape_id>/fractured_<k>``, so a test can check it is held out)."""


def export_checkpoint(workdir: str, name: str, command: str, results_json: str | None = None,
                      note: str = "", root: str | None = None, samples: dict | None = None,
                      overrides=()) -> str:
    """Ship a trained run as ``jax_assembly/pretrained/<name>/``: inference parameters
    (encoder, correlation, pose head; no decoder or discriminator), the config, a README
    with the command and the evaluation table, and ``reference.npz`` (a fixed input and
    the outputs the checkpoint must reproduce). ``root``: write under this folder instead of
    the package's ``pretrained/`` (returns the written ``<root>/<name>``). ``samples``: a batch
    of held-out objects (:data:`SAMPLE_KEYS`, e.g. from :func:`pick_samples`) stored as
    ``samples.npz``, on which the shipped-weights tests check the model against chance and
    its equivariance. ``reference.npz`` holds the outputs of the parameters as written and
    read back, not of those in memory. ``overrides``: ``key=value`` strings applied to the
    shipped config (inference options such as ``model.refine_iters=10``; the parameters must
    still fit it)."""
    params, config = load_checkpoint(workdir)
    if overrides:
        config = override(config, list(overrides))
    step = os.path.basename(resolve_checkpoint_dir(workdir))
    keep = _inference_params(params["gen"])
    dest = os.path.join(root or os.path.dirname(os.path.abspath(pretrained.__file__)), name)
    if os.path.exists(dest):
        shutil.rmtree(dest)
    stats = {"stats": params["stats"]} if "stats" in params else {}   # model.norm="batch": running averages
    save_params(os.path.join(dest, "checkpoint"), {"gen": keep, **stats}, config)
    _write_reference(dest)
    if samples is not None:
        _write_samples(dest, samples)
    lines = [f"# Shipped checkpoint `{name}`", "",
             f"Config `{config.name}` (rot_head={config.model.rot_head}, encoder={config.model.encoder}); "
             + (f"the checkpoint of step {step} of a {config.train.steps}-step run" if step.isdigit() else
                f"the checkpoint `{step}`") + " on the synthetic "
             f"`{config.data.subset_name}` benchmark "
             f"({_part_count(config.data)}, {config.data.num_points} points per part).",
             "", "Training command (from the repository root):", "", "    " + command, ""]
    if note:
        lines += [note, ""]
    if results_json:
        res = json.load(open(results_json))
        head = "| | " + " | ".join(t for _, t, _ in TABLE_COLUMNS) + " |"
        sep = "|---" * (len(TABLE_COLUMNS) + 1) + "|"
        row = lambda label, r: f"| {label} | " + " | ".join(f"{r[k] * s:.2f}" for k, _, s in TABLE_COLUMNS) + " |"
        meta = res.get("meta", {})
        split, version = meta.get("split", "val"), meta.get("generator_version")
        where = f"; generator {version}'s {split} split" if version else ""
        lines += [f"`bin/eval --split {split}` (full SO(3) input rotations{where}):", "", head, sep,
                  row("overall", res["overall"])]
        lines += [row(c, v) for c, v in res["per_category"].items()]
    with open(os.path.join(dest, "README.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    return dest


def attach_object_pose(parts_path: str, object_path: str, dest: str, overrides=(), name: str | None = None) -> str:
    """Join a first-stage checkpoint (``parts_path``: a run, step or shipped name) and an
    object-pose model (``object_path``: trained with ``data.whole_object``, or a joined checkpoint
    such as the shipped ``mating_object``, whose object stage is taken) into one
    inference checkpoint at ``dest`` with ``model.object_pose=True`` (and ``overrides``,
    ``key=value`` strings), readable by :func:`~jax_assembly.train.load_checkpoint`,
    ``bin/eval --workdir`` and :func:`export_checkpoint`. The two models must share their
    architecture (:func:`~jax_assembly.model.object_stage_config`). The joined config is named
    ``name`` (default: the object model's config name); returns ``dest``."""
    import dataclasses

    from ..model import object_stage_config

    params, config = load_checkpoint(parts_path)
    obj_params, obj_config = load_checkpoint(object_path)
    if obj_config.model.object_pose and "object" in obj_params["gen"]:  # a joined checkpoint: its object stage
        obj_gen = obj_params["gen"]["object"]
        obj_config = dataclasses.replace(obj_config, model=dataclasses.replace(obj_config.model, object_pose=False))
    elif not obj_config.data.whole_object:
        raise ValueError(f"{object_path} was not trained on whole objects (data.whole_object=False): "
                         "train the object stage with e.g. bin/train --config mating_object")
    else:
        obj_gen = obj_params["gen"]
    want, got = object_stage_config(config), object_stage_config(obj_config)
    if want != got:
        diff = [f.name for f in dataclasses.fields(want) if getattr(want, f.name) != getattr(got, f.name)]
        raise ValueError(f"the object model's architecture differs from the first stage's in model."
                         f"{', model.'.join(diff)}: train it from the same model config")
    config = dataclasses.replace(config, name=name or obj_config.name,
                                 model=dataclasses.replace(config.model, object_pose=True))
    if overrides:
        config = override(config, list(overrides))
    keep = dict(_inference_params(params["gen"]), object=_inference_params(obj_gen))
    save_params(os.path.abspath(dest), {"gen": keep}, config)
    return dest


def _inference_params(gen: dict) -> dict:
    """The generator parameters inference reads (encoder with its contact head, correlation,
    pose head, object stage); not the decoder."""
    return {k: v for k, v in gen.items() if k in ("encoder", "g_proj", "head", "object")}


def _part_count(dcfg) -> str:
    """``"2 parts"`` or ``"2..8 parts"``: the part counts of a benchmark, for its README.

    Examples:
        >>> from jax_assembly.config import DataConfig
        >>> _part_count(DataConfig(min_parts=2, max_parts=2)), _part_count(DataConfig(min_parts=2, max_parts=8))
        ('2 parts', '2..8 parts')
    """
    lo, hi = dcfg.min_parts, dcfg.max_parts
    return f"{lo} parts" if lo == hi else f"{lo}..{hi} parts"


def reference_outputs(params, config, pts_PxNx3, mask_P) -> dict:
    """What ``reference.npz`` stores for a checkpoint on the fixed input: the poses of
    :func:`jax_assembly.assemble` (``rot``, ``trans``) and the network's own poses before any
    geometric solve or object stage (``net_rot``, ``net_trans``; the same poses for a model
    without those stages). The tests hold the network's poses to float32 roundings and the
    solved ones to the metric's threshold, since the solve's discrete choices (top-K contact
    points, the best of many starts) may flip under a rounding."""
    R, t = assemble(params, pts_PxNx3, mask_P, config)
    net = jax.jit(lambda p, x, m: forward(p, x, m, config, refine=False))(
        params, jnp.asarray(pts_PxNx3, jnp.float32)[None], jnp.asarray(mask_P, bool)[None])
    return {"rot": np.asarray(R), "trans": np.asarray(t),
            "net_rot": np.asarray(net["rot"][0]), "net_trans": np.asarray(net["trans"][0])}


def _write_reference(dest: str) -> None:
    """``reference.npz``: the fixed input and the outputs of the checkpoint read back from ``dest``."""
    params, config = load_checkpoint(os.path.join(dest, "checkpoint"))
    pts, mask = pretrained.reference_input(config)
    np.savez(os.path.join(dest, "reference.npz"), points=pts, mask=mask, **reference_outputs(params, config, pts, mask))


def _write_samples(dest: str, samples: dict) -> None:
    missing = [k for k in SAMPLE_KEYS if k not in samples]
    if missing:
        raise KeyError(f"samples lack {', '.join(missing)} (need {', '.join(SAMPLE_KEYS)})")
    np.savez_compressed(os.path.join(dest, "samples.npz"), **{k: np.asarray(samples[k]) for k in SAMPLE_KEYS})


def pick_samples(config, split: str = "test", per_category: int = 2, seed: int = 2024, root: str | None = None):
    """The first ``per_category`` samples of every category of ``split`` of the configured
    benchmark (in the split's order), drawn as the loader draws them (epoch 0, full SO(3)
    input rotations, ``seed``): a batch with :data:`SAMPLE_KEYS`. ``root``: the benchmark's
    folder instead of ``config.data.root``."""
    import dataclasses

    from .data import open_split

    dcfg = config.data if root is None else dataclasses.replace(config.data, root=root)
    ds = open_split(dcfg, split, seed=seed, rotation="so3")
    picked, seen = [], {}
    for i, rec in enumerate(ds.records):
        if seen.get(rec.category, 0) < per_category:
            seen[rec.category] = seen.get(rec.category, 0) + 1
            picked.append(i)
    return ds.batch(np.array(picked), epoch=0)


def export_samples(name: str, split: str = "test", per_category: int = 2, seed: int = 2024,
                   data_root: str | None = None, root: str | None = None) -> str:
    """Re-write ``samples.npz`` (:func:`pick_samples` of the checkpoint's own benchmark) and
    ``reference.npz`` of the shipped checkpoint ``name`` (under ``root`` instead of the
    package's ``pretrained/``), leaving the checkpoint itself as it is: after the benchmark
    is regenerated, the stored samples are drawn again from its held-out split. Returns
    the checkpoint's folder."""
    dest = os.path.join(root or os.path.dirname(os.path.abspath(pretrained.__file__)), name)
    _, config = load_checkpoint(os.path.join(dest, "checkpoint"))
    _write_samples(dest, pick_samples(config, split, per_category, seed, root=data_root))
    _write_reference(dest)
    return dest


def main(argv=None):
    import argparse

    p = argparse.ArgumentParser(
        prog="python -m jax_assembly.train.export",
        description="Re-draw the stored samples (samples.npz) and the reference outputs (reference.npz) of "
                    "shipped checkpoints from their benchmark's held-out split; the checkpoints are not changed.")
    p.add_argument("names", nargs="+", help="shipped checkpoint names (e.g. mating fracture)")
    p.add_argument("--data-root", help="benchmark folder (default: each checkpoint's data.root, from the "
                   "repository root)")
    p.add_argument("--root", help="folder holding the checkpoints (default: the package's pretrained/)")
    p.add_argument("--split", default="test")
    p.add_argument("--per-category", type=int, default=2)
    p.add_argument("--seed", type=int, default=2024)
    args = p.parse_args(argv)
    for name in args.names:
        print(export_samples(name, args.split, args.per_category, args.seed, data_root=args.data_root,
                           root=args.root))


if __name__ == "__main__":
    main()
