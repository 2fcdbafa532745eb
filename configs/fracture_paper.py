"""`bin/train --config configs/fracture_paper.py`, or by name `bin/train --config fracture_paper`: the paper's architecture, runtime and result in jax_assembly.presets.fracture_paper."""
from jax_assembly import presets


def get_config():
    return presets.get("fracture_paper")
