# Does fitting the critics before the first actor update keep pi_hat's return? (session 44: on
# delayed hopper pi_hat scores 207 ± 30, but every UTILITY variant's first evaluation, after
# 51,200 env steps of updates from fresh critics, is 40-66; they climb back over the stage.)
# SAC continued, UTILITY and constraint only on one delayed hopper agent (TASK to change it), 5
# seeds, --critic-warmup-updates WARMUP (2000 by default: about one chunk's SAC updates at the
# gpu preset), run at once as in tables123.sh. The records go to /tmp/warmup_out, not to the
# paper tables: merge them with
# `python experiments/paper_tables.py --merge /work/.device/N/paper --out results/critic_warmup`.
# Usage: bash experiments/device/critic_warmup.sh SECONDS [NAME]
export TASK=${TASK:-hopper} SEEDS=${SEEDS:-5} JOBS=${JOBS:-3} PAPER_OUT=/tmp/warmup_out
export EXTRA="--critic-warmup-updates ${WARMUP:-2000}"
bash experiments/device/paper_cell.sh critic_warmup "${1:-560}" \
    "${2:-delayed_${TASK}_s${SEEDS}_warmup${WARMUP:-2000}}" sac utility constraint-only
