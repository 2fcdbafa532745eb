"""Ship a trained run as a named checkpoint of the package (``jax_assembly/pretrained/<name>/``)."""
from __future__ import annotations

import json
import os
import shutil

import numpy as np

from .. import pretrained
from ..batch import BATCH_KEYS
from ..model import assemble
from .checkpoint import load_checkpoint, resolve_checkpoint_dir, save_params
from .evaluate import TABLE_COLUMNS

__all__ = ["export_checkpoint"]


def export_checkpoint(workdir: str, name: str, command: str, results_json: str | None = None,
                      note: str = "", root: str | None = None, samples: dict | None = None) -> str:
    """Ship a trained run as ``jax_assembly/pretrained/<name>/``: inference parameters
    (encoder, correlation, pose head; no decoder or discriminator), the config, a README
    with the command and the evaluation table, and ``reference.npz`` (a fixed input and
    the outputs the checkpoint must reproduce). ``root``: write under this folder instead of
    the package's ``pretrained/`` (returns the written ``<root>/<name>``). ``samples``: a batch
    of held-out objects (:data:`jax_assembly.batch.BATCH_KEYS` and ``category``) stored as
    ``samples.npz``, on which the shipped-weights test checks the model against chance."""
    params, config = load_checkpoint(workdir)
    step = os.path.basename(resolve_checkpoint_dir(workdir))
    keep = {k: v for k, v in params["gen"].items() if k in ("encoder", "g_proj", "head")}
    dest = os.path.join(root or os.path.dirname(os.path.abspath(pretrained.__file__)), name)
    if os.path.exists(dest):
        shutil.rmtree(dest)
    save_params(os.path.join(dest, "checkpoint"), {"gen": keep}, config)
    pts, mask = pretrained.reference_input(config)
    R, t = assemble({"gen": keep}, pts, mask, config)
    np.savez(os.path.join(dest, "reference.npz"), points=pts, mask=mask, rot=np.asarray(R), trans=np.asarray(t))
    if samples is not None:
        np.savez_compressed(os.path.join(dest, "samples.npz"),
                            **{k: np.asarray(samples[k]) for k in BATCH_KEYS + ("category",)})
    lines = [f"# Shipped checkpoint `{name}`", "",
             f"Config `{config.name}` (rot_head={config.model.rot_head}, encoder={config.model.encoder}); "
             f"the checkpoint of step {step} of a {config.train.steps}-step run on the synthetic "
             f"`{config.data.subset_name}` benchmark "
             f"({config.data.min_parts}..{config.data.max_parts} parts, {config.data.num_points} points per part).",
             "", "Training command (from the repository root):", "", "    " + command, ""]
    if note:
        lines += [note, ""]
    if results_json:
        res = json.load(open(results_json))
        head = "| | " + " | ".join(t for _, t, _ in TABLE_COLUMNS) + " |"
        sep = "|---" * (len(TABLE_COLUMNS) + 1) + "|"
        row = lambda label, r: f"| {label} | " + " | ".join(f"{r[k] * s:.2f}" for k, _, s in TABLE_COLUMNS) + " |"
        split = res.get("meta", {}).get("split", "val")
        lines += [f"`bin/eval --split {split}` (full SO(3) input rotations):", "", head, sep,
                  row("overall", res["overall"])]
        lines += [row(c, v) for c, v in res["per_category"].items()]
    with open(os.path.join(dest, "README.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    return dest
