# Does a smaller outer step keep the shaping from ending the episodes? (docs/improve.md, session
# 43: on delayed hopper the shaped runs whose offset r_theta - r drifted below -2 per step learned
# to fall after 6-11 steps.) SAC continued, UTILITY and shaping only on one delayed hopper agent
# (TASK to change it), 5 seeds, --theta-lr THETA_LR (1e-4 by default), run at once as in
# tables123.sh. The records go to /tmp/theta_out, not to the paper tables: merge them with
# `python experiments/paper_tables.py --merge /work/.device/N/paper --out results/theta_lr`.
# Usage: bash experiments/device/theta_lr.sh SECONDS [NAME]
export TASK=${TASK:-hopper} SEEDS=${SEEDS:-5} JOBS=${JOBS:-3} PAPER_OUT=/tmp/theta_out
export EXTRA="--theta-lr ${THETA_LR:-1e-4}"
bash experiments/device/paper_cell.sh theta_lr "${1:-560}" \
    "${2:-delayed_${TASK}_s${SEEDS}_theta${THETA_LR:-1e-4}}" sac utility shaping-only
