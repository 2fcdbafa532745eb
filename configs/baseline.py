"""`bin/train --config configs/baseline.py[:BASE]`, or by name `bin/train --config baseline[:BASE]`:
the network without its equivariance (the recipe on raw coordinates; a plain DGCNN for the paper's
VN-DGCNN).

Default BASE: mating (jax_assembly.presets.ablation_base: the CPU recipe `mating` where it has what
the ablation removes, else the paper's `mating_paper`). Other bases: fracture, fracture20, default,
mating_paper, fracture_paper. Runtime and result: see jax_assembly.presets.ablation.
"""
from jax_assembly import presets


def get_config(base=None):
    return presets.ablation(base, "baseline")
