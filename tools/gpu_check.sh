#!/usr/bin/env bash
# The prepared CUDA check (docs/performance.md, "The CUDA check"): one GPU, at most 8 minutes, one summary table.
#
#   bash tools/gpu_check.sh [RESULTS_DIR]        # default: $OUT when set (the device tool), else gpu_check_results
#
# Steps, each with its own time limit so that one slow step cannot eat the others' (seconds):
#   tests    the CUDA parametrisations of the test suite (pytest -k cuda; CPU-only tests are not rerun)   150
#   syncs    the host-read budget on CUDA: torch's count of synchronisations per tracked frame               60
#   network  bench_network: fp32, bf16 weights, compiled, on the release configuration, random weights        150
#   backend  bench_backend at 50 and 500 keyframes                                                          90
#   pipeline bench_pipeline: the default and the hybrid mode, oracle, the shared TUM frames at stride 2       90
# then `python -m pow3rmap.tools.gpu_report RESULTS_DIR` prints the table.
#
# The machine needs the project's Python dependencies. A GPU machine without network access gets the small
# ones as wheels in .whl/ (tools/gpu_check_wheels.sh downloads them here; the device tool carries .whl):
# cholespy for the backend's sparse path, faiss-cpu. Open3D (~400 MB) cannot travel that way: the pipeline
# step runs the two-view modes only (no Open3D baseline) and, without asmk, with retrieval off (said in the
# table). Shared data: ../shared beside the checkout, or POW3RMAP_SHARED.
set -uo pipefail
cd "$(dirname "$0")/.."
RESULTS="${1:-${OUT:-gpu_check_results}}"
mkdir -p "$RESULTS"
export PYTHONUNBUFFERED=1 PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"

if compgen -G ".whl/*.whl" >/dev/null; then
  python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/gpu_check_site \
    .whl/*.whl && export PYTHONPATH="$PYTHONPATH:/tmp/gpu_check_site"
fi
SHARED="${POW3RMAP_SHARED:-../shared}"
TUM="$SHARED/data/tum_fr1_rpy_first30"

step() {  # step NAME SECONDS COMMAND...: run it, keep its log and status in RESULTS
  local name=$1 limit=$2; shift 2
  local t0=$SECONDS
  echo "== $name (limit ${limit}s): $*"
  timeout "$limit" "$@" >"$RESULTS/$name.log" 2>&1
  local rc=$?
  echo "{\"rc\": $rc, \"seconds\": $((SECONDS - t0))}" >"$RESULTS/$name.status.json"
  tail -n 3 "$RESULTS/$name.log"
}

{ nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader || echo "no nvidia-smi"
  python3 -c "import torch; print('torch', torch.__version__, 'cuda', torch.version.cuda, torch.cuda.is_available())"
  for m in open3d cholespy faiss asmk evo cv2 scipy yaml; do
    python3 -c "import $m" 2>/dev/null && echo "have $m" || echo "lack $m"; done
} >"$RESULTS/environment.txt" 2>&1
cat "$RESULTS/environment.txt"
RETRIEVAL=()
grep -q "lack asmk" "$RESULTS/environment.txt" && RETRIEVAL=(--set retrieval.enabled=false)

step tests 150 python3 -m pytest -q -p no:cacheprovider --continue-on-collection-errors -k "cuda" --junitxml="$RESULTS/tests.xml" tests
step syncs 60 python3 -m pytest -q -s -p no:cacheprovider --continue-on-collection-errors tests/tracking/test_host_read_budget.py -k cuda
step network 150 python3 -m pow3rmap.tools.bench_network --device cuda --variants fp32,bf16,compiled --runs 10 \
  --warmup 3 --json "$RESULTS/network.json"
step backend 90 python3 -m pow3rmap.tools.bench_backend --device cuda --keyframes 50,500 --repeats 3
step pipeline 90 python3 -m pow3rmap.tools.bench_pipeline "$TUM" --stride 2 --device cuda --modes default,hybrid \
  --set runtime.profile=true "${RETRIEVAL[@]}" --json "$RESULTS/pipeline.json"

python3 -m pow3rmap.tools.gpu_report "$RESULTS" | tee "$RESULTS/summary.txt"
