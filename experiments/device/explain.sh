# Issue 4: the explanation stage of one seed (m=10) of the pipeline's agent, with MC throughput
# and fidelity. Usage: bash experiments/device/explain.sh SECONDS NAME [more explain_throughput args]
source experiments/device/setup.sh
S="${1:-300}"; N="${2:-explain_throughput}"; shift 2
AG=(); [ -f /tmp/pw/delayed_ant_s3/agent/evaluation.json ] && AG=(--agent-run /tmp/pw/delayed_ant_s3)
timeout "$S" python benchmarks/explain_throughput.py "${AG[@]}" --out "/tmp/bench/$N.json" "$@" \
    2>&1 | tee "$OUT/${N}_log.txt"
echo "explain exit: ${PIPESTATUS[0]}"
cp "/tmp/bench/$N.json" "$OUT/" 2>/dev/null
(cd /tmp/bench && tar czf "$OUT/${N}_report.tgz" "${N}_report" 2>/dev/null)
