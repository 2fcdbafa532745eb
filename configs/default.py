"""`bin/train --config configs/default.py`, or by name `bin/train --config default`: runtime and result in jax_assembly.presets.default."""
from jax_assembly import presets


def get_config():
    return presets.get("default")
