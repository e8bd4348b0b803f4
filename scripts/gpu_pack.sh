#!/usr/bin/env bash
# Moved to tools/device/gpu_pack.sh (device plumbing, not a user tool); this path stays so runs
# that name it keep working.
exec bash "$(dirname "$0")/../tools/device/gpu_pack.sh" "$@"
