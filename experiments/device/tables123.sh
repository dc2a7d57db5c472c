# Tables 1-3 of one task (issue 8): the SAC agent, then SAC continued, UTILITY, RICE, SIL, LIR,
# shaping only, constraint only, shaping without r - r_hat and RICE+constraint on that one agent,
# SEEDS vmapped seeds (default 5, the paper's count), gpu preset, delayed T=100 unless SETTING
# says otherwise. Once the agent exists, up to JOBS methods (default 9: all of them, the first
# going on with its own) run at once, each in a process of its own (paper_tables.py --jobs;
# Table 10 leaves such runs out: JOBS=1 runs them one after the other). Each method's record is
# written as it finishes, so a call cut short keeps them; repeat the same call on the same warm
# machine to go on.
# Usage: TASK=hopper bash experiments/device/tables123.sh SECONDS [NAME]
# (NAME: default ${SETTING:-delayed}_${TASK}_s${SEEDS}, resumed when an earlier call on the same
# machine was cut off.)
export SEEDS=${SEEDS:-5} JOBS=${JOBS:-9}
bash experiments/device/paper_cell.sh tables123 "${1:-560}" \
    "${2:-${SETTING:-delayed}_${TASK:-ant}_s${SEEDS}}" \
    sac utility rice sil lir shaping-only constraint-only shaping-no-diff rice-constraint
