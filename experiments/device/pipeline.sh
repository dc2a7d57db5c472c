# Delayed ant T=100, 3 vmapped seeds, gpu preset: SAC agent -> explanation -> UTILITY, SAC continued.
# Resumes /tmp/pw/delayed_ant_s3 when an earlier call on the same warm machine was cut off.
# Usage: bash experiments/device/pipeline.sh SECONDS
source experiments/device/setup.sh
timeout "${1:-540}" python experiments/paper_tables.py --task ant --setting delayed --seeds 3 \
    --preset gpu --methods utility sac --out /tmp/paper_out --work /tmp/pw --name delayed_ant_s3 \
    --keep -- --improve-chunks 4 --no-progress 2>&1 | tee -a /tmp/paper_log.txt
echo "pipeline exit: ${PIPESTATUS[0]}"
cp /tmp/paper_log.txt "$OUT/"; cp -r /tmp/paper_out "$OUT/paper"
(cd /tmp/pw && tar czf "$OUT/runs.tgz" --exclude=checkpoints --exclude=explanation_state \
    --exclude='*.png' --exclude='buffer*' .)
