# Delayed ant T=100, 3 vmapped seeds, gpu preset: SAC agent -> explanation -> UTILITY, SAC continued.
# Resumes /tmp/pw/delayed_ant_s3 when an earlier call on the same warm machine was cut off.
# Usage: bash experiments/device/pipeline.sh SECONDS
bash experiments/device/paper_cell.sh paper "${1:-540}" delayed_ant_s3 utility sac
