# Issue 2 item 7 (d): 1/5/20 vmapped SAC seeds on delayed ant T=100 (Brax's figure is known).
# Usage: bash experiments/device/sweep.sh SECONDS
source experiments/device/setup.sh
timeout "${1:-300}" python benchmarks/sac_throughput.py --skip-brax --out /tmp/bench/sac_throughput.json \
    2>&1 | tee "$OUT/sac_throughput_log.txt"
echo "sweep exit: ${PIPESTATUS[0]}"
cp /tmp/bench/sac_throughput.json "$OUT/" 2>/dev/null
