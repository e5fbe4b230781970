#!/usr/bin/env bash
# The wheel works away from the source tree, as a user installs it (issue 30; `.ci/run` runs this):
#
#   bash tools/wheel_check.sh
#
# 1. `pip wheel . --no-deps` builds the wheel; it must hold the bundled sample, the codebook and the presets.
# 2. A fresh venv (no system packages: the wheel's declared dependencies must be enough) gets the pinned CPU
#    torch and the wheel, with environment.txt's versions as constraints so it does not drift.
# 3. From a folder with no checkout in it: `pow3rmap run` (the README's command one) maps the sample and prints
#    no warning; its mesh.ply has nothing the clean-up removes (read back by plyfile, with the checkout's
#    `pow3rmap.testing.mesh_defects`); and a run named by shipped presets (--config, --calib) maps too.
set -euo pipefail
cd "$(dirname "$0")/.."
checkout=$PWD
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT

python -m pip wheel . --no-deps -q -w "$work/wheel"
wheel=$(ls "$work"/wheel/pow3rmap-*.whl)
python - "$wheel" <<'EOF'
import sys, zipfile
names = set(zipfile.ZipFile(sys.argv[1]).namelist())
wanted = ["pow3rmap/presets/default.yaml", "pow3rmap/presets/ablation/L4.yaml", "pow3rmap/presets/calib/replica.yaml",
          "pow3rmap/presets/panels/bundled.yaml", "pow3rmap/data/sample_icl_livingroom1/calibration.yaml",
          "pow3rmap/data/codebooks/sift_default.npz"]
missing = [n for n in wanted if n not in names]
sys.exit(f"wheel check: the wheel lacks {', '.join(missing)}" if missing else 0)
EOF

python -m venv "$work/venv"
venv_python="$work/venv/bin/python"
"$venv_python" -m pip install -q torch==2.13.0
"$venv_python" -m pip install -q -c environment.txt "$wheel"

mkdir "$work/away" && cd "$work/away"
"$venv_python" -c "import pow3rmap, sys; sys.exit(not pow3rmap.__file__.startswith('$work/venv'))" \
  || { echo "wheel check: pow3rmap was not imported from the wheel" >&2; exit 1; }
"$work/venv/bin/pow3rmap" run > demo.log 2>&1 || { cat demo.log >&2; exit 1; }
if grep -qi "warn" demo.log; then
  echo "wheel check: the demo printed a warning:" >&2; cat demo.log >&2; exit 1
fi
(cd "$checkout" && python -c "
import sys
from pow3rmap.testing import mesh_defects
defects = mesh_defects('$work/away/runs/sample_icl_livingroom1/mesh.ply')
sys.exit(f'wheel check: the demo mesh was not cleaned up: {defects}' if any(defects.values()) else 0)")
"$work/venv/bin/pow3rmap" -q run --config default --calib calib/augmented_icl_nuim --max-frames 5 --out presets
test -s presets/mesh.ply && test -s presets/trajectory.txt
echo "wheel check: $(basename "$wheel") maps the sample from a fresh venv, quietly, to a cleaned mesh"
