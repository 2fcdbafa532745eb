"""`bin/train --config configs/mating.py`, or by name `bin/train --config mating`: runtime and result in jax_assembly.presets.mating."""
from jax_assembly import presets


def get_config():
    return presets.get("mating")
