# Issue 2 item 6: SAC learning curves on delayed and dense ant (T=100), 5 vmapped seeds, gpu preset.
# Writes straight into $OUT (a .partial.json after every chunk), so a call cut short keeps them.
# Usage: bash experiments/device/curves.sh SECONDS [ENV_STEPS] [DELAYS, default "20 0"; 0 = dense]
source experiments/device/setup.sh
timeout "${1:-450}" python experiments/baseline_curves.py --task ant --seeds 5 \
    --env-steps "${2:-1034240}" --settings ${3:-20 0} --out "$OUT" 2>&1 | tee "$OUT/curves_log.txt"
echo "curves exit: ${PIPESTATUS[0]}"
