#!/bin/bash
# The README's Proposal Review figures, one step after the other (about 2.5 h on a 2-core CPU with
# nothing else running at the defaults): harvest the shipped policy's proposals, train the reviewers,
# the review diagnostics, the PR table on matched seeds. A shorter run (the README's S=4 figures):
#   TRAIN_EPISODES=60 HELDOUT_EPISODES=50 CONDITIONS=previews REVIEWER_MIN=6 DIAGNOSE=0 recipes/reproduce_pr.sh
set -euo pipefail
cd "$(dirname "$0")/.."
source .venv/bin/activate
export MUJOCO_GL=egl
OUT=${OUT:-runs/pr}
TRAIN_EPISODES=${TRAIN_EPISODES:-100}; HELDOUT_EPISODES=${HELDOUT_EPISODES:-100}
CONDITIONS=${CONDITIONS:-"previews current_only copied_current"}; REVIEWER_MIN=${REVIEWER_MIN:-8}
DIAGNOSE=${DIAGNOSE:-1}
# bf16: the policy's default "auto" (bf16 only on a CPU with AMX/AVX512_BF16; the README's figures
# ran bf16 on an Intel CPU with AMX; on an AVX2-only CPU auto runs fp32, there 5x faster than bf16)
POLICY="--proposer-option checkpoint=tiny-transfer-cube"
pact-rl harvest-proposals $POLICY --episodes $TRAIN_EPISODES --seed 1000 --per-episode 0 --workers 4 \
  --max-steps 400 --out $OUT/harvest_train --quiet
pact-rl harvest-proposals $POLICY --episodes $HELDOUT_EPISODES --seed 0 --per-episode 0 --workers 4 \
  --max-steps 400 --out $OUT/harvest_heldout --quiet
for c in $CONDITIONS; do
  pact-rl train-reviewer --proposals $OUT/harvest_train --out $OUT/reviewer_$c --inputs $c --epochs 20 \
    --time-limit-min $REVIEWER_MIN
  python recipes/train_reviewer.py --score $OUT/reviewer_$c/reviewer --proposals $OUT/harvest_heldout \
    --json $OUT/auc_$c.json
done
if [ "$DIAGNOSE" = 1 ]; then
  pact-rl diagnose-review $OUT/harvest_heldout --reviewer learned \
    --reviewer-option "checkpoint=$OUT/reviewer_{inputs}/reviewer" --json $OUT/diagnostics_all.json
fi
T="--out $OUT/table --set eval.episodes=$HELDOUT_EPISODES --set rows.full.from=$OUT/harvest_heldout/full"
T="$T --set eval.progress=false --set rows.pr_learned.options={\"checkpoint\":\"$OUT/reviewer_previews/reviewer\"}"
for r in pr_learned pr_replay fixed12 fixed6; do
  python recipes/pr_table.py $T --rows $r
done
python recipes/pr_table.py $T --rows ""     # table.json, table.md, table.png from every row
