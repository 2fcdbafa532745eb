#!/usr/bin/env bash
# The probe candidates of docs/research/probe.md: each is configs/probe.py (8 two-part
# samples of Bracket + Mug, 256 resampled points, SO(3) inputs, pose losses only) with one
# change, trained for the same 300 steps and evaluated on fresh samples and rotations of the
# same objects (4 repeats) with the stability figure. Resumable: finished runs are skipped.
set -uo pipefail
cd "$(dirname "$0")/../.."
STEPS=${STEPS:-300}
source scripts/probe/probe_run.sh
# the probe config these rows were measured with (before the translation changes)
BASE="--set data.num_points=256 --set model.fa_channels=64 --set model.fa_width=256 --set model.corr=True --set loss.trans_dist=0"
run() { local name=$1; shift; probe_run probe/probe300 "$name" "$STEPS" $BASE "$@"; }
VN="--set model.encoder=vn --set model.rot_head=vn_svd --set model.head_trans=vector"
run recipe
run vn_svd $VN
run vn_gram_schmidt --set model.encoder=vn --set model.rot_head=vn --set model.head_trans=vector
# these three options lived until commit c93e1e6 (git checkout c93e1e6 to rerun them):
#   run vn_svd_attention_pool $VN --set model.pool=attention
#   run vn_svd_covariance $VN --set model.features=covariance
#   run vn_svd_cross $VN --set model.edge_cross=True
run vn_svd_eps0 $VN --set model.norm_eps=0
run vn_svd_k32 $VN --set model.k=32
run recipe_k32 --set model.k=32
run recipe_n512_small --set data.num_points=512 --set model.fa_channels=32 --set model.fa_width=128
run recipe_point10 --set loss.point=10
run recipe_const_lr --set train.schedule=constant
# translation embedding on (weight 0.1, the paper's), H_i compared in the assembled frame
# (H_i R_i^T, the default) and literally in the input frames (the paper's formula)
run recipe_te_assembled --set model.te=True --set loss.embed=0.1 --set model.te_frame=assembled
run recipe_te_input --set model.te=True --set loss.embed=0.1 --set model.te_frame=input
