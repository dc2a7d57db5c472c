# Shared body of pipeline.sh, baselines.sh, ablation.sh, fidelity.sh and tables123.sh: one
# paper_tables cell (delayed ant T=100 unless TASK / SETTING say otherwise), SEEDS vmapped seeds
# (3 unless SEEDS says otherwise), gpu preset, 4 improvement chunks, in the kept run directory
# /tmp/pw/NAME (resumed, and its agent shared, by a later call on the same warm machine).
# Copies the log, the accumulated tables and the run directories (without checkpoints) to $OUT.
# Usage: bash experiments/device/paper_cell.sh LABEL SECONDS NAME METHOD [METHOD ...]
# Another cell: TASK=hopper SETTING=dense bash experiments/device/baselines.sh 560 dense_hopper_s3
# (TASK: ant by default; SETTING: delayed by default, or another setting of paper_tables.py;
# SEEDS: vmapped seeds, 3 by default; AGENT_ALGO: sac by default, ppo / td3 for Tables 4-5;
# JOBS: methods run at once once the agent exists, 1 by default: paper_tables.py --jobs;
# PAPER_OUT: where the records go, /tmp/paper_out by default, copied to $OUT/paper; EXTRA: more
# `utility_jax.run` options, e.g. "--theta-lr 1e-4", see theta_lr.sh; OUT_TAG: a suffix of what
# goes to $OUT, the log, paper/ and runs.tgz, so that two cells run at once keep theirs apart:
# bundle_pair.sh).
label=$1 seconds=$2 name=$3
shift 3
source experiments/device/setup.sh
log=/tmp/${label}${OUT_TAG:-}_log.txt
timeout "$seconds" python experiments/paper_tables.py --task "${TASK:-ant}" \
    --setting "${SETTING:-delayed}" --seeds "${SEEDS:-3}" --agent-algo "${AGENT_ALGO:-sac}" \
    --jobs "${JOBS:-1}" --preset gpu --methods "$@" --out "${PAPER_OUT:-/tmp/paper_out}" \
    --work /tmp/pw --name "$name" --keep -- --improve-chunks 4 --no-progress ${EXTRA:-} 2>&1 \
    | stamp | tee -a "$log"
echo "$label exit: ${PIPESTATUS[0]}"
cp "$log" "$OUT/"; cp -r "${PAPER_OUT:-/tmp/paper_out}" "$OUT/paper${OUT_TAG:-}"
# runs.tgz holds the logs of methods run at once (--jobs; /tmp/pw/*.log) too: at most 8 files
# come back from a call, so they are not copied one by one.
(cd /tmp/pw && tar czf "$OUT/runs${OUT_TAG:-}.tgz" --exclude=checkpoints \
    --exclude=explanation_state --exclude=irl_progress --exclude='*.png' --exclude='buffer*' .)
# The run's bundle (utility_jax.portable: agent records and final actors, explanations without
# Q_omega, and the run's records; about 0.6 MB a seed) when its explanation is done: commit it under
# results/bundles/, and later calls run UTILITY's variants on the same agent without training
# or explaining it again (experiments/device/from_bundle.sh). A run from a bundle that imported
# its explanations makes none; one that explained the agent again makes one of its new
# explanations. A cell cut after its agent stage but before its explanation (the call's timeout)
# leaves an agent-only bundle, $OUT/agent_bundle_NAME.tgz (records and actors): from_bundle.sh
# with it continues the cell's UTILITY variants on another machine from the explanation stage.
# The explanation's state is checked here, not by a python start that fails: in session 64 a
# call cut before the explanation spent its last 30 s on that failure, and the agent-only
# export was killed half-written.
run=/tmp/pw/$name
if [ -z "${NO_BUNDLE:-}" ] && [ -f "$run/agent/evaluation.json" ] \
    && ! grep -q '"explained_again": false' "$run/config.json" 2> /dev/null; then
  if ! { [ -e "$run/explain/seed0/explanation_state" ] \
           && python -m utility_jax.portable export "$run" \
           "$OUT/bundle_$name.tgz" --records "${PAPER_OUT:-/tmp/paper_out}"; }; then
    python -m utility_jax.portable export "$run" "$OUT/agent_bundle_$name.tgz" --agent-only \
        --records "${PAPER_OUT:-/tmp/paper_out}" || echo "no bundle written (see above)"
  fi
fi
