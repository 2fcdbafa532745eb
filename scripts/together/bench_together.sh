#!/bin/bash
# Benchmark rows of docs/research/together.md for a run with a contact head, on the test split:
# the network's own poses, the contact refinement (10 rounds, top 30 % contact points), with the
# search from 48 starts, and with the consensus pose on top; the training split (fit vs
# transfer) for the network and the search; PA up to the indistinguishable turns (mating only:
# scripts/symmetry/pa_sym.py); the contact head's precision on the test split.
#   scripts/together/bench_together.sh RUN [CKPT]   (RUN: a work dir under runs/; CKPT: the checkpoint to score,
#                                           default the run's best by validation PA, e.g.
#                                           runs/RUN/checkpoints for its newest)
# Results: docs/results/together/bench/<RUN>_<VARIANT>.{test,train}.json,
#          <RUN>_<VARIANT>.pa_sym.test.json, <RUN>.contact_quality.test.json, <RUN>.metrics.jsonl
set -e
name=$1
wd=${2:-runs/$name}
out=docs/results/together/bench
mkdir -p "$out"
R="model.refine_iters=10 model.refine_fraction=0.3"
variants=("network:model.refine_iters=0" "refine:$R model.refine_starts=0"
          "search48:$R model.refine_starts=48" "search48_consensus:$R model.refine_starts=48 model.refine_consensus=True")
task=$(python -c "import json,sys; print(json.load(open(sys.argv[1]))['data']['task'])" "runs/$name/config.json")
for v in "${variants[@]}"; do
  tag=${v%%:*}; read -ra kv <<< "${v#*:}"; sets=()
  for a in "${kv[@]}"; do sets+=(--set "$a"); done
  splits=(test); [[ $tag == network || $tag == search48 ]] && splits+=(train)
  for split in "${splits[@]}"; do
    bin/eval --workdir "$wd" --split $split "${sets[@]}" --out "$out/${name}_$tag.$split.json"
  done
  if [ "$task" = mating ]; then python scripts/symmetry/pa_sym.py "$wd" test "$out/${name}_$tag.pa_sym.test.json" "${kv[@]}"; fi
done
python scripts/together/contact_quality.py --workdir "$wd" --split test --out "$out/$name.contact_quality.test.json"
cp "runs/$name/metrics.jsonl" "$out/$name.metrics.jsonl"
