# Table 4 (AGENT_ALGO=ppo, the default) or Table 5 (AGENT_ALGO=td3) of one task (issue 8): that
# agent, then its algorithm continued, UTILITY, RICE, SIL and LIR on it, SEEDS vmapped seeds
# (default 5), gpu preset, delayed T=100, all six methods at once once the agent exists (JOBS,
# default 6). Resumable on the same warm machine, as tables123.sh.
# Usage: AGENT_ALGO=td3 TASK=hopper bash experiments/device/tables45.sh SECONDS [NAME]
# (NAME: default delayed_${TASK}_${AGENT_ALGO}_s${SEEDS}.)
export SEEDS=${SEEDS:-5} AGENT_ALGO=${AGENT_ALGO:-ppo} JOBS=${JOBS:-6}
bash experiments/device/paper_cell.sh tables45 "${1:-560}" \
    "${2:-${SETTING:-delayed}_${TASK:-ant}_${AGENT_ALGO}_s${SEEDS}}" sac utility rice sil lir
