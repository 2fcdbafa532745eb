#!/usr/bin/env bash
# The exact commands behind docs/results/*.json. Runs one training at a time (2 cores),
# each resumable: rerunning this script continues unfinished runs and skips finished ones.
#   nohup docs/results/run_queue.sh > runs/queue.log 2>&1 &
set -uo pipefail
cd "$(dirname "$0")/../.."
PY=${PY:-python}
OUT=docs/results

run() {  # run NAME CONFIG STEPS [extra --set ...]
  local name=$1 config=$2 steps=$3; shift 3
  if [ -f "$OUT/$name.json" ]; then echo "== $name: done"; return; fi
  echo "== $name: start $(date -u +%FT%TZ)"
  /usr/bin/time -f "$name wall %e s, peak RSS %M KB" \
    $PY bin/train --config "$config" --workdir "runs/$name" --no-progress \
      --set train.steps="$steps" --set train.eval_every=$((steps / 4)) --set train.ckpt_every=100 "$@" \
    > "runs/$name.log" 2>&1 || { echo "== $name: FAILED (see runs/$name.log)"; return; }
  tail -n 1 "runs/$name.log"
  $PY bin/eval --workdir "runs/$name" --out "$OUT/$name.json" > "runs/$name.eval.log" 2>&1
  cp "runs/$name/metrics.jsonl" "$OUT/$name.metrics.jsonl"
  echo "== $name: end $(date -u +%FT%TZ)"
}

# main table (same step budget per benchmark for every row)
run mating_vnhead  configs/mating.py        1000 --set model.rot_head=vn
run mating         configs/mating.py        1000
run mating_baseline configs/baseline.py:mating 1000
run fracture_vnhead configs/fracture.py     1400 --set model.rot_head=vn
run fracture       configs/fracture.py      1400
run fracture_baseline configs/baseline.py:fracture 1400
