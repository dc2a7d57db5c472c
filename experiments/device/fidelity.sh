# Table 3 on delayed ant T=100 (issue 8): shaping without r - r_hat and RICE+constraint, with SAC
# continued as the control, 3 vmapped seeds. Run it after ablation.sh on the same warm machine
# with the same NAME to share that agent and its explanation (shaping only and constraint only,
# the other two columns of Table 3, come from ablation.sh).
# Usage: bash experiments/device/fidelity.sh SECONDS [NAME]
bash experiments/device/paper_cell.sh fidelity "${1:-560}" "${2:-delayed_ant_ablation_s3}" \
    sac shaping-no-diff rice-constraint
