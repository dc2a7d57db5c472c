# How well ML-IRL's pi_hat imitates a delayed agent, for variants of the ML-IRL budget and
# temperature (session 44: on delayed halfcheetah pi_hat scores -9.3 ± 5.6, below the zero
# action, against the agent's 59.0, so every UTILITY variant starts below zero there). Trains a
# 1-seed agent (gpu preset, delay 20, T = 100; kept in /tmp/pw/imitation_TASK and resumed by a
# later call on the same warm machine), then runs experiments/imitation_probe.py on its seed 0
# for VARIANTS (default: base it120 alpha03 bc1000; see the probe's VARIANTS), one ML-IRL each,
# the JSON written after every variant and the done ones skipped by the next call.
# Usage: TASK=halfcheetah bash experiments/device/imitation.sh SECONDS
source experiments/device/setup.sh
task=${TASK:-halfcheetah} end=$((SECONDS + ${1:-560}))
run=/tmp/pw/imitation_$task log=/tmp/imitation_${task}_log.txt
if [ ! -f "$run/agent/evaluation.json" ]; then
  if [ -f "$run/config.json" ]; then
    timeout $((end - SECONDS)) python -m utility_jax.run --resume "$run" --no-progress 2>&1 \
        | tee -a "$log"
  else
    timeout $((end - SECONDS)) python -m utility_jax.run --task "$task" --delay 20 \
        --episode-length 100 --preset gpu --seeds 1 --agent-only --out /tmp/pw \
        --name "imitation_$task" --no-progress 2>&1 | tee -a "$log"
  fi
fi
if [ -f "$run/agent/evaluation.json" ] && [ $((end - SECONDS)) -gt 30 ]; then
  timeout $((end - SECONDS)) python experiments/imitation_probe.py --agent-run "$run" \
      --preset gpu --variants ${VARIANTS:-base it120 alpha03 bc1000} \
      --out "/tmp/bench/imitation_$task.json" 2>&1 | tee -a "$log"
  echo "imitation exit: ${PIPESTATUS[0]}"
fi
cp "$log" "/tmp/bench/imitation_$task.json" "$OUT/" 2>/dev/null
