"""`bin/train --config configs/smoke.py`, or by name `bin/train --config smoke`: runtime and result in jax_assembly.presets.smoke."""
from jax_assembly import presets


def get_config():
    return presets.get("smoke")
