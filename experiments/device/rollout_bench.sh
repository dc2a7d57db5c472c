# The early-stopping rollouts against the full-length scan (benchmarks/rollout_early_stop.py) at
# T = 1000, one task after the other (TASKS, default "hopper halfcheetah": hopper's episodes end
# after about 120 steps; halfcheetah's never end early, so its row is the loop's own cost), each
# under SECONDS (default 240), the zero-action policy only (POLICIES; each program compiles
# apart, about 20-30 s each for MJX), median of 2 runs. Copies each task's JSON and the log to
# $OUT.
# Usage: bash experiments/device/rollout_bench.sh [SECONDS]
source experiments/device/setup.sh
log=/tmp/rollout_bench_log.txt
for task in ${TASKS:-hopper halfcheetah}; do
  timeout "${1:-240}" python benchmarks/rollout_early_stop.py --task "$task" \
      --episode-length 1000 --policies ${POLICIES:-zero} --repeats 2 \
      --out "$OUT/rollout_early_stop_${task}.json" 2>&1 | tee -a "$log"
  echo "rollout_bench $task exit: ${PIPESTATUS[0]}" | tee -a "$log"
done
cp "$log" "$OUT/"
