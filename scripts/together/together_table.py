#!/usr/bin/env python3
"""The probe tables of docs/research/together.md (scripts/together/together.sh): for each probe, every
run's evaluation on its training objects with fresh points and rotations, its training steps,
minutes and milliseconds per step (wall time; the runs shared the 2 cores in pairs) and, for
models with a contact head, the share of their top-15 % contact points that are true ones
(scripts/together/contact_quality.py; a random choice scores the share of contact points, ~15 %).

    python scripts/together/together_table.py
"""
import glob
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from common import RESULTS, train_record  # noqa: E402  (scripts/common.py)

HERE = os.path.join(RESULTS, "together")
COLS = ["PA %", "PA* %", "GD rad", "RMSE(T) x1e-2"]
LABELS = {  # run name -> what changed against the recipe (scripts/together/together.sh PROBE NAME ...)
    "recipe": "the recipe (parts posed alone)",
    "context64": "parts see each other: cross-part attention, 64 channels (`model.part_context=64`)",
    "contact": "fracture-surface labels as an auxiliary loss (`model.contact_head=True`, `loss.contact=1`)",
    "contact_pool": "contact labels, and the pose reads them: contact-weighted pooling (`model.contact_pool=True`)",
    "contact_mlp64": "contact labels, the contact head an MLP on point and part features (`model.contact_mlp=64`)",
    "context64_contact_pool": "the context and the contact pooling together",
}
ORDER = list(LABELS)
PROBES = (("probe14", "probe14 (mating, 14 objects, 112 samples)"),
          ("probe_fracture", "fracture probe (2 objects, 24 pieces, up to 5 per sample)"))


def _label(name):
    base, _, rounds = name.partition("_refine")
    rounds, _, consensus = rounds.partition("_")
    text = LABELS.get(base, base)
    if rounds:
        text += f"; at inference, {rounds} rounds of contact refinement (`bin/eval --set model.refine_iters={rounds}`)"
    if consensus:
        text += " and the consensus pose (`--set model.refine_consensus=True`)"
    return base, text


def rows(prefix):
    names = [os.path.basename(p)[len(prefix) + 1:-len(".json")] for p in glob.glob(os.path.join(HERE, f"{prefix}_*.json"))
             if "." not in os.path.basename(p)[:-len(".json")]]
    order = lambda n: (ORDER.index(_label(n)[0]) if _label(n)[0] in ORDER else len(ORDER), n)
    for name in sorted(names, key=order):
        t = json.load(open(os.path.join(HERE, f"{prefix}_{name}.json")))["table"]["overall"]
        base, label = _label(name)
        steps, mins = train_record(f"{prefix}_{base}", HERE)
        quality = os.path.join(HERE, f"{prefix}_{base}.contact_quality.json")
        prec = f"{100 * json.load(open(quality))['precision_at_k']:.1f}" if os.path.exists(quality) else ""
        timing = f"{steps} | {mins:.0f} | {mins * 60000 / steps:.0f}" if steps else " | | "
        yield f"| {label} | {timing} | " + " | ".join(f"{t[c]:.2f}" for c in COLS) + f" | {prec} |"


def main():
    for prefix, title in PROBES:
        print(f"**{title}**\n")
        print("| run | steps | train min | ms / step | " + " | ".join(COLS) + " | contact precision % |")
        print("|---" * (len(COLS) + 5) + "|")
        for line in rows(prefix):
            print(line)
        print()


if __name__ == "__main__":
    if sys.argv[1:2] in (["-h"], ["--help"]):
        print(__doc__)
        raise SystemExit(0)
    main()
