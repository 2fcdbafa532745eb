"""`bin/train --config configs/mating_paper.py`, or by name `bin/train --config mating_paper`: the paper's architecture, runtime and result in jax_assembly.presets.mating_paper."""
from jax_assembly import presets


def get_config():
    return presets.get("mating_paper")
