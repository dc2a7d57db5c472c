# Issue 6 and Table 1 on delayed ant T=100: RICE, SIL, LIR and SAC continued on one SAC agent,
# 3 vmapped seeds, gpu preset. Keeps its run directory /tmp/pw/NAME, so that a later call on the
# same warm machine (ablation.sh SECONDS NAME) adds the UTILITY variants to the same agent.
# Usage: bash experiments/device/baselines.sh SECONDS [NAME]
source experiments/device/setup.sh
timeout "${1:-560}" python experiments/paper_tables.py --task ant --setting delayed --seeds 3 \
    --preset gpu --methods rice sil lir sac --out /tmp/paper_out \
    --work /tmp/pw --name "${2:-delayed_ant_s3}" --keep -- --improve-chunks 4 --no-progress \
    2>&1 | tee -a /tmp/baselines_log.txt
echo "baselines exit: ${PIPESTATUS[0]}"
cp /tmp/baselines_log.txt "$OUT/"; cp -r /tmp/paper_out "$OUT/paper"
(cd /tmp/pw && tar czf "$OUT/runs.tgz" --exclude=checkpoints --exclude=explanation_state \
    --exclude='*.png' --exclude='buffer*' .)
