"""Checkpoints shipped with the package, usable by name: ``ja.load_checkpoint("mating")``,
``bin/assemble --checkpoint fracture``. Each lives in ``jax_assembly/pretrained/<name>/``
with its config, training command and evaluation table (``README.md``); they are written by
:func:`jax_assembly.train.export.export_checkpoint`. This module imports nothing from the package."""
from __future__ import annotations

import json
import os

__all__ = ["available", "pretrained_path", "reference_input", "DEFAULT", "BEST_FIRST", "parts_range", "best_for"]

_HERE = os.path.dirname(os.path.abspath(__file__))
DEFAULT = "fracture"
BEST_FIRST = ("mating_object", "mating_contact", "mating", "fracture_register", "fracture")
"""The shipped checkpoints, best first where their part counts overlap: by PA* on generator 1.3's
test split (two parts: ``mating_object`` 62.64 %, ``mating_contact`` 55.26 %, ``mating`` 32.44 %;
2..8 pieces: ``fracture_register`` 5.06 %, ``fracture`` 2.00 %; the README's table). What
:func:`best_for` (and so ``bin/assemble`` without ``--checkpoint``) picks."""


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


def parts_range(name: str) -> tuple:
    """``(min_parts, max_parts)`` a shipped checkpoint was trained for (its stored config's
    ``data`` section), read without loading its parameters."""
    with open(os.path.join(pretrained_path(name), "config", "metadata"), encoding="utf-8") as fh:
        data = json.load(fh)["data"]
    return int(data["min_parts"]), int(data["max_parts"])


def best_for(num_parts: int):
    """The best shipped checkpoint for an object of ``num_parts`` parts: the first of
    :data:`BEST_FIRST` (then any other shipped one, by name) that is shipped and takes that many
    (its ``max_parts`` at least ``num_parts``; fewer fill the rest of its slots with padding);
    ``None`` when every shipped one takes fewer."""
    shipped = available()
    order = [n for n in BEST_FIRST if n in shipped] + [n for n in shipped if n not in BEST_FIRST]
    for name in order:
        if num_parts <= parts_range(name)[1]:
            return name
    return None


def reference_input(config, seed: int = 0):
    """The fixed input of a shipped checkpoint's reference test: ``max_parts`` random
    anisotropic parts (the last one padded), ``[P, N, 3]`` and ``[P]``."""
    import numpy as np

    rng = np.random.default_rng(seed)
    P, N = config.data.max_parts, config.data.num_points
    pts = rng.normal(size=(P, N, 3)) * [0.2, 0.1, 0.05] + rng.normal(size=(P, 1, 3)) * 0.3
    mask = np.arange(P) < max(P - 1, 2)
    return pts.astype(np.float32), mask
