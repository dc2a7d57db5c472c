# One call: the issue-4 explanation benchmark, then as much of the seed sweep as time allows.
# Usage: bash experiments/device/explain_then_sweep.sh EXPLAIN_SECONDS SWEEP_SECONDS
bash experiments/device/explain.sh "${1:-400}" explain_throughput
bash experiments/device/sweep.sh "${2:-150}"
