#!/usr/bin/env python3
"""Split files of a benchmark with shape families for the transfer table: beside
``<subset>.test.txt`` (categories and the trained families) and ``<subset>.heldout.txt`` (the
held-out families), write ``<subset>.testcat.txt`` / ``.testfam.txt`` (the test shapes of the
categories / of the families) and the evaluation subsets ``.testcat<K>.txt``, ``.testfam<K>.txt``,
``.heldout<K>.txt``: the first K shapes of each category or family, in the split's order.

    python scripts/shapes/transfer_splits.py ROOT [--subset mating] [--cat 1] [--fam 2] [--held 4]

``bin/eval --data ROOT --subset mating --layout breaking_bad --split testcat1`` then reads one.
"""
import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
from jax_assembly.data.families import FAMILIES  # noqa: E402


def _category(line):
    return line.split("/")[1]


def first_per_group(lines, k):
    """The first ``k`` lines of each category (second path component), categories sorted."""
    groups = {}
    for line in lines:
        groups.setdefault(_category(line), []).append(line)
    return [x for name in sorted(groups) for x in groups[name][:k]]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("root")
    ap.add_argument("--subset", default="mating")
    ap.add_argument("--cat", type=int, default=1, help="test shapes per category in testcat<K>")
    ap.add_argument("--fam", type=int, default=2, help="test shapes per trained family in testfam<K>")
    ap.add_argument("--held", type=int, default=4, help="shapes per held-out family in heldout<K>")
    args = ap.parse_args(argv)

    def read(split):
        with open(os.path.join(args.root, f"{args.subset}.{split}.txt")) as f:
            return [line.strip() for line in f if line.strip()]

    def write(split, lines):
        with open(os.path.join(args.root, f"{args.subset}.{split}.txt"), "w") as f:
            f.write("".join(line + "\n" for line in lines))
        print(f"{args.subset}.{split}.txt: {len(lines)} shapes")

    test, held = read("test"), read("heldout")
    cat = [x for x in test if _category(x) not in FAMILIES]
    fam = [x for x in test if _category(x) in FAMILIES]
    write("testcat", cat)
    write("testfam", fam)
    write(f"testcat{args.cat}", first_per_group(cat, args.cat))
    write(f"testfam{args.fam}", first_per_group(fam, args.fam))
    write(f"heldout{args.held}", first_per_group(held, args.held))


if __name__ == "__main__":
    main()
