#!/bin/bash
# Issue 13's figures, one step after the other (about 2.5 h on a 2-core CPU with nothing else running):
# harvest the shipped policy's proposals, train the three reviewers, the review diagnostics, the PR table.
set -euo pipefail
cd "$(dirname "$0")/.."
source .venv/bin/activate
export MUJOCO_GL=egl
OUT=${OUT:-runs/pr}
POLICY="--proposer-option checkpoint=tiny-transfer-cube --proposer-option bf16=true"
pact-rl harvest-proposals $POLICY --episodes 100 --seed 1000 --per-episode 0 --workers 4 --max-steps 400 \
  --out $OUT/harvest_train --quiet
pact-rl harvest-proposals $POLICY --episodes 100 --seed 0 --per-episode 0 --workers 4 --max-steps 400 \
  --out $OUT/harvest_heldout --quiet
for c in previews current_only copied_current; do
  pact-rl train-reviewer --proposals $OUT/harvest_train --out $OUT/reviewer_$c --inputs $c --epochs 20 --time-limit-min 8
  python recipes/train_reviewer.py --score $OUT/reviewer_$c/reviewer --proposals $OUT/harvest_heldout \
    --json $OUT/auc_$c.json
done
pact-rl diagnose-review $OUT/harvest_heldout --reviewer learned \
  --reviewer-option "checkpoint=$OUT/reviewer_{inputs}/reviewer" --json $OUT/diagnostics_all.json
T="--out $OUT/table --set rows.full.from=$OUT/harvest_heldout/full --set eval.progress=false"
T="$T --set rows.pr_learned.options={\"checkpoint\":\"$OUT/reviewer_previews/reviewer\"}"
for r in pr_learned pr_replay fixed12 fixed6; do
  python recipes/pr_table.py $T --rows $r
done
python recipes/pr_table.py $T --rows ""     # table.json, table.md, table.png from every row
