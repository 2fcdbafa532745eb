#!/bin/bash
# The fracture probe (configs/probe.py on the fracture generator's pieces: 2 objects, 4
# fractures each into 2..5 pieces), one run per variant at the probe's budget, then its
# training objects with fresh points and rotations (4 repeats).
#   nohup scripts/probe_fracture.sh NAME [--set ...] > runs/probe_fracture_NAME.log 2>&1 &
set -e
name=$1; shift
bin/train --config configs/probe.py --no-progress --workdir runs/probe_fracture_$name --set data.task=fracture \
    --set data.subset=probe_fracture --set data.max_parts=5 --set train.eval_every=250 "$@"
bin/eval --workdir runs/probe_fracture_$name --split train --repeats 4 --out docs/results/probe/probe_fracture_$name.json
cp runs/probe_fracture_$name/metrics.jsonl docs/results/probe/probe_fracture_$name.metrics.jsonl
