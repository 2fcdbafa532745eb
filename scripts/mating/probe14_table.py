#!/usr/bin/env python3
"""The table of docs/research/mating.md of what fits 14 training objects (scripts/mating/probe14.sh):
each run's train-split evaluation (fresh points and rotations, 2 repeats) and its training
minutes.

    python scripts/mating/probe14_table.py
"""
import glob
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from common import RESULTS, train_record  # noqa: E402  (scripts/common.py)

HERE = os.path.join(RESULTS, "capacity")
COLS = ["PA %", "GD rad", "RMSE(T) x1e-2", "PA* %", "GD* rad"]
LABELS = {  # run name -> what changed against the mating recipe (scripts/mating/probe14.sh NAME ...)
    "recipe": "the mating recipe",
    "recipe_4k": "4000 steps (`train.steps=4000`)",
    "b4_4k": "batch 4, 4000 steps (`data.batch_size=4`): the recipe's samples in twice the updates",
    "fa64": "encoder widths 64/256 (`model.fa_channels=64`, `model.fa_width=256`)",
    "hypotheses": "frame branches as hypotheses (`model.fa_branches=hypotheses`)",
    "lr3e-3": "peak lr 3e-3 (`train.lr=3e-3`)",
    "lr3e-4": "peak lr 3e-4 (`train.lr=3e-4`)",
    "constant": "constant lr 1e-3 after the warm-up (`train.schedule=constant`)",
    "fa16": "encoder widths 16/64 (`model.fa_channels=16`, `model.fa_width=64`)",
    "fa16_4k": "encoder widths 16/64, 4000 steps (`train.steps=4000`)",
    "fa_mlp256": "a per-branch MLP 257 -> 256 -> 256 on the pooled feature (`model.fa_mlp=256,256`)",
}
ORDER = list(LABELS)


def main():
    print("| probe14 run | steps | train min | " + " | ".join(COLS) + " |")
    print("|---" * (len(COLS) + 3) + "|")
    names = [os.path.basename(p)[len("probe14_"):-len(".json")] for p in glob.glob(os.path.join(HERE, "probe14_*.json"))]
    for name in sorted(names, key=lambda n: (ORDER.index(n) if n in ORDER else len(ORDER), n)):
        t = json.load(open(os.path.join(HERE, f"probe14_{name}.json")))["table"]["overall"]
        steps, mins = train_record(f"probe14_{name}", HERE)
        print(f"| {LABELS.get(name, name)} | {steps} | {mins:.0f} | " + " | ".join(f"{t[c]:.2f}" for c in COLS) + " |")


if __name__ == "__main__":
    if sys.argv[1:2] in (["-h"], ["--help"]):
        print(__doc__)
        raise SystemExit(0)
    main()
