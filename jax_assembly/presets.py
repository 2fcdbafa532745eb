"""Named configurations: the benchmarks, the paper's ablations, a non-equivariant
baseline and a tiny smoke config. ``configs/*.py`` are thin ``get_config()`` wrappers
around these, so the same names work with ``bin/train --config configs/NAME.py`` and
in code (``presets.get("mating")``).

Budgets are sized for a 2-core CPU; see the README for what each reaches.
"""
from __future__ import annotations

import dataclasses

from .config import Config, DataConfig, LossConfig, ModelConfig, TrainConfig

__all__ = ["NAMES", "ABLATIONS", "default", "mating", "fracture", "fracture20", "smoke", "ablation", "get"]

ABLATIONS = ("no_corr", "no_te", "no_adv", "baseline")


def _replace(config: Config, **sections) -> Config:
    return dataclasses.replace(config, **{k: dataclasses.replace(getattr(config, k), **v) for k, v in sections.items()})


def _benchmark(name, task, max_parts, batch_size, cuts_per_shape) -> Config:
    # the release's optimiser (Adam 1e-3, cosine decay) with a short warm-up and clipping
    return Config(
        name=name,
        data=DataConfig(task=task, num_shapes=280, cuts_per_shape=cuts_per_shape, min_parts=2, max_parts=max_parts,
                        batch_size=batch_size),
        train=TrainConfig(steps=6000, lr=1e-3, disc_lr=1e-4, schedule="cosine", warmup_steps=100, clip_norm=1.0,
                          eval_every=1000, ckpt_every=500),
    )


def mating() -> Config:
    """Synthetic two-part mating (NSM-style heightfield cuts)."""
    return _benchmark("mating", "mating", max_parts=2, batch_size=16, cuts_per_shape=8)


def fracture() -> Config:
    """Synthetic multi-part fractures, 2..8 pieces (the public release's protocol)."""
    return _benchmark("fracture", "fracture", max_parts=8, batch_size=4, cuts_per_shape=8)


def fracture20() -> Config:
    """Synthetic multi-part fractures, 2..20 pieces (the Breaking Bad benchmark's protocol)."""
    c = _replace(fracture(), data=dict(min_parts=2, max_parts=20, batch_size=2, subset="fracture20"))
    return dataclasses.replace(c, name="fracture20")


def default() -> Config:
    """The embedded default of ``bin/train``: a small mating run that finishes, data
    generation included, in <= 20 minutes on a 2-core laptop."""
    c = mating()
    return dataclasses.replace(
        _replace(c, data=dict(num_shapes=56, cuts_per_shape=4, subset="mating_small", num_points=256, batch_size=8),
                 train=dict(steps=600, eval_every=200, ckpt_every=200, warmup_steps=50)),
        name="default")


def smoke() -> Config:
    """Tiny everything, for tests: a few seconds per step budget on 2 cores."""
    model = ModelConfig(k=6, edge_channels=4, feat_dim=8, regressor_widths=(32, 16), head_hidden=16,
                        vn_head_channels=(8, 4), recon_points=16, recon_widths=(16,), disc_widths=(8, 16),
                        disc_points=64, dgcnn_channels=8)
    return Config(
        name="smoke", model=model,
        data=DataConfig(task="mating", root="data/smoke", num_shapes=28, cuts_per_shape=1, val_fraction=0.5,
                        min_parts=2, max_parts=2,
                        num_points=32, batch_size=4, eval_batch_size=4),
        train=TrainConfig(steps=4, lr=1e-3, log_every=2, eval_every=2, ckpt_every=2),
    )


def ablation(base: str, which: str) -> Config:
    """The paper's ablations (``no_corr``, ``no_te``, ``no_adv``) or the non-equivariant
    ``baseline`` (plain DGCNN encoder) of a named base config."""
    c = get(base)
    changes = {
        "no_corr": dict(corr=False),
        "no_te": dict(te=False),
        "no_adv": dict(adv=False),
        "baseline": dict(encoder="dgcnn"),
    }
    if which not in changes:
        raise ValueError(f"unknown ablation {which!r}; expected one of {ABLATIONS}")
    return dataclasses.replace(_replace(c, model=changes[which]), name=f"{c.name}_{which}")


_BASES = {"default": default, "mating": mating, "fracture": fracture, "fracture20": fracture20, "smoke": smoke}
NAMES = tuple(_BASES)


def get(name: str) -> Config:
    """A preset by name (``mating``, ``fracture``, ``..._no_corr``, ``..._baseline`` ...)."""
    if name in _BASES:
        return _BASES[name]()
    for which in ABLATIONS:
        if name.endswith("_" + which) and name[: -len(which) - 1] in _BASES:
            return ablation(name[: -len(which) - 1], which)
    raise KeyError(f"unknown preset {name!r}; expected one of {NAMES} or <base>_<{'|'.join(ABLATIONS)}>")
