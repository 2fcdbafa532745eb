"""`bin/train --config configs/probe.py`, or by name `bin/train --config probe`: the overfit probe, runtime and result in jax_assembly.presets.probe.

On another Breaking-Bad-layout folder (its train split, no generation):
    bin/train --config configs/probe.py --set data.root=R --set data.subset=S --set data.generate=False
"""
from jax_assembly import presets


def get_config():
    return presets.get("probe")
