"""`bin/train --config configs/fracture20.py`: see jax_assembly.presets.fracture20."""
from jax_assembly import presets


def get_config():
    return presets.get("fracture20")
