"""`bin/train --config configs/no_corr.py[:BASE]`, or by name `bin/train --config no_corr[:BASE]`: the
paper's "w/o Corr" ablation (no part correlation).

Default BASE: mating_paper (jax_assembly.presets.ablation_base: the CPU recipe `mating` where it has
what the ablation removes, else the paper's `mating_paper`). Other bases: fracture_paper (the recipe
presets already train without it: naming one is an error). Runtime and result: see
jax_assembly.presets.ablation.
"""
from jax_assembly import presets


def get_config(base=None):
    return presets.ablation(base, "no_corr")
