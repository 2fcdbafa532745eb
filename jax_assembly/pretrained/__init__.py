"""Checkpoints shipped with the package, usable by name: ``ja.load_checkpoint("mating")``,
``bin/assemble --checkpoint fracture``. Each lives in ``jax_assembly/pretrained/<name>/``
with its config, training command and evaluation table (``README.md``); they are written by
:func:`jax_assembly.train.export.export_checkpoint`. This module imports nothing from the package."""
from __future__ import annotations

import os

__all__ = ["available", "pretrained_path", "reference_input", "DEFAULT"]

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
