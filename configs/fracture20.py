"""`bin/train --config configs/fracture20.py`, or by name `bin/train --config fracture20`: runtime and result in jax_assembly.presets.fracture20."""
from jax_assembly import presets


def get_config():
    return presets.get("fracture20")
