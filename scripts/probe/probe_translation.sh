#!/usr/bin/env bash
# The translation candidates of docs/research/probe.md. Each row is configs/probe.py
# (Bracket + Mug, 8 two-part samples, 512 resampled points, SO(3) inputs) with one change
# from `n512_base` (the probe as it was before them: the paper's part correlation, the squared
# translation loss only), trained for 300 steps and evaluated on fresh samples and rotations of
# the same objects (4 repeats) with the stability figure; the last row is the probe as it is now
# at its full 1000 steps. Resumable: finished runs are skipped.
set -uo pipefail
cd "$(dirname "$0")/../.."
OLD="--set model.corr=True --set loss.trans_dist=0"
source scripts/probe/probe_run.sh
run() { probe_run probe/translation "$@"; }  # name, steps, --set overrides...
run n512_base 300 $OLD
run n512_canon_sg 300 $OLD --set model.head_trans=canonical
run n512_headnorm_none 300 $OLD --set model.head_norm=none
run n512_nocorr 300 $OLD --set model.corr=False
run n512_nocorr_tdist 300                                        # = the probe config now
run n512_resid_tdist 300 --set model.corr=True --set model.corr_residual=True
run n512_nocorr_tdist_1000 1000
