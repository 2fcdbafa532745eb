"""jax_assembly: SE(3)-equivariant geometric shape assembly in JAX.

Public API::

    import jax_assembly as ja
    params = ja.init_params(key, config)
    rotations, translations = ja.assemble(params, parts_BxPxNx3, mask_BxP, config)
    params, config = ja.load_checkpoint("mating")   # a shipped checkpoint, or a run directory

Submodules and the functions above are imported lazily, so that e.g. the data
package's worker processes do not pay for importing jax.
"""
import importlib
from typing import TYPE_CHECKING

from .config import Config, DataConfig, LossConfig, ModelConfig, TrainConfig  # noqa: F401
from .presets import default_config  # noqa: F401

__version__ = "0.1.0"

_SUBMODULES = ("batch", "batch_norm", "data", "geometry", "graph", "losses", "metrics", "model", "ops", "plots", "presets",
               "release", "render", "solve", "testing", "train", "vn", "pretrained")
_TOOLS = ("bench", "cli")  # command-line tools: importable, not part of the public API
_FUNCTIONS = {
    "assemble": "model", "init_params": "model", "forward": "model",
    "load_checkpoint": "train.checkpoint", "compiler_options": "_jit",
}

__all__ = ["Config", "DataConfig", "LossConfig", "ModelConfig", "TrainConfig", "default_config",
           *_FUNCTIONS, *_SUBMODULES]

if TYPE_CHECKING:  # what the lazy loader below provides, spelled out for type checkers and IDEs
    from . import (batch, batch_norm, data, geometry, graph, losses, metrics, model, ops, plots,  # noqa: F401
                   presets, pretrained, release, render, solve, testing, train, vn)
    from ._jit import compiler_options  # noqa: F401
    from .model import assemble, forward, init_params  # noqa: F401
    from .train.checkpoint import load_checkpoint  # noqa: F401


def __getattr__(name):
    if name in _FUNCTIONS:
        return getattr(importlib.import_module(f".{_FUNCTIONS[name]}", __name__), name)
    if name in _SUBMODULES or name in _TOOLS:
        return importlib.import_module(f".{name}", __name__)
    raise AttributeError(f"module 'jax_assembly' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(__all__))
