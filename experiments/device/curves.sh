# Issue 2 item 6: SAC learning curves on delayed and dense ant (T=100), 5 vmapped seeds, gpu preset.
# Usage: bash experiments/device/curves.sh SECONDS [ENV_STEPS]
source experiments/device/setup.sh
mkdir -p /tmp/curves
timeout "${1:-450}" python experiments/baseline_curves.py --task ant --seeds 5 \
    --env-steps "${2:-1034240}" --out /tmp/curves 2>&1 | tee "$OUT/curves_log.txt"
echo "curves exit: ${PIPESTATUS[0]}"
cp /tmp/curves/*.json /tmp/curves/*.png "$OUT/" 2>/dev/null
