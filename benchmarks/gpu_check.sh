#!/usr/bin/env bash
# The prepared GPU check for a lent device machine (issue 14 item 4): builds the extension if needed and runs
# benchmarks/gpu_check.py under a timeout that leaves time for a rerun within a 15-minute loan.
#   bash benchmarks/gpu_check.sh            # on the device machine, from the repository root
set -euo pipefail
cd "$(dirname "$0")/.."
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv || true
python -c "import msfnet_caffe._C" 2>/dev/null || MAX_JOBS=8 python setup.py build_ext --inplace > /tmp/gpu_check_build.log 2>&1
timeout 480 python benchmarks/gpu_check.py --device cuda "$@"
