# Is pi_hat limited by ML-IRL's RL budget? (session 52, experiments/imitation_budget.py: on every
# delayed task pi_hat scores about what the agent's own SAC had after ML-IRL's 134,400 env steps
# and 8,000 updates; walker2d 104.0 against 104.2, far below the agent's 152.7.) SAC continued,
# UTILITY and constraint only on one delayed walker2d agent (TASK to change it), 5 seeds, with
# --irl-iterations ITERS (80 by default: 268,800 env steps and 16,000 updates, which the agent
# made by 522,240 env steps, where its curve is at 141-178), run at once as in tables123.sh.
# The explanation is not checkpointed inside: it takes about 276 s at 40 iterations on walker2d
# (158 s of it ML-IRL), so about 430 s at 80; give the agent and the explanation one call each
# on a warm machine (the run directory /tmp/pw/NAME is resumed), then the methods a third.
# The records go to /tmp/irl_out, not to the paper tables: merge them with
# `python experiments/paper_tables.py --merge /work/.device/N/paper --out results/irl_budget`.
# Usage: bash experiments/device/irl_budget.sh SECONDS [NAME]
export TASK=${TASK:-walker2d} SEEDS=${SEEDS:-5} JOBS=${JOBS:-3} PAPER_OUT=/tmp/irl_out
export EXTRA="--irl-iterations ${ITERS:-80}"
bash experiments/device/paper_cell.sh irl_budget "${1:-560}" \
    "${2:-delayed_${TASK}_s${SEEDS}_irl${ITERS:-80}}" sac utility constraint-only
