#!/usr/bin/env bash
# A retention check the way a team puts it in CI: learn a new task, then fail the job when the
# policy forgets what its parent could do.
#
#   examples/retention_check.sh PARENT_BUNDLE NEW_DEMOS TASK_NAME [OUT]
#
# Exit status 0: the new bundle learned the task and kept every parent task within 10 points;
# 1: a gate broke (the tasks that broke it are printed).
set -euo pipefail
parent=${1:?parent bundle}
demos=${2:?new task demos (LeRobotDataset v3)}
task=${3:?new task name}
out=${4:-candidate}
sambar=${SAMBAR:-sambar}

"$sambar" finetune "$parent" --data "$demos" --task "$task" --method sambar --steps "${STEPS:-3000}" --out "$out" --overwrite --no-progress
"$sambar" verify "$out"
# Per-task drop against the parent's recorded evaluation (run fresh when it has none).
"$sambar" eval "$out" --suite metaworld --episodes "${EPISODES:-10}" --seeds "${SEEDS:-3}" \
    --against "$parent" --max-drop "${MAX_DROP:-10}" --min-finetune-sr "${MIN_FINETUNE_SR:-50}" \
    --plot "$out.png" --no-progress
