"""`bin/train --config configs/fracture.py`: see jax_assembly.presets.fracture."""
from jax_assembly import presets


def get_config():
    return presets.get("fracture")
