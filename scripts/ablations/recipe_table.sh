#!/usr/bin/env bash
# The recipe's table at one common budget (mating, 2000 steps each, one training at a time on
# the 2-core machine): the recipe, its non-equivariant baseline, and the recipe with each of
# the paper's three components added back (the recipe is the paper's network without part
# correlation, translation embedding and adversarial loss, so "adding one back" is the
# ablation read the other way), plus the loss variants measured against it. Each row is
# evaluated on the test split. Resumable: finished rows are skipped.
#   nohup scripts/ablations/recipe_table.sh > runs/recipe_table.log 2>&1 &
set -uo pipefail
cd "$(dirname "$0")/../.."
PY=${PY:-python}
OUT=docs/results/recipe_table
STEPS=${STEPS:-2000}
mkdir -p "$OUT" runs/recipe_table

run() {  # run NAME CONFIG [extra --set ...]
  local name=$1 config=$2; shift 2
  local wd=runs/recipe_table/$name
  if [ -f "$OUT/$name.test.json" ]; then echo "== $name: done"; return; fi
  echo "== $name: start $(date -u +%FT%TZ)"
  /usr/bin/time -f "$name wall %e s, peak RSS %M KB" \
    $PY bin/train --config "$config" --workdir "$wd" --no-progress --set train.steps="$STEPS" \
      --set train.eval_every=$((STEPS / 2)) --set train.ckpt_every=250 "$@" \
    > "$wd.log" 2>&1 || { echo "== $name: FAILED (see $wd.log)"; return; }
  tail -n 1 "$wd.log"
  $PY bin/eval --workdir "$wd" --split test --out "$OUT/$name.test.json" > "$wd.eval.log" 2>&1 \
    || { echo "== $name: eval FAILED (see $wd.eval.log)"; return; }
  cp "$wd/metrics.jsonl" "$OUT/$name.metrics.jsonl"
  echo "== $name: end $(date -u +%FT%TZ)"
}

run recipe     configs/mating.py
run sym_part   configs/mating.py --set loss.symmetric=part
run baseline   configs/baseline.py:mating
run plus_corr  configs/mating.py --set model.corr=True
run plus_te    configs/mating.py --set model.te=True
run plus_adv   configs/mating.py --set model.adv=True
run plus_te_input configs/mating.py --set model.te=True --set model.te_frame=input
run plus_corr_res configs/mating.py --set model.corr=True --set model.corr_residual=True
# lived until commit c93e1e6 (git checkout c93e1e6 to rerun it): run trans_ctx configs/mating.py --set model.trans_context=4
run sym_part_rel configs/mating.py --set loss.symmetric=part
# lived until commit c93e1e6: run fa_hypotheses configs/mating.py --set model.fa_branches=hypotheses
echo "== queue done $(date -u +%FT%TZ)"
