"""Checkpoints shipped with the package, usable by name: ``ja.load_checkpoint("mating")``,
``bin/assemble --checkpoint fracture``. Each lives in ``jax_assembly/pretrained/<name>/``
with its config, training command and evaluation table (``README.md``)."""
from __future__ import annotations

import os

__all__ = ["available", "pretrained_path", "reference_input", "export_checkpoint", "DEFAULT"]

_HERE = os.path.dirname(os.path.abspath(__file__))
DEFAULT = "fracture"


def available() -> list:
    """Names of the shipped checkpoints."""
    return sorted(d for d in os.listdir(_HERE) if os.path.isfile(os.path.join(_HERE, d, "README.md")))


def pretrained_path(name: str) -> str:
    """Checkpoint directory of a shipped name, or ``FileNotFoundError`` listing the names."""
    path = os.path.join(_HERE, name, "checkpoint")
    if not name or os.sep in name or not os.path.isdir(path):
        raise FileNotFoundError(f"no checkpoint at {name!r} and no shipped checkpoint of that name "
                                f"(shipped: {', '.join(available()) or 'none'})")
    return path


def reference_input(config, seed: int = 0):
    """The fixed input of a shipped checkpoint's reference test: ``max_parts`` random
    anisotropic parts (the last one padded), ``[P, N, 3]`` and ``[P]``."""
    import numpy as np

    rng = np.random.default_rng(seed)
    P, N = config.data.max_parts, config.data.num_points
    pts = rng.normal(size=(P, N, 3)) * [0.2, 0.1, 0.05] + rng.normal(size=(P, 1, 3)) * 0.3
    mask = np.arange(P) < max(P - 1, 2)
    return pts.astype(np.float32), mask


def export_checkpoint(workdir: str, name: str, command: str, results_json: str | None = None,
                      note: str = "") -> str:
    """Ship a trained run as ``jax_assembly/pretrained/<name>/``: inference parameters
    (encoder, correlation, pose head; no decoder or discriminator), the config, a README
    with the command and the evaluation table, and ``reference.npz`` (a fixed input and
    the outputs the checkpoint must reproduce)."""
    import json
    import shutil

    import numpy as np

    import jax_assembly as ja
    from ..train.checkpoint import load_checkpoint, resolve_checkpoint_dir, save_params
    from ..train.evaluate import TABLE_COLUMNS

    params, config = load_checkpoint(workdir)
    step = os.path.basename(resolve_checkpoint_dir(workdir))
    keep = {k: v for k, v in params["gen"].items() if k in ("encoder", "g_proj", "head")}
    dest = os.path.join(_HERE, name)
    if os.path.exists(dest):
        shutil.rmtree(dest)
    save_params(os.path.join(dest, "checkpoint"), {"gen": keep}, config)
    pts, mask = reference_input(config)
    R, t = ja.assemble({"gen": keep}, pts, mask, config)
    np.savez(os.path.join(dest, "reference.npz"), points=pts, mask=mask, rot=np.asarray(R), trans=np.asarray(t))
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
        lines += ["Validation (`bin/eval`, full SO(3) input rotations):", "", head, sep, row("overall", res["overall"])]
        lines += [row(c, v) for c, v in res["per_category"].items()]
    with open(os.path.join(dest, "README.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    return dest
