# Moved to tools/device/gpu_install.sh (device plumbing, not a user tool); this path stays so
# runs that source it (`. scripts/gpu_install.sh`) keep working.
. "$(dirname "${BASH_SOURCE[0]}")/../tools/device/gpu_install.sh"
