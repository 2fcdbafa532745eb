"""`bin/train --config configs/fracture.py`, or by name `bin/train --config fracture`: runtime and result in jax_assembly.presets.fracture."""
from jax_assembly import presets


def get_config():
    return presets.get("fracture")
