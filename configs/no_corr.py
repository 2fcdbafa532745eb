"""`bin/train --config configs/no_corr.py[:BASE]` (BASE: mating_paper (default) or fracture_paper; the
CPU recipe presets already train without the part correlation):
see jax_assembly.presets.ablation."""
from jax_assembly import presets


def get_config(base="mating_paper"):
    return presets.ablation(base, "no_corr")
