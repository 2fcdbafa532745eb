"""`bin/train --config configs/mating_contact.py`, or by name `bin/train --config mating_contact`: runtime and result in jax_assembly.presets.mating_contact."""
from jax_assembly import presets


def get_config():
    return presets.get("mating_contact")
