# Sourced by the probe queues: probe_run FOLDER NAME STEPS [--set ...] trains configs/probe.py with
# the overrides for STEPS steps in runs/FOLDER/NAME, evaluates it on fresh samples and rotations of
# the training objects (4 repeats, with the stability figure) and copies the result to
# docs/results/FOLDER/NAME.json. Finished runs are skipped, so a queue can be resumed.
PY=${PY:-python}
probe_run() {
  local folder=$1 name=$2 steps=$3; shift 3
  local wd=runs/$folder/$name
  mkdir -p "runs/$folder" "docs/results/$folder"
  if [ ! -f "$wd/eval_train.json" ]; then
    $PY bin/train --config configs/probe.py --workdir "$wd" --no-progress --set train.steps="$steps" \
      --set train.eval_every=0 "$@" > "$wd.log" 2>&1 || { echo "FAILED $name"; return; }
    $PY bin/eval --workdir "$wd" --split train --repeats 4 --stability >> "$wd.log" 2>&1
  fi
  cp "$wd/eval_train.json" "docs/results/$folder/$name.json"
  echo "done $name"
}
