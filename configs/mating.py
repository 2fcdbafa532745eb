"""`bin/train --config configs/mating.py`: see jax_assembly.presets.mating."""
from jax_assembly import presets


def get_config():
    return presets.get("mating")
