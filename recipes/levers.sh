#!/bin/bash
# The policy's lever table: each row trains recipes/train_wam.py from scratch on transfer_cube demos
# with one change against the baseline, for a fixed number of training windows (20k, some 40k), and
# evaluates the last checkpoint (the EMA weights where the EMA is on) under Full, 400 steps, fp32,
# on the 100 validation env seeds 500-599 (never the report seeds 0-199). Then one table,
# runs/levers/table.md (recipes/report_wam.py: success, 95% Wilson interval, success per bin of the
# cube's start x and y, training windows and minutes, the command of each row).
#
#   recipes/levers.sh                      # every row, in the order below (~65 min per 20k row on a 2-core CPU)
#   recipes/levers.sh combo_200_40k        # the named rows only
#   ROWS_ONLY=1 recipes/levers.sh          # print the rows and their training flags, run nothing
#
# Resumable: a row whose evaluation exists is skipped; a row whose training stopped early (the
# session ended) resumes from its newest checkpoint with the same flags. Nothing else should run
# beside it (two cores). Every row is at lr 5e-4 (the shipped recipe's) unless it says otherwise.
set -euo pipefail
cd "$(dirname "$0")/.."
[ -x .venv/bin/python ] || ./dev pact-rl --help >/dev/null
source .venv/bin/activate
export MUJOCO_GL=egl
VAL_SEED=${VAL_SEED:-500}; VAL_EPISODES=${VAL_EPISODES:-100}

# rows: name | dataset | training windows | train_wam flags (the change)
OLD="--set ema.kind=off --set optim.min_lr_ratio=0.1"        # the recipe the shipped model was trained with
ROWS=(
  "baseline_20k|tc50|20000|$OLD"
  "ema_20k|tc50|20000|--set optim.min_lr_ratio=0.1"
  "landing_20k|tc50|20000|--set ema.kind=off"
  "ema_landing_20k|tc50|20000|"
  "baseline_40k|tc50|40000|$OLD"
  "ema_40k|tc50|40000|--set optim.min_lr_ratio=0.1"
  "landing_40k|tc50|40000|--set ema.kind=off"
  "lr1e-4_20k|tc50|20000|--set optim.lr=0.0001"
  "lr3e-4_20k|tc50|20000|--set optim.lr=0.0003"
  "demos200_20k|tc200|20000|"
  "dart_20k|tc50_dart|20000|"
  "time_logit_normal_20k|tc50|20000|--set loss.time_sampling=logit_normal"
  "time_beta_20k|tc50|20000|--set loss.time_sampling=beta"
  "action_weight2_20k|tc50|20000|--set loss.lambda_action=2.0"
  "combo_200_40k|tc200|40000|"
)

dataset() {  # the demos a row trains on, collected once (seeds 1000+; the evaluation seeds never overlap)
  local name=$1 args
  case $name in
    tc50) args="--episodes 50" ;;
    tc200) args="--episodes 200" ;;
    tc50_dart) args="--episodes 50 --action-noise ${DART_SIGMA:-0.02}" ;;
    *) echo "levers.sh: unknown dataset $name" >&2; exit 2 ;;
  esac
  [ -f "data/$name/meta/info.json" ] || pact-rl collect --task transfer_cube --variant clean --cameras top \
    --seed 1000 $args --out "data/$name"
}

codec() {  # the codec of the shipped tiny-transfer-cube (trained on the 50 demos), fp32
  [ -f runs/codec_tc50/codec.json ] || python - <<'PY'
from pact_rl import pretrained
from pact_rl.modules.codec import save_codec
save_codec("runs/codec_tc50/codec", pretrained.load("tiny-transfer-cube").history_encoder.features.codec.float())
PY
}

finished() {  # the run in $1 trained to its end (run.json's last invocation says so)
  [ -f "$1/run.json" ] && python -c "import json,sys; sys.exit(0 if json.load(open('$1/run.json'))['runs'][-1]['finished'] else 1)"
}

run_row() {
  local name=$1 ds=$2 windows=$3 flags=$4 out=runs/levers/$1
  local steps=$((windows / 32))
  local train=(python recipes/train_wam.py --root "data/$ds" --codec runs/codec_tc50/codec --out "$out"
               --max-steps "$steps" --set optim.lr=0.0005 --set train.batch_size=32 --set train.ckpt_every=0
               --set train.ckpt_every_min=10 --set train.keep_ckpts=20 --set eval.every=0
               --set eval.train_windows=64 $flags)
  if [ -n "${ROWS_ONLY:-}" ]; then echo "$name: ${train[*]}"; return; fi
  [ -f "$out/eval_val/eval_info.json" ] && { echo "$name: done"; return; }
  dataset "$ds"; codec
  if ! finished "$out"; then
    if ls -d "$out"/checkpoints/step-* >/dev/null 2>&1; then "${train[@]}" --resume; else "${train[@]}"; fi
  fi
  local last; last=$(ls -d "$out"/checkpoints/step-* | tail -1)
  pact-rl evaluate --task transfer_cube --protocol full --proposer policy --proposer-option checkpoint="$last/policy" \
    --proposer-option bf16=false --episodes "$VAL_EPISODES" --seed "$VAL_SEED" --max-steps 400 --workers 2 --quiet \
    --out "$out/eval_val"
}

want=("$@")
for row in "${ROWS[@]}"; do
  IFS='|' read -r name ds windows flags <<<"$row"
  if [ ${#want[@]} -gt 0 ] && [[ ! " ${want[*]} " == *" $name "* ]]; then continue; fi
  run_row "$name" "$ds" "$windows" "$flags"
done
[ -n "${ROWS_ONLY:-}" ] && exit 0
dirs=(); labels=()
for row in "${ROWS[@]}"; do
  name=${row%%|*}
  [ -f "runs/levers/$name/eval_val/eval_info.json" ] && { dirs+=("runs/levers/$name/eval_val"); labels+=(--label "$name"); }
done
[ ${#dirs[@]} -eq 0 ] || python recipes/report_wam.py "${dirs[@]}" "${labels[@]}" --command "recipes/levers.sh {label}" --out runs/levers/table
