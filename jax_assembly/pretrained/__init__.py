"""Checkpoints shipped with the package, usable by name: ``ja.load_checkpoint("mating")``,
``bin/assemble --checkpoint fracture``. Each lives in ``jax_assembly/pretrained/<name>/``
with its config, training command and evaluation table (``README.md``)."""
from __future__ import annotations

import os

__all__ = ["available", "pretrained_path", "DEFAULT"]

_HERE = os.path.dirname(os.path.abspath(__file__))
DEFAULT = "fracture"


def available() -> list:
    """Names of the shipped checkpoints."""
    return sorted(d for d in os.listdir(_HERE) if os.path.isfile(os.path.join(_HERE, d, "README.md")))


def pretrained_path(name: str) -> str:
    """Directory of a shipped checkpoint, or ``FileNotFoundError`` listing the names."""
    path = os.path.join(_HERE, name)
    if not name or os.sep in name or not os.path.isdir(path):
        raise FileNotFoundError(f"no checkpoint at {name!r} and no shipped checkpoint of that name "
                                f"(shipped: {', '.join(available()) or 'none'})")
    return path
