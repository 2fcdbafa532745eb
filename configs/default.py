"""`bin/train --config configs/default.py`: see jax_assembly.presets.default."""
from jax_assembly import presets


def get_config():
    return presets.get("default")
