# Issue 6 and Table 1 on delayed ant T=100: RICE, SIL, LIR and SAC continued on one SAC agent,
# 3 vmapped seeds, gpu preset. Keeps its run directory /tmp/pw/NAME, so that a later call on the
# same warm machine (ablation.sh SECONDS NAME) adds the UTILITY variants to the same agent.
# Usage: bash experiments/device/baselines.sh SECONDS [NAME]
bash experiments/device/paper_cell.sh baselines "${1:-560}" "${2:-delayed_ant_s3}" rice sil lir sac
