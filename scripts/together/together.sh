#!/bin/bash
# Probe rows of docs/research/together.md (parts assembled together), one run per variant:
#   probe14:  the mating recipe on 14 training objects (one per category, 8 cuts each), 2000 steps,
#             then those objects with fresh points and rotations (2 repeats)
#   fracture: configs/probe.py on the fracture generator's pieces (2 objects, 4 fractures each
#             into 2..5 pieces), 1000 steps, then fresh points and rotations (4 repeats)
# Results: docs/results/together/<probe>_<NAME>.json and .metrics.jsonl.
#   bin/make-data --task mating --out data/probe --num-shapes 14 --cuts-per-shape 8 --val-fraction 0 --test-fraction 0 --subset probe14
#   nohup scripts/together/together.sh probe14 NAME [--set KEY=VALUE ...] > runs/probe14_NAME.log 2>&1 &
#   python scripts/together/together_table.py
set -e
probe=$1; name=$2; shift 2
out=docs/results/together
mkdir -p "$out"
case $probe in
  probe14)
    bin/train --config configs/mating.py --no-progress --set data.root=data/probe --set data.subset=probe14 \
      --set data.num_shapes=14 --set data.val_fraction=0.0 --set data.test_fraction=0.0 \
      --set data.eval_split=train --set train.steps=2000 --set train.eval_every=1000 --set train.ckpt_every=1000 \
      --workdir "runs/probe14_$name" "$@"
    repeats=2 ;;
  fracture)
    bin/train --config configs/probe.py --no-progress --set data.task=fracture --set data.subset=probe_fracture \
      --set data.max_parts=5 --set train.eval_every=250 --workdir "runs/probe_fracture_$name" "$@"
    name_dir=probe_fracture_$name
    repeats=4 ;;
  *) echo "usage: scripts/together/together.sh probe14|fracture NAME [--set ...]" >&2; exit 2 ;;
esac
wd=runs/${name_dir:-probe14_$name}
bin/eval --workdir "$wd" --split train --repeats $repeats --out "$out/$(basename "$wd").json"
cp "$wd/metrics.jsonl" "$out/$(basename "$wd").metrics.jsonl"
