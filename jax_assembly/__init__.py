"""jax_assembly: SE(3)-equivariant geometric shape assembly in JAX.

Public API::

    import jax_assembly as ja
    params = ja.init_params(key, config)
    rotations, translations = ja.assemble(params, parts_BxPxNx3, mask_BxP, config)
"""
__version__ = "0.1.0"

from . import config, geometry, graph, vn  # noqa: F401
from .config import Config, DataConfig, LossConfig, ModelConfig, TrainConfig, default_config  # noqa: F401
from .model import assemble, forward, init_params  # noqa: F401
