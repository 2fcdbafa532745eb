"""`bin/train --config configs/mating_object.py`, or by name `bin/train --config mating_object`: runtime and result in jax_assembly.presets.mating_object."""
from jax_assembly import presets


def get_config():
    return presets.get("mating_object")
