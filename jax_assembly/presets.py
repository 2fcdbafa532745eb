"""Named configurations: the benchmarks with the CPU recipe and with the paper's architecture,
the paper's ablations, a non-equivariant baseline, the overfit probe and a tiny smoke config. ``configs/*.py`` are thin ``get_config()`` wrappers
around these, so the same names work with ``bin/train --config configs/NAME.py`` and
in code (``presets.get("mating")``).

Budgets are sized for a 2-core CPU. Each preset's docstring gives its expected training time
on the 2-core development machine (no GPU) and what it reaches, with the results file that
backs the figure (docs/results/; on generator 1.2's test split unless said);
``bin/train --config NAME`` runs a preset by name, from any directory.

The ablations (``no_corr``, ``no_te``, ``no_adv``, ``baseline``) follow one rule for their
default base (:func:`ablation_base`): the CPU recipe ``mating`` where the recipe has what the
ablation removes, else the paper's architecture ``mating_paper``. The recipe keeps its
equivariance, so ``baseline`` ablates ``mating``; it has no part correlation, translation
embedding or adversarial loss, so ``no_corr``, ``no_te`` and ``no_adv`` ablate
``mating_paper``. ``NAME:BASE`` (``no_te:fracture_paper``) names another base.
"""
from __future__ import annotations

import dataclasses

from .config import Config, DataConfig, LossConfig, ModelConfig, TrainConfig

__all__ = ["NAMES", "default_config", "ABLATIONS", "RECIPE_MODEL", "RECIPE_LOSS", "PAPER_MODEL", "CONTACT_REFINE", "default",
           "mating", "mating_contact", "mating_object",
           "fracture", "fracture20", "mating_paper", "fracture_paper", "smoke", "probe", "ablation", "ablation_base",
           "get", "from_spec"]

ABLATIONS = ("no_corr", "no_te", "no_adv", "baseline")
MATING_STEPS = 24000
FRACTURE_STEPS = 4500


def _replace(config: Config, **sections) -> Config:
    return dataclasses.replace(config, **{k: dataclasses.replace(getattr(config, k), **v) for k, v in sections.items()})


RECIPE_MODEL = ModelConfig(encoder="fa", k=16, feat_dim=64, fa_channels=32, fa_width=128, rot_head="vn_svd",
                           head_trans="vector", vn_head_channels=(64, 32), corr=False, te=False,
                           te_frame="assembled", adv=False, recon=False)
"""The architecture that learns on a CPU (see docs/model.md and docs/research/probe.md): the frame-averaged
point encoder, an equivariant SVD rotation head whose translation is an equivariant vector, at
512 points per part and widths 32/128 (the probe's candidate "more points at fewer channels"),
without the paper's part correlation (on the probe it passes on only 4 vectors of each part's
feature and halves the translation's progress; ``--set model.corr=True`` brings it back, with
``model.corr_residual=True`` added to ``F_i`` rather than replacing it). It trains on the pose losses alone, with the
translation distance term (:data:`RECIPE_LOSS`): the translation embedding (compared in the
assembled frame), the adversarial loss and the reconstruction branch are switched on with
``--set model.te=True`` etc."""

RECIPE_LOSS = dict(trans_dist=1.0)
"""The recipe's loss weights on top of the paper's: the translation distance (not squared), whose
gradient does not vanish as the error shrinks (probe: PA 59 -> 78 % at 300 steps)."""

PAPER_MODEL = ModelConfig()
"""The paper's architecture with the release's widths: VN-DGCNN, MLP pose regressor."""


REVOLUTION = ("Bowl", "Cup", "Vase", "Bottle", "WineGlass", "Plate", "Jar", "Ring")
"""jax_assembly.data.shapes.REVOLUTION_CATEGORIES (not imported: it would load the mesh libraries)."""


def _benchmark(name, task, max_parts, batch_size, cuts_per_shape, model, steps) -> Config:
    # Adam 1e-3 with cosine decay (the release's optimiser), a short warm-up and clipping; the
    # recipe's pose losses ignore the arbitrary azimuth of surfaces of revolution
    return Config(
        name=name, model=model,
        loss=LossConfig(**(dict(RECIPE_LOSS, azimuth_free=REVOLUTION) if model.encoder == "fa" else {})),
        data=DataConfig(task=task, num_shapes=280, cuts_per_shape=cuts_per_shape, min_parts=2, max_parts=max_parts,
                        batch_size=batch_size, num_points=512),
        train=TrainConfig(steps=steps, lr=1e-3, disc_lr=1e-4, schedule="cosine", warmup_steps=100, clip_norm=1.0,
                          eval_every=500, ckpt_every=250),
    )


