#!/usr/bin/env bash
# Installs torch's CPU build into the environment of PIP (the first argument):
#   1. TORCH_PIN from TORCH_INDEX alone (PyTorch's CPU wheel index by default), with a short
#      timeout and no retries: a stock package index would resolve torch to its CUDA build
#      (about 20 nvidia-* packages, several GB);
#   2. where that fails (the index is not reachable, or has no such wheel), TORCH_PIN from the
#      default index, saying so in one line (there, a local wheel or a mirror's CPU build).
# pip's own configuration still applies to step 1 (find-links, extra index URLs), so a machine
# whose local wheel files hold the CPU build gets it in step 1 even offline.
# TORCH_INDEX= (empty) skips step 1.  Used by the Makefile, check_wheel_install.sh and
# check_newcomer.sh.
set -euo pipefail
PIP=${1:?usage: install_torch.sh PIP}
PIN=${TORCH_PIN:-torch==2.13.0}
INDEX=${TORCH_INDEX-https://download.pytorch.org/whl/cpu}
TIMEOUT=${TORCH_INDEX_TIMEOUT:-10}
if [ -n "$INDEX" ]; then
    LOG=$(mktemp "${TMPDIR:-/tmp}/install-torch.XXXXXX")
    trap 'rm -f "$LOG"' EXIT
    if "$PIP" install -q --retries 0 --timeout "$TIMEOUT" --index-url "$INDEX" "$PIN" 2>"$LOG"; then
        exit 0
    fi
    why=$(grep -m1 -E '^ERROR' "$LOG" || tail -n1 "$LOG")
    echo "install_torch: $PIN is not on $INDEX from here (${why#ERROR: }); installing it from the default index instead (set TORCH_INDEX to a reachable CPU wheel index if that is the CUDA build)" >&2
fi
"$PIP" install -q "$PIN"
