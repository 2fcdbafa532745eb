"""`bin/train --config configs/fracture_register.py`, or by name `bin/train --config fracture_register`: runtime and result in jax_assembly.presets.fracture_register."""
from jax_assembly import presets


def get_config():
    return presets.get("fracture_register")
