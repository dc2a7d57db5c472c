# Table 2 on delayed ant T=100 (issue 8), and the shaping-drift question of session 10: UTILITY,
# shaping only, constraint only (r_theta = r) and SAC continued on one agent, 3 vmapped seeds.
# Usage: bash experiments/device/ablation.sh SECONDS [NAME]
# (NAME: a run directory of baselines.sh on this warm machine, to share its agent; default
# delayed_ant_ablation_s3, resumed when an earlier call on the same machine was cut off.)
bash experiments/device/paper_cell.sh ablation "${1:-560}" "${2:-delayed_ant_ablation_s3}" \
    utility shaping-only constraint-only sac
