# Issue 5 / Table 10: each method's steady chunk cost per env step vs SAC continued's (compile
# excluded), gpu preset, SEEDS vmapped seeds (3 by default) on TASK (ant by default); METHODS
# (default "utility") are timed against SAC continued, of utility, rice, sil and lir; CHUNKS
# timed chunks each (default 4); TAG names the record apart (improve_step_cost_TASK_TAG.json).
# Usage: [TASK=hopper SEEDS=5 METHODS="sil lir" TAG=sil_lir] \
#     bash experiments/device/step_cost.sh SECONDS
source experiments/device/setup.sh
name=improve_step_cost${TASK:+_$TASK}${TAG:+_$TAG}
# shellcheck disable=SC2086  # METHODS is a list of words
timeout "${1:-240}" python benchmarks/improve_step_cost.py --task "${TASK:-ant}" --preset gpu \
    --seeds "${SEEDS:-3}" --chunks "${CHUNKS:-4}" --methods ${METHODS:-utility} \
    --out "$OUT/$name.json" 2>&1 | tee "$OUT/${name}_log.txt"
echo "step_cost exit: ${PIPESTATUS[0]}"
