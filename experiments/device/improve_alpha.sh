# Does a cooler start of the inner SAC keep pi_hat's return? (session 45: with critics fitted
# first the hopper variants' first evaluation rose from 40-66 to 115-139, still below pi_hat's
# 203, while the inner temperature, learned from 1, was 0.80 after that chunk and the entropy
# 0.6-1.3 nats, the agent's -1.5.) SAC continued, UTILITY and constraint only on one delayed
# hopper agent (TASK to change it), 5 seeds, --improve-init-alpha ALPHA (0.1 by default),
# run at once as in tables123.sh; WARMUP adds --critic-warmup-updates. The records go to
# /tmp/alpha_out, not to the paper tables: merge them with
# `python experiments/paper_tables.py --merge /work/.device/N/paper --out results/improve_alpha`.
# Usage: bash experiments/device/improve_alpha.sh SECONDS [NAME]
export TASK=${TASK:-hopper} SEEDS=${SEEDS:-5} JOBS=${JOBS:-3} PAPER_OUT=/tmp/alpha_out
export EXTRA="--improve-init-alpha ${ALPHA:-0.1}${WARMUP:+ --critic-warmup-updates $WARMUP}"
bash experiments/device/paper_cell.sh improve_alpha "${1:-560}" \
    "${2:-delayed_${TASK}_s${SEEDS}_alpha${ALPHA:-0.1}${WARMUP:+_warmup$WARMUP}}" \
    sac utility constraint-only
