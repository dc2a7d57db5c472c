# Table 2 on delayed ant T=100 (issue 8), and the shaping-drift question of session 10: UTILITY,
# shaping only, constraint only (r_theta = r) and SAC continued on one agent, 3 vmapped seeds.
# Resumes /tmp/pw/delayed_ant_ablation_s3 on a warm machine. Usage: bash experiments/device/ablation.sh SECONDS [NAME] (NAME: a run directory of baselines.sh on this warm machine, to share its agent)
source experiments/device/setup.sh
timeout "${1:-560}" python experiments/paper_tables.py --task ant --setting delayed --seeds 3 \
    --preset gpu --methods utility shaping-only constraint-only sac --out /tmp/paper_out \
    --work /tmp/pw --name "${2:-delayed_ant_ablation_s3}" --keep -- --improve-chunks 4 --no-progress \
    2>&1 | tee -a /tmp/ablation_log.txt
echo "ablation exit: ${PIPESTATUS[0]}"
cp /tmp/ablation_log.txt "$OUT/"; cp -r /tmp/paper_out "$OUT/paper"
(cd /tmp/pw && tar czf "$OUT/runs.tgz" --exclude=checkpoints --exclude=explanation_state \
    --exclude='*.png' --exclude='buffer*' .)
