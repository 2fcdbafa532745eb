#!/bin/bash
# Benchmark rows of docs/research/together.md ("A pose for the assembled object"): the shipped
# mating_contact (first stage: network, contact refinement and its search) with an object-pose
# model (trained with --config mating_object) attached, on the test split: bin/eval's table and
# PA up to the indistinguishable turns (scripts/symmetry/pa_sym.py); the training split (fit against
# transfer).
#   scripts/together/bench_object.sh OBJECT_CKPT [PARTS]   (OBJECT_CKPT: e.g. runs/mating_object/checkpoints;
#                                                  PARTS: the first stage, default mating_contact)
# Results: docs/results/together/object/<PARTS>_object.{test,train,pa_sym.test}.json
set -e
obj=$1
parts=${2:-mating_contact}
out=docs/results/together/object
joined=runs/${parts}_with_object   # a relative path: the results JSON name it
mkdir -p "$out"
python scripts/together/attach_object_pose.py "$parts" "$obj" "$joined"
bin/eval --workdir "$joined" --split test --out "$out/${parts}_object.test.json"
python scripts/symmetry/pa_sym.py "$joined" test "$out/${parts}_object.pa_sym.test.json"
bin/eval --workdir "$joined" --split train --out "$out/${parts}_object.train.json"
cp runs/mating_object/metrics.jsonl "$out/mating_object.metrics.jsonl" 2>/dev/null || true
