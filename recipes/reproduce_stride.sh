#!/bin/bash
# The README's action_stride figures: the policy at action_stride S trained from scratch on the 50 transfer_cube
# demos, every checkpoint (one per ~10 min of training) evaluated under Full on env seeds 0-49 with a
# 400-step budget, the curve table, Fixed-12 / Fixed-6 of the last checkpoint. About 60 min of
# training + ~5 min per evaluation on a 2-core CPU; nothing else should run beside the training.
#   S=4 MINUTES=60 OUT=runs/wam_s4 recipes/reproduce_stride.sh
#   EXTRA="--set model.variant=action_only" S=4 OUT=runs/wam_s4_action_only recipes/reproduce_stride.sh
set -euo pipefail
cd "$(dirname "$0")/.."
source .venv/bin/activate
export MUJOCO_GL=egl
S=${S:-4}; MINUTES=${MINUTES:-60}; OUT=${OUT:-runs/wam_s$S}; STEPS=${STEPS:-1500}
[ -d data/tc50 ] || pact-rl collect --task transfer_cube --variant clean --episodes 50 --seed 1000 --out data/tc50
# the codec: the one the shipped tiny-transfer-cube was trained with (recipes/train_codec.py on the
# same demos, 5,646 steps), taken out of the shipped folder, fp32
[ -f runs/codec_tc50/codec.json ] || python - <<'PY'
from pact_rl import pretrained
from pact_rl.modules.codec import save_codec
save_codec("runs/codec_tc50/codec", pretrained.load("tiny-transfer-cube").history_encoder.features.codec.float())
PY
# bf16: train.bf16 and the policy's bf16 default to "auto" (bf16 only on a CPU with AMX/AVX512_BF16,
# where the README's figures were measured; fp32 on an AVX2-only CPU, where bf16 trains 17x slower)
python recipes/train_wam.py --root data/tc50 --codec runs/codec_tc50/codec --out "$OUT" \
  --max-steps "$STEPS" --time-limit-min "$MINUTES" --set model.action_stride="$S" --set optim.lr=0.0005 \
  --set train.ckpt_every=0 --set train.ckpt_every_min=10 --set train.keep_ckpts=20 \
  --set eval.every=0 --set eval.train_windows=64 ${EXTRA:-}
EVAL="--task transfer_cube --episodes 50 --seed 0 --max-steps 400 --workers 2 --quiet"
for ck in "$OUT"/checkpoints/step-*; do
  name=$(basename "$ck")
  [ -f "$OUT/eval/$name/eval_info.json" ] || pact-rl evaluate $EVAL --protocol full --proposer policy \
    --proposer-option checkpoint="$ck/policy" --out "$OUT/eval/$name"
done
last=$(ls -d "$OUT"/checkpoints/step-* | tail -1)
for p in fixed12 fixed6; do
  [ -f "$OUT/eval_$p/eval_info.json" ] || pact-rl evaluate $EVAL --protocol $p --proposer policy \
    --proposer-option checkpoint="$last/policy" --out "$OUT/eval_$p"
done
python recipes/report_wam.py "$OUT"/eval/step-* --out "$OUT/report"
