#!/usr/bin/env python3
"""The probe tables of docs/research/together.md (scripts/together.sh): for each probe, every
run's evaluation on its training objects with fresh points and rotations, its training steps,
minutes and milliseconds per step (wall time; the runs shared the 2 cores in pairs).

    python scripts/together_table.py
"""
import glob
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from make_tables import RESULTS, train_record  # noqa: E402  (scripts/make_tables.py)

HERE = os.path.join(RESULTS, "together")
COLS = ["PA %", "PA* %", "GD rad", "RMSE(T) x1e-2"]
LABELS = {  # run name -> what changed against the recipe (scripts/together.sh PROBE NAME ...)
    "recipe": "the recipe (parts posed alone)",
    "context64": "parts see each other: cross-part attention, 64 channels (`model.part_context=64`)",
    "contact": "fracture-surface labels as an auxiliary loss (`model.contact_head=True`, `loss.contact=1`)",
    "contact_pool": "... and the pose reads them: contact-weighted pooling (`model.contact_pool=True`)",
    "context64_contact_pool": "the context and the contact pooling together",
}
ORDER = list(LABELS)
PROBES = (("probe14", "probe14 (mating, 14 objects, 112 samples)"),
          ("probe_fracture", "fracture probe (2 objects, 24 pieces, up to 5 per sample)"))


def rows(prefix):
    names = [os.path.basename(p)[len(prefix) + 1:-len(".json")] for p in glob.glob(os.path.join(HERE, f"{prefix}_*.json"))]
    for name in sorted(names, key=lambda n: (ORDER.index(n) if n in ORDER else len(ORDER), n)):
        t = json.load(open(os.path.join(HERE, f"{prefix}_{name}.json")))["table"]["overall"]
        steps, mins = train_record(f"{prefix}_{name}", HERE)
        ms = f"{mins * 60000 / steps:.0f}" if steps else ""
        yield f"| {LABELS.get(name, name)} | {steps} | {mins:.0f} | {ms} | " + " | ".join(f"{t[c]:.2f}" for c in COLS) + " |"


def main():
    for prefix, title in PROBES:
        print(f"**{title}**\n")
        print("| run | steps | train min | ms / step | " + " | ".join(COLS) + " |")
        print("|---" * (len(COLS) + 4) + "|")
        for line in rows(prefix):
            print(line)
        print()


if __name__ == "__main__":
    if sys.argv[1:2] in (["-h"], ["--help"]):
        print(__doc__)
        raise SystemExit(0)
    main()
