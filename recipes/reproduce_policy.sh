#!/bin/bash
# The policy issue's target run, from scratch with one command: collect the demos, take the codec
# of the shipped model, train recipes/train_wam.py for WINDOWS training windows (default 40k, ACT's
# 92% point) with the recipe the lever table chose (EMA, cosine landing at 1%, lr 5e-4; DEMOS
# scripted demos, default 200), evaluate every checkpoint (one per 10 training minutes) under Full,
# 400 steps, fp32 on the validation seeds 500-599 (the curve; where a checkpoint is chosen), then
# the last three checkpoints on the report seeds 0-199 (the target: each >= 90%, the last >= 95%),
# and write both tables (recipes/report_wam.py).
#
#   recipes/reproduce_policy.sh                         # runs/policy: ~5.3 h of training on a 2-core AVX2 EPYC
#   OUT=runs/policy_b WINDOWS=20000 DEMOS=50 EXTRA="--set ema.kind=off" recipes/reproduce_policy.sh
#
# Resumable: an interrupted training resumes from its newest checkpoint; evaluations that exist are
# kept. Nothing else should run beside it (two cores).
set -euo pipefail
cd "$(dirname "$0")/.."
[ -x .venv/bin/python ] || ./dev pact-rl --help >/dev/null
source .venv/bin/activate
export MUJOCO_GL=egl
OUT=${OUT:-runs/policy}; WINDOWS=${WINDOWS:-40000}; DEMOS=${DEMOS:-200}; DATA=data/tc$DEMOS
[ -f "$DATA/meta/info.json" ] || pact-rl collect --task transfer_cube --variant clean --cameras top \
  --episodes "$DEMOS" --seed 1000 --out "$DATA"
[ -f runs/codec_tc50/codec.json ] || python - <<'PY'
from pact_rl import pretrained
from pact_rl.modules.codec import save_codec
save_codec("runs/codec_tc50/codec", pretrained.load("tiny-transfer-cube").history_encoder.features.codec.float())
PY
train=(python recipes/train_wam.py --root "$DATA" --codec runs/codec_tc50/codec --out "$OUT"
       --max-steps $((WINDOWS / 32)) --set optim.lr=0.0005 --set train.batch_size=32 --set train.ckpt_every=0
       --set train.ckpt_every_min=10 --set train.keep_ckpts=40 --set eval.every=0 --set eval.train_windows=64
       ${EXTRA:-})
finished() { [ -f "$OUT/run.json" ] && python -c "import json,sys; sys.exit(0 if json.load(open('$OUT/run.json'))['runs'][-1]['finished'] else 1)"; }
if ! finished; then
  if ls -d "$OUT"/checkpoints/step-* >/dev/null 2>&1; then "${train[@]}" --resume; else "${train[@]}"; fi
fi
evaluate() {  # checkpoint, first seed, episodes, out
  [ -f "$4/eval_info.json" ] || pact-rl evaluate --task transfer_cube --protocol full --proposer policy \
    --proposer-option checkpoint="$1/policy" --proposer-option bf16=false --episodes "$3" --seed "$2" \
    --max-steps 400 --workers 2 --quiet --out "$4"
}
ckpts=$(ls -d "$OUT"/checkpoints/step-*)
for ck in $ckpts; do evaluate "$ck" 500 100 "$OUT/eval_val/$(basename "$ck")"; done
for ck in $(echo "$ckpts" | tail -3); do evaluate "$ck" 0 200 "$OUT/eval_report/$(basename "$ck")"; done
python recipes/report_wam.py "$OUT"/eval_val/step-* --out "$OUT/report_val"
python recipes/report_wam.py "$OUT"/eval_report/step-* --out "$OUT/report"
