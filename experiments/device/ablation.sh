# Table 2 on delayed ant T=100 (issue 8), and the shaping-drift question of session 10: SAC
# continued (first, so that every variant cut short still has its own run's control), UTILITY,
# shaping only and constraint only (r_theta = r) on one agent, 3 vmapped seeds.
# Usage: bash experiments/device/ablation.sh SECONDS [NAME]
# (NAME: a run directory of an earlier call on this warm machine, to share its agent; default
# delayed_ant_ablation_s3, resumed when an earlier call on the same machine was cut off.)
bash experiments/device/paper_cell.sh ablation "${1:-560}" "${2:-delayed_ant_ablation_s3}" \
    sac utility shaping-only constraint-only
