#!/usr/bin/env bash
# The exact commands behind docs/results/archive/paper_250/*.json. Runs one training at a time (2 cores),
# each resumable: rerunning this script continues unfinished runs and skips finished ones.
#   nohup scripts/paper_architecture/run_queue.sh > runs/queue.log 2>&1 &
set -uo pipefail
cd "$(dirname "$0")/../.."
PY=${PY:-python}
OUT=docs/results/archive/paper_250

EVAL_FLAGS=${EVAL_FLAGS:-}
STEPS=${STEPS:-250}  # the common step budget of every row of the main table

run() {  # run NAME CONFIG STEPS [extra --set ...]
  local name=$1 config=$2 steps=$3; shift 3
  if [ -f "$OUT/$name.json" ]; then echo "== $name: done"; return; fi
  echo "== $name: start $(date -u +%FT%TZ)"
  /usr/bin/time -f "$name wall %e s, peak RSS %M KB" \
    $PY bin/train --config "$config" --workdir "runs/$name" --no-progress \
      --set train.steps="$steps" --set train.eval_every=$((steps / 2)) --set train.eval_samples=128 --set train.ckpt_every=50 "$@" \
    > "runs/$name.log" 2>&1 || { echo "== $name: FAILED (see runs/$name.log)"; return; }
  tail -n 1 "runs/$name.log"
  $PY bin/eval --workdir "runs/$name" --out "$OUT/$name.json" $EVAL_FLAGS > "runs/$name.eval.log" 2>&1
  cp "runs/$name/metrics.jsonl" "$OUT/$name.metrics.jsonl"
  echo "== $name: end $(date -u +%FT%TZ)"
}

# main table: the same step budget for every row (2-core CPU)
EVAL_FLAGS=--equivariance run mating          configs/mating_paper.py               "$STEPS"
run mating_baseline configs/baseline.py:mating_paper      "$STEPS"
EVAL_FLAGS=--equivariance run fracture        configs/fracture_paper.py             "$STEPS"
run fracture_baseline configs/baseline.py:fracture_paper  "$STEPS"

# what equivariance buys (a): trained with rotations about z only, tested under full SO(3)
# (the run's own eval, with the equivariance error of (b)) and under z rotations (*.z.json)
EVAL_FLAGS=--equivariance run zrot_vnhead   configs/mating_paper.py          "$STEPS" --set data.rotation=z --set model.rot_head=vn
EVAL_FLAGS=--equivariance run zrot_baseline configs/baseline.py:mating_paper "$STEPS" --set data.rotation=z
for name in zrot_vnhead zrot_baseline; do
  [ -f "$OUT/$name.z.json" ] || $PY bin/eval --workdir "runs/$name" --rotation z --out "$OUT/$name.z.json" > "runs/$name.z.eval.log" 2>&1
done

# performance figures of docs/performance.md (a quiet machine: nothing else running)
[ -f docs/results/bench/bench_paper.json ] || $PY bin/bench --out docs/results/bench/bench_paper.json > runs/bench.log 2>&1

# ablations (mating; the "ours" row is the mating run above, same budget)
run mating_no_corr configs/no_corr.py:mating_paper "$STEPS"
run mating_no_te   configs/no_te.py:mating_paper   "$STEPS"
run mating_no_adv  configs/no_adv.py:mating_paper  "$STEPS"

# ablations (fracture; the "ours" row is the fracture run above, same budget)
run fracture_no_corr configs/no_corr.py:fracture_paper "$STEPS"
run fracture_no_te   configs/no_te.py:fracture_paper   "$STEPS"
run fracture_no_adv  configs/no_adv.py:fracture_paper  "$STEPS"

# what equivariance buys (c): sample efficiency on mating, ours vs baseline, trained on the
# first K of the 224 training objects (a fixed, category-balanced, nested subset; all 8 cuts of
# each); the K = 224 points are the main-table runs above. Same steps, same validation split.
for k in 28 112; do
  run "mating_k$k"          configs/mating_paper.py          "$STEPS" --set data.max_train_samples=$k
  run "mating_baseline_k$k" configs/baseline.py:mating_paper "$STEPS" --set data.max_train_samples=$k
done
echo "== queue done $(date -u +%FT%TZ)"
