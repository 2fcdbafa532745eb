"""Ship a recipe run as the package's `mating` or `fracture` checkpoint, with 2 held-out test
samples per category on which tests/test_pretrained.py checks the model against chance.

    python scripts/mating/ship_recipe.py mating runs/mating_v3 docs/results/mating/mating_v3.test.json "COMMAND" [KEY=VALUE ...]

``KEY=VALUE`` entries change the shipped config (inference options, e.g. the contact refinement
``model.refine_iters=10``). ``--per-category=N`` stores N samples per category instead of 2.
"""
import sys

import numpy as np

from jax_assembly.config import override
from jax_assembly.train.checkpoint import load_checkpoint
from jax_assembly.train.data import open_split
from jax_assembly.train.export import export_checkpoint


def main(name, workdir, results_json, command, *overrides):
    per = [o for o in overrides if o.startswith("--per-category=")]
    overrides = [o for o in overrides if o not in per]
    per_category = int(per[-1].split("=", 1)[1]) if per else 2
    _, config = load_checkpoint(workdir)
    ds = open_split(config.data, "test", seed=2024, rotation="so3")
    picked, seen = [], {}
    for i, rec in enumerate(ds.records):
        if seen.get(rec.category, 0) < per_category:
            seen[rec.category] = seen.get(rec.category, 0) + 1
            picked.append(i)
    samples = ds.batch(np.array(picked), epoch=0)
    note = ("Trained with the CPU recipe (frame-averaged encoder, no part correlation, SVD rotation head, "
            "equivariant translation, translation distance loss) at 512 points per part; see docs/model.md "
            f"and docs/research/. `samples.npz` holds {per_category} held-out test "
            "sample" + ("s" if per_category > 1 else "") + " per category for the shipped-weights test.")
    shipped = override(config, list(overrides)).model if overrides else config.model
    if config.model.contact_head:
        note += " It also predicts which points touch another part (an MLP contact head trained by loss.contact)"
        if shipped.refine_register:
            note += (". At inference every pair of parts is registered on their predicted contact points alone "
                     "and the parts are placed along a spanning tree that lays one part per wall "
                     "(model.refine_register, jax_assembly.solve.assemble_contacts; docs/research/matching.md, "
                     "\"Registration on contact points, without matches\"); the network poses the largest part.")
        else:
            note += (" and, at inference, aligns the parts' predicted contact points (the contact refinement, "
                     "docs/model.md, section \"Parts assembled together\").")
    if config.model.object_pose:
        note += (" A second network of the same architecture, trained on whole assembled objects "
                 "(`--config mating_object`, data.whole_object), then poses the union of the parts as the "
                 "refinement placed them, and the assembly is moved as one by that pose (model.object_pose): the "
                 "object's orientation is read from the whole object, not from its largest part.")
    print(export_checkpoint(workdir, name, command, results_json=results_json, note=note, samples=samples,
                            overrides=overrides))


if __name__ == "__main__":
    if sys.argv[1:2] in (["-h"], ["--help"]):
        print(__doc__)
        raise SystemExit(0)
    main(*sys.argv[1:])