def mating() -> Config:
    """Synthetic two-part mating (NSM-style heightfield cuts), the CPU recipe.

    Expected: 24000 steps, about 92 minutes of training at 0.23 s per step on 2 cores (data
    generation, about 5 minutes, on first use). This is the run shipped as ``mating``: test PA
    21.8 %, PA* 34.5 %, GD 1.73 rad (docs/results/shipped/mating/mating_24k.test.json); on
    generator 1.3's test split PA 20.5 %, PA* 32.4 %, GD 1.73 rad (mating_24k.gen13.test.json)."""
    return _benchmark("mating", "mating", 2, 8, 8, RECIPE_MODEL, steps=MATING_STEPS)


def fracture() -> Config:
    """Synthetic multi-part fractures, 2..8 pieces (the public release's protocol), the CPU recipe.

    Expected: 4500 steps at about 0.8 s per step on 2 cores, about an hour. From scratch it
    does not learn at this budget (2000 steps: test PA 0.8 %, chance 0.6 %;
    docs/results/fracture/fracture_v3.test.json). The shipped ``fracture`` model is this preset
    at encoder widths 16/64, warm-started from a mating run (``train.init_from``), 5000 steps
    at peak lr 3e-4, 25 minutes: test PA 4.5 % (generator 1.3's test split: 4.4 %;
    docs/results/shipped/fracture/); its command
    is in jax_assembly/pretrained/fracture/README.md."""
    return _benchmark("fracture", "fracture", 8, 4, 8, RECIPE_MODEL, steps=FRACTURE_STEPS)


CONTACT_REFINE = dict(refine_iters=10, refine_fraction=0.3, refine_starts=48)
"""The inference-time refinement of the contact presets (chosen on mating's validation split,
docs/research/together.md): 10 rounds of ICP between the top 30 % contact points of every part,
after a search from 48 turns; training poses the network's own outputs."""


def mating_contact() -> Config:
    """The mating recipe with an MLP contact head (``loss.contact``), warm-started from the shipped
    ``mating`` model (``train.init_partial``: the head starts fresh), and the contact refinement
    with its search at inference (:data:`CONTACT_REFINE`).

    Expected: 14000 steps at about 0.34 s per step on 2 cores, about 80-93 minutes (and the
    ``mating`` data). The shipped ``mating_contact`` is its last checkpoint (trained with the same
    settings given as ``--set``): generator 1.3's test split PA 21.70 %, PA* 55.26 % (the network's
    own poses: 21.25 / 34.45 %); docs/results/together/bench/mating_contact_search48.test.json,
    jax_assembly/pretrained/mating_contact/README.md, docs/research/together.md."""
    c = _replace(mating(), model=dict(contact_head=True, contact_mlp=64, **CONTACT_REFINE), loss=dict(contact=1.0),
                 train=dict(steps=14000, lr=3e-4, eval_every=2000, ckpt_every=500, init_from="mating",
                            init_partial=True))
    return dataclasses.replace(c, name="mating_contact")


OBJECT_STEPS = 10000


def mating_object() -> Config:
    """The object-pose stage of mating (``model.object_pose``): the recipe trained on whole
    assembled objects (``data.whole_object``: one part of 1024 points, 512 per piece, as the
    two posed pieces give it), warm-started from the shipped ``mating`` model. At inference it
    poses the union of the parts as a first stage placed them (``mating_contact``'s network and
    contact refinement), so the assembly's orientation comes from the whole object instead of
    its largest part; ``scripts/together/attach_object_pose.py`` joins the two into one checkpoint.

    Expected: 10000 steps (batch 8 objects) on 2 cores, about 75 minutes at 0.38 s per step
    (and the ``mating`` data): whole-object validation PA 46.4 -> 74.3 %. Joined to the shipped
    ``mating_contact`` with ``model.refine_greedy=True model.refine_overlap=1.0`` (the greedy
    pairwise assembly with its overlap penalty instead of the search part by part) it is the
    shipped ``mating_object``: generator 1.3's test split PA 27.29 % (``mating_contact``:
    21.70 %), PA* 62.64 % (with the search: 25.06 / 55.26 %); docs/results/together/neighbours/,
    docs/research/together.md ("A pose for the assembled object", "Which neighbour a point
    meets")."""
    c = _replace(mating(), data=dict(whole_object=True, num_points=1024),
                 train=dict(steps=OBJECT_STEPS, lr=3e-4, eval_every=2000, ckpt_every=500, init_from="mating"))
    return dataclasses.replace(c, name="mating_object")


