#!/bin/bash
# The action_stride ablations at equal wall time (MINUTES of training each, default 60), every run through
# recipes/reproduce_stride.sh (from scratch, same demos, every checkpoint evaluated on env seeds 0-49,
# Full, 400 steps), then one table with Wilson intervals (recipes/report_wam.py) over the last
# checkpoint of every run. ~9 runs x (MINUTES + ~30 min of evaluation): about 13 h at 60 minutes.
set -euo pipefail
cd "$(dirname "$0")/.."
MINUTES=${MINUTES:-60}
run() { OUT=runs/ablate/$1 MINUTES=$MINUTES S=$2 EXTRA="${3:-}" bash recipes/reproduce_stride.sh; }
for s in 1 2 4 8; do run s$s $s; done                                   # the policy's time step
run s4_visual_auxiliary 4 "--set model.variant=visual_auxiliary"       # the paper's variants
run s4_action_only 4 "--set model.variant=action_only"
run s4_no_state 4 "--set model.use_state=false"                        # the paper has no state input
run s4_mask_padding 4 "--set loss.mask_padding=true"                   # masking vs learning the hold
source .venv/bin/activate
last() { ls -d runs/ablate/$1/eval/step-* | tail -1; }
dirs=(); labels=(); for r in s1 s2 s4 s8 s4_visual_auxiliary s4_action_only s4_no_state s4_mask_padding; do
  dirs+=("$(last $r)"); labels+=(--label "$r"); done
python recipes/report_wam.py "${dirs[@]}" "${labels[@]}" --out runs/ablate/table
