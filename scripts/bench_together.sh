#!/bin/bash
# Benchmark rows of docs/research/together.md for a run with a contact head: the test split and
# the training split (fit vs transfer), each with the network's own poses and with the contact
# refinement (10 rounds; then the search from 24 starts; then the consensus pose on top); PA up to
# the indistinguishable turns on the test split (mating only: scripts/pa_sym.py); the contact
# head's precision on the test split.
#   scripts/bench_together.sh RUN [CKPT]   (RUN: a work dir under runs/; CKPT: the checkpoint to score,
#                                           default the run's best by validation PA, e.g.
#                                           runs/RUN/checkpoints for its newest)
# Results: docs/results/together/bench/<RUN>[_VARIANT].{test,train}.json,
#          <RUN>[_VARIANT].pa_sym.test.json, <RUN>.contact_quality.test.json, <RUN>.metrics.jsonl
set -e
name=$1
wd=${2:-runs/$name}
out=docs/results/together/bench
mkdir -p "$out"
variants=("" "refine10:model.refine_iters=10" "refine10_s24:model.refine_iters=10 model.refine_starts=24"
          "refine10_s24_consensus:model.refine_iters=10 model.refine_starts=24 model.refine_consensus=True")
task=$(python -c "import json,sys; print(json.load(open(sys.argv[1]))['data']['task'])" "runs/$name/config.json")
for v in "${variants[@]}"; do
  tag=${v%%:*}; sets=(); kv=()
  [[ $v == *:* ]] && read -ra kv <<< "${v#*:}"
  for a in "${kv[@]}"; do sets+=(--set "$a"); done
  file=$name${tag:+_$tag}
  for split in test train; do
    bin/eval --workdir "$wd" --split $split "${sets[@]}" --out "$out/$file.$split.json"
  done
  if [ "$task" = mating ]; then python scripts/pa_sym.py "$wd" test "$out/$file.pa_sym.test.json" "${kv[@]}"; fi
done
python scripts/contact_quality.py --workdir "$wd" --split test --out "$out/$name.contact_quality.test.json"
cp "runs/$name/metrics.jsonl" "$out/$name.metrics.jsonl"