def fracture_register() -> Config:
    """The fracture recipe at the shipped widths (16/64) with an MLP contact head
    (``loss.contact``), warm-started from the shipped ``fracture`` model (``train.init_partial``:
    the head starts fresh), and at inference every pair of pieces registered on the predicted
    contact points, the pieces placed along a spanning tree that lays one piece per wall
    (``model.refine_register``, overlap factor 2; docs/research/matching.md, "Registration on
    contact points, without matches").

    Expected: 1500 steps at about 0.5 s per step on 2 cores, about 15 minutes, then the
    evaluation at step 1500 with the registration (224 validation samples at about 4 s each, about
    15 minutes; and the ``fracture`` data). The shipped ``fracture_register`` is the last
    checkpoint of a run with these settings given as ``--set`` on ``--config fracture``; its test
    split figures are in jax_assembly/pretrained/fracture_register/README.md."""
    c = _replace(fracture(), model=dict(fa_channels=16, fa_width=64, contact_head=True, contact_mlp=64,
                                        refine_register=True, refine_overlap=2.0),
                 loss=dict(contact=1.0),
                 train=dict(steps=1500, lr=3e-4, eval_every=1500, ckpt_every=250, init_from="fracture",
                            init_partial=True))
    return dataclasses.replace(c, name="fracture_register")


def fracture20() -> Config:
    """Synthetic multi-part fractures, 2..20 pieces (the Breaking Bad benchmark's protocol).

    Expected: not measured (no run of it was made); batch 2 of up to 20 parts, so a step costs
    about what a fracture step does."""
    c = _replace(fracture(), data=dict(min_parts=2, max_parts=20, batch_size=2, subset="fracture20"))
    return dataclasses.replace(c, name="fracture20")


def mating_paper() -> Config:
    """Two-part mating with the paper's architecture (VN-DGCNN, MLP regressor) at the release's widths.

    Expected: 6000 steps at 3-4.5 s per step on 2 cores, 5-7 hours; not run to the end. At
    250 steps it is at chance (validation GD 2.21 rad, PA 0.7 %;
    docs/results/archive/paper_250/mating.json)."""
    return _benchmark("mating_paper", "mating", 2, 16, 8, PAPER_MODEL, steps=6000)


def fracture_paper() -> Config:
    """Multi-part fractures (2..8) with the paper's architecture at the release's widths.

    Expected: 6000 steps at about 3 s per step on 2 cores, about 5 hours; not run to the end.
    At 250 steps it is at chance (validation GD 2.17 rad, PA 0.5 %;
    docs/results/archive/paper_250/fracture.json)."""
    return _benchmark("fracture_paper", "fracture", 8, 4, 8, PAPER_MODEL, steps=6000)


def default() -> Config:
    """The embedded default of ``bin/train``: a small mating run that finishes, data
    generation included, in <= 20 minutes on a 2-core laptop.

    Expected: 600 steps of the recipe at 256 points (about 0.2 s per step on 2 cores, a few
    minutes) after about half a minute of data generation. It shows the whole pipeline and is
    far too short to assemble held-out objects."""
    c = mating()
    return dataclasses.replace(
        _replace(c, data=dict(num_shapes=56, cuts_per_shape=4, subset="mating_small", num_points=256, batch_size=8),
                 train=dict(steps=600, eval_every=200, ckpt_every=200, warmup_steps=50)),
        name="default")


def default_config() -> Config:
    """The embedded default of ``bin/train`` (:func:`default`): a small synthetic two-part
    mating run sized for a 2-core laptop."""
    return default()


def smoke() -> Config:
    """Tiny everything, for tests: a few seconds per step budget on 2 cores.

    Expected: 4 steps, seconds; the numbers mean nothing."""
    model = ModelConfig(k=6, edge_channels=4, feat_dim=8, regressor_widths=(32, 16), head_hidden=16,
                        vn_head_channels=(8, 4), recon_points=16, recon_widths=(16,), disc_widths=(8, 16),
                        disc_points=64, dgcnn_channels=8)
    return Config(
        name="smoke", model=model,
        data=DataConfig(task="mating", root="data/smoke", num_shapes=28, cuts_per_shape=1, val_fraction=0.5,
                        test_fraction=0.0,
                        min_parts=2, max_parts=2,
                        num_points=32, batch_size=4, eval_batch_size=4),
        train=TrainConfig(steps=4, lr=1e-3, log_every=2, eval_every=2, ckpt_every=2),
    )


