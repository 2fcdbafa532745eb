#!/bin/bash
# Benchmark rows of docs/research/together.md for a run with a contact head: the test split
# (and the training split, fit vs transfer) with the network's own poses and with 10 rounds of
# contact refinement and the consensus pose; PA up to the indistinguishable turns for both; the
# contact head's precision on the test split.
#   scripts/bench_together.sh RUN          (RUN: a work dir under runs/)
# Results: docs/results/together/bench/<RUN>{,_refine10_consensus}.{test,train}.json,
#          <RUN>{,_refine10_consensus}.pa_sym.test.json, <RUN>.contact_quality.test.json
set -e
name=$1
wd=runs/$name
out=docs/results/together/bench
mkdir -p "$out"
R=(--set model.refine_iters=10 --set model.refine_consensus=True)
for split in test train; do
  bin/eval --workdir "$wd" --split $split --out "$out/$name.$split.json"
  bin/eval --workdir "$wd" --split $split "${R[@]}" --out "$out/${name}_refine10_consensus.$split.json"
done
python scripts/pa_sym.py "$wd" test "$out/$name.pa_sym.test.json"
python scripts/pa_sym.py "$wd" test "$out/${name}_refine10_consensus.pa_sym.test.json" \
  model.refine_iters=10 model.refine_consensus=True
python scripts/contact_quality.py --workdir "$wd" --split test --out "$out/$name.contact_quality.test.json"
cp "$wd/metrics.jsonl" "$out/$name.metrics.jsonl"
