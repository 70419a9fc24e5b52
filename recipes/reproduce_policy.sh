#!/bin/bash
# The policy issue's target run, from scratch with one command: collect the demos, take the codec
# (transfer_cube: the shipped model's; another task: that codec fine-tuned on the task's demos), train
# recipes/train_wam.py for WINDOWS training windows (default 40k, ACT's 92% point) with the recipe the
# lever table chose (EMA, cosine landing at 1%, lr 5e-4; DEMOS scripted demos, default 200), evaluate
# every checkpoint (one per 10 training minutes) under Full, 400 steps, fp32 on the validation seeds
# 500-599 (the curve; where a checkpoint is chosen), then the last three checkpoints on the report
# seeds 0-199 (the target: each >= 90%, the last >= 95%), and write both tables (recipes/report_wam.py).
#
#   recipes/reproduce_policy.sh                         # runs/policy: ~5.3 h of training on a 2-core AVX2 EPYC
#   OUT=runs/policy_b WINDOWS=20000 DEMOS=50 EXTRA="--set ema.kind=off" recipes/reproduce_policy.sh
#   TASK=insertion DEMOS=50 recipes/reproduce_policy.sh  # runs/policy_insertion, data/insertion50, runs/codec_insertion50
#   DRY_RUN=1 TASK=insertion recipes/reproduce_policy.sh # print the commands, run nothing
#
# Variables: TASK (transfer_cube), DEMOS (200), WINDOWS (40000), OUT (runs/policy, runs/policy_<task>
# for another task), EXTRA (more train_wam flags), CODEC_STEPS (2000: the fine-tune of the codec for a
# task other than transfer_cube, batch 16), CODEC_EXTRA (more train_codec flags, e.g.
# "--set loss.object_weight=4"), VAL_EVERY (1: evaluate every VAL_EVERY-th checkpoint on the validation
# seeds; the last three always).
#
# Resumable: an interrupted training resumes from its newest checkpoint; evaluations that exist are
# kept. Nothing else should run beside it (two cores).
set -euo pipefail
cd "$(dirname "$0")/.."
run() { echo "+ $(printf '%q ' "$@")"; [ -n "${DRY_RUN:-}" ] || "$@"; }  # printed shell-quoted
if [ -z "${DRY_RUN:-}" ]; then
  [ -x .venv/bin/python ] || ./dev pact-rl --help >/dev/null
  source .venv/bin/activate
fi
export MUJOCO_GL=egl
TASK=${TASK:-transfer_cube}; WINDOWS=${WINDOWS:-40000}; DEMOS=${DEMOS:-200}; VAL_EVERY=${VAL_EVERY:-1}
if [ "$TASK" = transfer_cube ]; then
  DATA=data/tc$DEMOS; OUT=${OUT:-runs/policy}
else
  DATA=data/$TASK$DEMOS; OUT=${OUT:-runs/policy_$TASK}
fi
[ -f "$DATA/meta/info.json" ] || run pact-rl collect --task "$TASK" --variant clean --cameras top \
  --episodes "$DEMOS" --seed 1000 --out "$DATA"

SHIPPED_CODEC=runs/codec_tc50/codec  # the codec of the shipped tiny-transfer-cube (trained on 50 demos), fp32
[ -f $SHIPPED_CODEC.json ] || run python -c "
from pact_rl import pretrained
from pact_rl.modules.codec import save_codec
save_codec('$SHIPPED_CODEC', pretrained.load('tiny-transfer-cube').history_encoder.features.codec.float())"
if [ "$TASK" = transfer_cube ]; then
  CODEC=$SHIPPED_CODEC
else  # the shipped codec, fine-tuned on this task's demos (its objects, its scene)
  CODEC_RUN=runs/codec_$TASK$DEMOS; CODEC=$CODEC_RUN/codec
  if [ ! -f "$CODEC.json" ]; then
    codec_train=(python recipes/train_codec.py --root "$DATA" --out "$CODEC_RUN" --set 'data.cameras=["top"]'
                 --max-steps "${CODEC_STEPS:-2000}" --bf16 false --set codec.init="\"$SHIPPED_CODEC\""
                 ${CODEC_EXTRA:-})
    if ls -d "$CODEC_RUN"/checkpoints/step-* >/dev/null 2>&1; then run "${codec_train[@]}" --resume
    else run "${codec_train[@]}"; fi
    run python -c "
import sys
from pathlib import Path
from pact_rl.modules.codec import load_codec, save_codec
ckpts = sorted(Path('$CODEC_RUN/checkpoints').glob('step-*'))
if not ckpts: sys.exit('reproduce_policy.sh: no codec checkpoint under $CODEC_RUN/checkpoints')
save_codec('$CODEC', load_codec(ckpts[-1] / 'codec'))"
  fi
fi

train=(python recipes/train_wam.py --root "$DATA" --codec "$CODEC" --out "$OUT"
       --max-steps $((WINDOWS / 32)) --set optim.lr=0.0005 --set train.batch_size=32 --set train.ckpt_every=0
       --set train.ckpt_every_min=10 --set train.keep_ckpts=40 --set eval.every=0 --set eval.train_windows=64
       ${EXTRA:-})
finished() { [ -f "$OUT/run.json" ] && python -c "import json,sys; sys.exit(0 if json.load(open('$OUT/run.json'))['runs'][-1]['finished'] else 1)"; }
if [ -n "${DRY_RUN:-}" ] || ! finished; then
  if ls -d "$OUT"/checkpoints/step-* >/dev/null 2>&1; then run "${train[@]}" --resume; else run "${train[@]}"; fi
fi
evaluate() {  # checkpoint, first seed, episodes, out
  [ -f "$4/eval_info.json" ] || run pact-rl evaluate --task "$TASK" --protocol full --proposer policy \
    --proposer-option checkpoint="$1/policy" --proposer-option bf16=false --episodes "$3" --seed "$2" \
    --max-steps 400 --workers 2 --quiet --out "$4"
}
if [ -n "${DRY_RUN:-}" ] && ! ls -d "$OUT"/checkpoints/step-* >/dev/null 2>&1; then
  ckpts="$OUT/checkpoints/step-XXXXXXXX"  # (after training)
else
  ckpts=$(ls -d "$OUT"/checkpoints/step-*)
fi
last3=$(echo "$ckpts" | tail -3)
i=0
for ck in $ckpts; do  # every VAL_EVERY-th checkpoint and the last three: the validation curve
  if [ $((i % VAL_EVERY)) -eq 0 ] || echo "$last3" | grep -qx "$ck"; then
    evaluate "$ck" 500 100 "$OUT/eval_val/$(basename "$ck")"
  fi
  i=$((i + 1))
done
for ck in $last3; do evaluate "$ck" 0 200 "$OUT/eval_report/$(basename "$ck")"; done
run python recipes/report_wam.py "$OUT"/eval_val/step-* --out "$OUT/report_val"
run python recipes/report_wam.py "$OUT"/eval_report/step-* --out "$OUT/report"
