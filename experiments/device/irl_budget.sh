# Is pi_hat limited by ML-IRL's RL budget? (session 52, experiments/imitation_budget.py: on every
# delayed task pi_hat scores about what the agent's own SAC had after ML-IRL's 134,400 env steps
# and 8,000 updates; walker2d 104.0 against 104.2, far below the agent's 152.7.) SAC continued,
# UTILITY and constraint only on one delayed walker2d agent (TASK to change it), 5 seeds, with
# --irl-iterations ITERS (120 by default: 390,400 env steps and 24,000 updates; session 43's
# walker2d agents were at 122.4 after 390,400 env steps and at 133.9 after their 24,000th update,
# at 778,240), run at once as in tables123.sh (the explanation shares the GPU with SAC
# continued only). ML-IRL's 40 iterations took 39-56 s of the explanation's 151-156 s in such
# cells on hopper (sessions 44-45, H200), 158 s of 276 s on walker2d where four baselines ran
# beside it (session 43), so 120 iterations add about 80-320 s; with the agent (191 s on
# walker2d) and the methods (about 210 s at once) the cell takes two calls on a warm machine
# (the run directory /tmp/pw/NAME is resumed, ML-IRL from its state saved once a minute).
# The records go to /tmp/irl_out, not to the paper tables: merge them with
# `python experiments/paper_tables.py --merge /work/.device/N/paper --out results/irl_budget`.
# OBJECTIVE=episode adds `--irl-objective episode` (ML-IRL's per-episode objective, session 54:
# docs/explain.md, "Terminations") and "_episode" to the run's name; REWARD_LR=X adds
# `--irl-reward-lr X` (ML-IRL's reward network's Adam step, session 56) and "_lrX".
# Usage: [TASK=walker2d] [ITERS=120] [OBJECTIVE=episode] [REWARD_LR=1e-4] \
#        bash experiments/device/irl_budget.sh SECONDS [NAME]
export TASK=${TASK:-walker2d} SEEDS=${SEEDS:-5} JOBS=${JOBS:-3} PAPER_OUT=/tmp/irl_out
export EXTRA="--irl-iterations ${ITERS:-120}${OBJECTIVE:+ --irl-objective $OBJECTIVE}\
${REWARD_LR:+ --irl-reward-lr $REWARD_LR}"
name=delayed_${TASK}_s${SEEDS}_irl${ITERS:-120}${OBJECTIVE:+_$OBJECTIVE}${REWARD_LR:+_lr$REWARD_LR}
bash experiments/device/paper_cell.sh irl_budget "${1:-560}" "${2:-$name}" \
    sac utility constraint-only
