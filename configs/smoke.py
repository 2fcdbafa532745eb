"""`bin/train --config configs/smoke.py`: see jax_assembly.presets.smoke."""
from jax_assembly import presets


def get_config():
    return presets.get("smoke")
