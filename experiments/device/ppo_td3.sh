# Issue 7: PPO vs Brax 0.14.2's PPO (same configuration), TD3 vs our SAC, delayed ant T=100.
# Usage: bash experiments/device/ppo_td3.sh SECONDS
source experiments/device/setup.sh
timeout "${1:-400}" python benchmarks/ppo_td3_throughput.py --out /tmp/bench/ppo_td3_throughput.json \
    2>&1 | tee "$OUT/ppo_td3_throughput_log.txt"
echo "ppo_td3 exit: ${PIPESTATUS[0]}"
cp /tmp/bench/ppo_td3_throughput.json "$OUT/" 2>/dev/null
