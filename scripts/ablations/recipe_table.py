#!/usr/bin/env python3
"""The common-budget table of docs/research/ablations.md from docs/results/recipe_table/*.test.json and
*.metrics.jsonl (made by scripts/ablations/recipe_table.sh).

    python scripts/ablations/recipe_table.py
"""
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from common import RESULTS, train_record  # noqa: E402  (scripts/common.py)

HERE = os.path.join(RESULTS, "recipe_table")
ROWS = [
    ("recipe", "the recipe (`configs/mating.py`)"),
    ("sym_part", "recipe, `loss.symmetric=part` (first, absolute symmetry threshold)"),
    ("sym_part_rel", "recipe, `loss.symmetric=part` (symmetry relative to resampling, cut faces out)"),
    ("baseline", "non-equivariant baseline (`configs/baseline.py:mating`, raw coordinates)"),
    ("plus_corr", "recipe + part correlation (`model.corr=True`)"),
    ("plus_te", "recipe + translation embedding, assembled frame (`model.te=True`)"),
    ("plus_te_input", "recipe + translation embedding, input frames (`model.te_frame=input`)"),
    ("plus_adv", "recipe + adversarial loss (`model.adv=True`)"),
    ("plus_corr_res", "recipe + part correlation added to `F_i` (`model.corr_residual=True`)"),
    ("trans_ctx", "recipe + inter-part translation context (`model.trans_context=4`)"),
    ("fa_hypotheses", "recipe, the four frame branches posed as hypotheses (`model.fa_branches=hypotheses`)"),
]
COLS = ["PA %", "GD rad", "RMSE(T) x1e-2", "CD x1e-3", "PA* %", "GD* rad"]


def main():
    print("| run (2000 steps) | train min | val PA % (1000 / 2000) | test " + " | test ".join(COLS) + " |")
    print("|---" * (len(COLS) + 3) + "|")
    for name, label in ROWS:
        path = os.path.join(HERE, f"{name}.test.json")
        if not os.path.exists(path):
            continue
        t = json.load(open(path))["table"]["overall"]
        _, minutes = train_record(name, HERE)
        recs = [json.loads(line) for line in open(os.path.join(HERE, f"{name}.metrics.jsonl")) if line.strip()]
        val = {r["step"]: 100 * r["pa"] for r in recs if r["split"] == "val"}
        vals = " / ".join(f"{val[s]:.1f}" for s in sorted(val))
        print(f"| {label} | {minutes:.0f} | {vals} | " + " | ".join(f"{t[c]:.2f}" for c in COLS) + " |")


if __name__ == "__main__":
    if sys.argv[1:2] in (["-h"], ["--help"]):
        print(__doc__)
        raise SystemExit(0)
    main()
