"""jax_assembly: SE(3)-equivariant geometric shape assembly in JAX."""
__version__ = "0.1.0"

from . import geometry, graph, vn  # noqa: F401
