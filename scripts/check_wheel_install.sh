#!/usr/bin/env bash
# A plain (non-editable) install, checked end to end (`make check-wheel`):
#   1. makes a new venv outside the repository and, with its pip, builds the wheel from a clean
#      copy of the working tree (tracked and untracked, not ignored, files: no stale build/);
#   2. installs torch (TORCH_PIN), then the wheel (not editable);
#   3. from another folder: hmc-usd --help / train --help, the package's metadata (SPDX licence,
#      LICENSE file, help(hmc_usd.retarget)'s signature), hmc-usd retarget on a sample stage;
#   4. the README's fine-tuning command on the real characters ($REAL), shortened by --steps
#      (CHECK_STEPS), with --mix-base 0.5 when the base training data is there (HMC_DATA_DIR,
#      default <repo>/.cache/hmc_data), then hmc-usd retarget with its weights via $HMC_USD_WEIGHTS.
# Exits non-zero at the first failing step.  Environment: PY (makes the venv), TORCH_PIN, REAL,
# CHECK_STEPS, CHECK_DIR (kept afterwards; default a new temporary folder), CHECK_REUSE_VENV=1
# (keep CHECK_DIR's venv from an earlier run and only reinstall the wheel: a quicker rerun).
set -euo pipefail

REPO=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
PY=${PY:-python3}
TORCH_PIN=${TORCH_PIN:-torch==2.13.0}
REAL=${REAL:-$REPO/../shared/data/real}
CHECK_STEPS=${CHECK_STEPS:-20}
WORK=${CHECK_DIR:-$(mktemp -d "${TMPDIR:-/tmp}/hmc-check-wheel.XXXXXX")}
BASE_DATA=${HMC_DATA_DIR:-$REPO/.cache/hmc_data}
mkdir -p "$WORK"
[ -d "$REAL" ] && REAL=$(cd "$REAL" && pwd)  # absolute: the commands run from another folder
step() { printf '\n== %s\n' "$*"; }

BIN=$WORK/venv/bin
REUSE=
[ "${CHECK_REUSE_VENV:-}" = 1 ] && [ -x "$BIN/hmc-usd" ] && REUSE=1
step "${REUSE:+reused }venv $WORK/venv; the wheel from a clean copy of $REPO"
rm -rf "$WORK/src" "$WORK/wheelhouse"
[ -n "$REUSE" ] || { rm -rf "$WORK/venv"; "$PY" -m venv "$WORK/venv"; }
mkdir -p "$WORK/src"
(cd "$REPO" && git ls-files -z -co --exclude-standard | while IFS= read -r -d '' f; do
    [ -f "$f" ] && printf '%s\0' "$f"; done | xargs -0 cp --parents -t "$WORK/src")
"$BIN/pip" wheel -q --no-deps -w "$WORK/wheelhouse" "$WORK/src"
WHEEL=$(ls "$WORK"/wheelhouse/hmc_usd-*.whl)
echo "$WHEEL"

if [ -n "$REUSE" ]; then
    step "the wheel again (not editable; torch and the dependencies kept)"
    "$BIN/pip" install -q --force-reinstall --no-deps "$WHEEL"
else
    step "$TORCH_PIN, then the wheel (not editable)"
    "$REPO/scripts/install_torch.sh" "$BIN/pip"  # TORCH_PIN from TORCH_INDEX (CPU), else the default index
    "$BIN/pip" install -q "$WHEEL"
fi

RUN=$WORK/run
rm -rf "$RUN"
mkdir -p "$RUN/out"
cd "$RUN"  # outside the repository: nothing may resolve against it

step "hmc-usd --help, hmc-usd train --help"
"$BIN/hmc-usd" --help >/dev/null
"$BIN/hmc-usd" train --help | grep -q -- "--init FILE|default"

step "installed package: location, licence, help(hmc_usd.retarget)"
"$BIN/python" - <<'EOF'
import inspect
from importlib import metadata
from pathlib import Path

import hmc_usd

assert "site-packages" in hmc_usd.__file__, hmc_usd.__file__
meta = metadata.metadata("hmc-usd")
assert meta["License-Expression"] == "Apache-2.0", meta["License-Expression"]
licence = [f for f in metadata.files("hmc-usd") if f.name == "LICENSE"]
assert licence and "Apache License" in licence[0].read_text(), licence
params = list(inspect.signature(hmc_usd.retarget).parameters)
assert params[:3] == ["stage", "target", "source"], params
assert (Path(hmc_usd.__file__).parent / "configs" / "fine_tune_user.json").is_file()
print(hmc_usd.__file__, meta["License-Expression"], f"retarget({', '.join(params)})")
EOF

step "hmc-usd retarget on a sample stage"
"$BIN/hmc-usd" retarget "$REPO/sample_stages/walk_to_tall.usda" --target /World/Tall --frames 1:30 \
    -o out/walk_to_tall.hmc.usdc --rig -q

if [ ! -d "$REAL" ]; then
    echo "check-wheel: $REAL is missing: skipped the fine-tuning run" >&2
    exit 0
fi
MIX=()
if [ -d "$BASE_DATA" ]; then
    export HMC_DATA_DIR=$BASE_DATA
    MIX=(--mix-base 0.5)
else
    echo "check-wheel: no base training data at $BASE_DATA: fine-tuning without --mix-base" >&2
fi
step "README fine-tuning command on $REAL (--steps $CHECK_STEPS${MIX:+, --mix-base 0.5 from $BASE_DATA})"
"$BIN/hmc-usd" train --config fine_tune_user --init default --data "$REAL" "${MIX[@]}" -o runs/studio \
    --steps "$CHECK_STEPS" -q
for f in best.pt last.pt log.csv val.csv data.json loss.png; do
    [ -s "runs/studio/$f" ] || { echo "check-wheel: runs/studio/$f is missing" >&2; exit 1; }
done

step "hmc-usd retarget with the fine-tuned weights (HMC_USD_WEIGHTS)"
HMC_USD_WEIGHTS=runs/studio/best.pt "$BIN/hmc-usd" retarget "$REPO/sample_stages/walk_to_tall.usda" \
    --target /World/Tall --frames 1:30 -o out/walk_to_tall.ft.hmc.usdc --json | tee out/ft.json
grep -q "runs/studio/best.pt" out/ft.json
echo
echo "check-wheel: OK ($WORK)"
