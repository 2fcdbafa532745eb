#!/bin/bash
# Can the mating recipe fit 14 training objects (one per category, 8 cuts each)? One run per
# variant, 2000 steps each, then the train split with fresh points and rotations.
#   bin/make-data --task mating --out data/probe --num-shapes 14 --cuts-per-shape 8 --val-fraction 0 --test-fraction 0 --subset probe14
#   nohup scripts/mating/probe14.sh NAME [--set ...] > runs/probe14_NAME.log 2>&1 &
set -e
name=$1; shift
common=(--config configs/mating.py --no-progress --set data.root=data/probe --set data.subset=probe14
        --set data.num_shapes=14 --set data.val_fraction=0.0 --set data.test_fraction=0.0
        --set data.eval_split=train --set train.steps=2000 --set train.eval_every=1000 --set train.ckpt_every=1000)
bin/train "${common[@]}" --workdir runs/probe14_$name "$@"
bin/eval --workdir runs/probe14_$name --split train --repeats 2 --out docs/results/capacity/probe14_$name.json
cp runs/probe14_$name/metrics.jsonl docs/results/capacity/probe14_$name.metrics.jsonl
