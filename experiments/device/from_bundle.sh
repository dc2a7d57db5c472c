# UTILITY's variants on the agent and explanations of a bundle that an earlier call brought back
# (paper_cell.sh writes $OUT/bundle_NAME.tgz; commit it under results/bundles/): no agent is
# trained and nothing is explained, so a probe costs only its methods' stages (compile and 4
# chunks). The task, setting, seeds and agent algorithm are the bundle's; the methods are among
# utility, shaping-only, constraint-only and shaping-no-diff (run at once, JOBS=3 by default);
# EXTRA adds `utility_jax.run` options (e.g. "--improve-init-alpha 0.1", "--theta-lr 1e-4");
# other ML-IRL options ("--irl-objective step", "--irl-iterations N", "--irl-reward-lr X",
# "--irl-alpha A") explain the agent again from the actors of a bundle exported from session
# 55's code on (230 s for 5 walker2d seeds at 120 iterations on an H100 in session 56, before
# the methods; older bundles refuse them), and so does an agent-only bundle
# (agent_bundle_NAME.tgz, from a cell cut before its explanation); such a run writes
# $OUT/bundle_NAME.tgz of its new explanations after the timed command (about 40 s; NO_BUNDLE=1
# skips it). The records go to /tmp/bundle_out (PAPER_OUT), not to the paper tables: on the dev
# CPU, `python experiments/paper_tables.py --bundle-records BUNDLE --out results/PROBE` adds the
# bundle's own run (its SAC continued and the variants at the defaults), and `--merge
# /work/.device/N/paper --out results/PROBE` this call's records, paired with that SAC continued.
# Usage: BUNDLE=results/bundles/X.tgz bash experiments/device/from_bundle.sh SECONDS NAME METHOD...
if [ -z "${BUNDLE:-}" ] || [ "$#" -lt 3 ]; then
  echo "usage: BUNDLE=results/bundles/X.tgz bash experiments/device/from_bundle.sh SECONDS NAME" \
       "METHOD [METHOD ...]" >&2
  exit 2
fi
read -r TASK SETTING SEEDS AGENT_ALGO < <(PYTHONPATH=$PWD:experiments python3 - "$BUNDLE" <<'PY'
import sys
from pathlib import Path

from paper_tables import bundle_cell
from utility_jax.portable import BundleError

try:
    print(*bundle_cell(Path(sys.argv[1])))
except BundleError as e:
    raise SystemExit(f"from_bundle.sh: {e}") from None
PY
) && [ -n "$SEEDS" ] || exit 1
export TASK SETTING SEEDS AGENT_ALGO JOBS=${JOBS:-3} PAPER_OUT=${PAPER_OUT:-/tmp/bundle_out}
export EXTRA="--from-bundle $BUNDLE ${EXTRA:-}"
seconds=$1 name=$2
shift 2
bash experiments/device/paper_cell.sh from_bundle "$seconds" "$name" "$@"
