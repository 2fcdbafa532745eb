#!/usr/bin/env python3
"""One training root from a benchmark and extra family shapes generated apart: OUT gets a link
to each subset folder and a ``<subset>.train.txt`` that lists the base benchmark's train shapes,
its category shapes repeated ``--repeat-categories`` times (to keep their share of the samples),
then every train shape of each extra root. The base's val, test and heldout splits are copied, so
``bin/train --set data.root=OUT --set data.generate=False`` validates as on the base.

    python scripts/shapes/combine_roots.py OUT BASE [EXTRA ...] [--subset mating] [--repeat-categories 10]

An EXTRA must have been generated with another ``--subset`` name than BASE (its lines then name
their own folder, e.g. ``mating1/Blob/blob_0000``) and another ``--seed`` (the same seed makes the
same shapes, so the base's test shapes would be trained on).
"""
import argparse
import json
import os
import shutil
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
from jax_assembly.data.families import FAMILIES  # noqa: E402


def _lines(path):
    with open(path) as f:
        return [line.strip() for line in f if line.strip() and not line.startswith("#")]


def _manifest(root, subset):
    path = os.path.join(root, f"{subset}.generator.json")
    if not os.path.isfile(path):
        return {}
    with open(path) as f:
        return json.load(f)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out")
    ap.add_argument("base", help="the benchmark whose val and test splits are kept")
    ap.add_argument("extra", nargs="*", help="roots of extra shapes; every one of their train shapes is added")
    ap.add_argument("--subset", default="mating", help="the base's subset (the combined root's name)")
    ap.add_argument("--repeat-categories", type=int, default=1,
                    help="times each category (not family) train shape of the base is listed (default 1)")
    args = ap.parse_args(argv)
    if args.repeat_categories < 1:
        ap.error(f"--repeat-categories {args.repeat_categories}: expected a positive integer")
    base = os.path.abspath(args.base)
    seeds = {_manifest(base, args.subset).get("seed")}
    os.makedirs(args.out, exist_ok=True)
    links = {args.subset: os.path.join(base, args.subset)}
    train = _lines(os.path.join(base, f"{args.subset}.train.txt"))
    cats = [x for x in train if x.split("/")[1] not in FAMILIES]
    fams = [x for x in train if x.split("/")[1] in FAMILIES]
    lines = cats * args.repeat_categories + fams
    for extra in map(os.path.abspath, args.extra):
        found = [p[: -len(".train.txt")] for p in sorted(os.listdir(extra)) if p.endswith(".train.txt")]
        if len(found) != 1:
            ap.error(f"{extra}: expected one <subset>.train.txt, found {len(found)}")
        sub = found[0]
        if sub in links:
            ap.error(f"{extra}: subset {sub!r} is already taken (generate it with another --subset)")
        seed = _manifest(extra, sub).get("seed")
        if seed is not None and seed in seeds:
            ap.error(f"{extra}: generated with seed {seed}, as another root: the same seed makes the same shapes")
        seeds.add(seed)
        links[sub] = os.path.join(extra, sub)
        lines += _lines(os.path.join(extra, f"{sub}.train.txt"))
    for name, target in links.items():
        link = os.path.join(args.out, name)
        if os.path.lexists(link):
            os.remove(link)
        os.symlink(target, link)
    with open(os.path.join(args.out, f"{args.subset}.train.txt"), "w") as f:
        f.write("".join(line + "\n" for line in lines))
    for split in ("val", "test", "heldout"):
        src = os.path.join(base, f"{args.subset}.{split}.txt")
        if os.path.isfile(src):
            shutil.copyfile(src, os.path.join(args.out, f"{args.subset}.{split}.txt"))
    n_extra = len(lines) - len(cats) * args.repeat_categories - len(fams)
    print(f"{args.out}: {len(lines)} train lines: {len(cats)} category shapes x {args.repeat_categories}, "
          f"{len(fams)} family shapes of the base, {n_extra} of {len(args.extra)} extra root(s)")


if __name__ == "__main__":
    main()