def probe() -> Config:
    """The overfit probe: memorise 8 two-part samples of 2 objects (a Bracket and a Mug, which
    are not surfaces of revolution) under fresh point samples and SO(3) rotations every epoch,
    evaluated on the same objects with other samples and rotations (``data.eval_split="train"``).

    ``--set data.root=R --set data.subset=S --set data.generate=False`` runs it on the train
    split of any Breaking-Bad-layout folder instead.

    Expected: 1000 steps, 4-6 minutes on 2 cores; on fresh samples and rotations of its two
    objects GD 0.10 rad, PA 100 % (docs/results/probe/translation/n512_nocorr_tdist_1000.json).
    """
    model = RECIPE_MODEL
    return Config(
        name="probe", model=model,
        data=DataConfig(task="mating", root="data/probe", subset="probe", categories=("Bracket", "Mug"),
                        num_shapes=2, cuts_per_shape=4, val_fraction=0.0, test_fraction=0.0, min_parts=2,
                        max_parts=2, num_points=512, batch_size=8, eval_batch_size=8, eval_split="train"),
        loss=LossConfig(recon=0.0, embed=0.0, adv=0.0, **RECIPE_LOSS),
        train=TrainConfig(steps=1000, lr=1e-3, schedule="cosine", warmup_steps=50, log_every=25, eval_every=250,
                          ckpt_every=250),
    )


def ablation_base(which: str) -> str:
    """The default base of an ablation: ``mating`` (the CPU recipe) where the recipe has what
    ``which`` removes, else ``mating_paper``. ``baseline`` -> ``mating``; ``no_corr``,
    ``no_te``, ``no_adv`` -> ``mating_paper`` (the recipe trains without all three)."""
    if which not in ABLATIONS:
        raise ValueError(f"unknown ablation {which!r}; expected one of {ABLATIONS}")
    flag = {"no_corr": "corr", "no_te": "te", "no_adv": "adv"}.get(which)
    return "mating_paper" if flag and not getattr(RECIPE_MODEL, flag) else "mating"


def ablation(base: str | None, which: str) -> Config:
    """The paper's ablations (``no_corr``, ``no_te``, ``no_adv``) or the non-equivariant
    ``baseline`` (the recipe's encoder on raw coordinates, or a plain DGCNN for the paper's
    VN-DGCNN) of a named base config; ``base=None``: :func:`ablation_base`.

    Expected: the base's runtime; ``baseline`` steps run about 3x faster than the recipe's
    and it stays at chance (2000 steps: test PA 0.3 %,
    docs/results/recipe_table/baseline.test.json)."""
    base = base or ablation_base(which)
    c = get(base)
    changes = {
        "no_corr": dict(corr=False),
        "no_te": dict(te=False),
        "no_adv": dict(adv=False),
        # the same network without its equivariance: the frame-averaged encoder on raw
        # coordinates, or the paper's VN-DGCNN replaced by a plain DGCNN
        "baseline": dict(frame="none") if c.model.encoder == "fa" else dict(encoder="dgcnn"),
    }
    if which not in changes:
        raise ValueError(f"unknown ablation {which!r}; expected one of {ABLATIONS}")
    flag = {"no_corr": "corr", "no_te": "te", "no_adv": "adv"}.get(which)
    if flag and not getattr(c.model, flag):
        raise ValueError(f"{which} of {base!r} changes nothing: {base} already has model.{flag}=False "
                         f"(the CPU recipe has no part correlation, translation embedding or adversarial loss); "
                         f"ablate a *_paper preset, "
                         f"e.g. --config {which}:{base.split('_')[0]}_paper")
    return dataclasses.replace(_replace(c, model=changes[which]), name=f"{c.name}_{which}")


_BASES = {"default": default, "mating": mating, "mating_contact": mating_contact, "mating_object": mating_object, "fracture": fracture, "fracture_register": fracture_register, "fracture20": fracture20, "smoke": smoke,
          "probe": probe, "mating_paper": mating_paper, "fracture_paper": fracture_paper}
NAMES = tuple(_BASES)


def from_spec(spec: str) -> Config:
    """A preset from a command-line name: ``NAME`` (``mating``, ``mating_paper_no_te``, or an
    ablation alone, ``no_te``, on its default base) or ``ABLATION:BASE`` (``no_te:fracture_paper``),
    as ``bin/train --config`` takes it."""
    name, _, base = spec.partition(":")
    if name in ABLATIONS:
        return ablation(base or None, name)
    if base:
        raise KeyError(f"{spec!r}: only an ablation ({', '.join(ABLATIONS)}) takes a ':BASE'")
    return get(name)


def get(name: str) -> Config:
    """A preset by name (``mating``, ``fracture``, ``..._no_corr``, ``..._baseline`` ...)."""
    if name in _BASES:
        return _BASES[name]()
    for which in ABLATIONS:
        if name.endswith("_" + which) and name[: -len(which) - 1] in _BASES:
            return ablation(name[: -len(which) - 1], which)
    raise KeyError(f"unknown preset {name!r}; expected one of {NAMES}, <base>_<{'|'.join(ABLATIONS)}> or "
                   f"<{'|'.join(ABLATIONS)}>[:<base>] (a config file's path ends in .py)")
