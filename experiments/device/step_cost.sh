# Issue 5 / Table 10: UTILITY's steady chunk cost per env step vs SAC continued's (compile
# excluded), gpu preset, SEEDS vmapped seeds (3 by default) on TASK (ant by default).
# Usage: [TASK=hopper SEEDS=5] bash experiments/device/step_cost.sh SECONDS
source experiments/device/setup.sh
name=improve_step_cost${TASK:+_$TASK}
timeout "${1:-240}" python benchmarks/improve_step_cost.py --task "${TASK:-ant}" --preset gpu \
    --seeds "${SEEDS:-3}" --chunks 4 --out "$OUT/$name.json" 2>&1 | tee "$OUT/${name}_log.txt"
echo "step_cost exit: ${PIPESTATUS[0]}"
