# A probe of UTILITY's variants on a bundle's agent and explanations with its paired control:
# two from_bundle.sh runs at once on the one GPU, the control at the defaults and the probe
# with PROBE (`utility_jax.run` options), each of METHODS (utility constraint-only by
# default) in a process of its own (JOBS=3). The bundle's own variants may have run with other
# options (session 53's hopper bundle: --improve-init-alpha 0.1), so a probe needs a control
# on the same agent; SAC continued is the bundle's. What comes back: $OUT/paper_control and
# $OUT/paper_probe (the records: merge each with `python experiments/paper_tables.py --merge
# /work/.device/N/paper_control --out results/PROBE`, and likewise paper_probe), the runs
# (runs_control.tgz, runs_probe.tgz) and the two logs.
# Usage: BUNDLE=results/bundles/X.tgz PROBE="--improve-init-alpha 0.1" \
#        bash experiments/device/bundle_pair.sh SECONDS [NAME]
if [ -z "${BUNDLE:-}" ] || [ -z "${PROBE:-}" ]; then
  echo "usage: BUNDLE=results/bundles/X.tgz PROBE=\"RUN OPTIONS\" bash" \
       "experiments/device/bundle_pair.sh SECONDS [NAME]" >&2
  exit 2
fi
# Installed once here, not by the two cells at once.
source experiments/device/setup.sh > /dev/null || exit 1
seconds=${1:-330} name=${2:-$(basename "$BUNDLE" .tgz)}
name=${name#bundle_}
methods=${METHODS:-utility constraint-only}
(OUT_TAG=_control PAPER_OUT=/tmp/bp_control EXTRA="" \
    bash experiments/device/from_bundle.sh "$seconds" "${name}_control" $methods \
    > /tmp/bp_control.txt 2>&1) &
# The second starts once the first's imports are done, so that their start-ups do not contend.
sleep 20
OUT_TAG=_probe PAPER_OUT=/tmp/bp_probe EXTRA="$PROBE" \
    bash experiments/device/from_bundle.sh "$seconds" "${name}_probe" $methods \
    > /tmp/bp_probe.txt 2>&1
wait
for side in control probe; do
  echo "== $side"; grep -E "^\[paper_tables\]|exit:|: [-0-9.]+ ± " "/tmp/bp_$side.txt" | tail -12
done
