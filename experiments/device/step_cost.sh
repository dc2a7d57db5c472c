# Issue 5: UTILITY's steady chunk cost per env step vs SAC continued's (compile excluded), gpu
# preset, 3 vmapped seeds. Usage: bash experiments/device/step_cost.sh SECONDS
source experiments/device/setup.sh
timeout "${1:-240}" python benchmarks/improve_step_cost.py --preset gpu --seeds 3 --chunks 4 \
    --out "$OUT/improve_step_cost.json" 2>&1 | tee "$OUT/improve_step_cost_log.txt"
echo "step_cost exit: ${PIPESTATUS[0]}"
