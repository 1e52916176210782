#!/usr/bin/env bash
# One device call (~2-3 min on an H100; each stage has its own time limit): issue 5's estimator latency with both PnP
# backends (bench_estimator.py), the PnP solvers alone on three workloads (bench_pnp.py), and first the CUDA tests of
# the batched PnP and the matching (sync counts, CUDA == CPU). Device run from the repo root, carry .whl:
#   bash benchmarks/gpu_estimator_latency.sh        -> $OUT/{env,pytest_cuda,pnp,estimator}.txt, pnp.json, estimator.json
# The Python runs from /tmp/pkg, so it imports the package that device_setup.sh links there (the scripts print its path).
REPO=$PWD
source benchmarks/device_setup.sh
set -o pipefail
OUT=${OUT:-/tmp/out}
mkdir -p "$OUT"
cd /tmp/pkg || exit 1
{ nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv; git -C "$REPO" log -1 --format=%H 2>/dev/null
  python -c "import torch, opformer_mf; print('torch', torch.__version__, 'cuda', torch.version.cuda, opformer_mf.__file__)"
} 2>&1 | tee "$OUT/env.txt"
T0=$(date +%s)
timeout 120 python -m pytest "$REPO/tests/estimator/test_pnp_batched.py" "$REPO/tests/estimator/test_matching.py" \
  "$REPO/tests/estimator/test_model.py" \
  -p no:cacheprovider -k cuda -rs 2>&1 | tail -15 | tee "$OUT/pytest_cuda.txt"
echo "CUDA tests done at +$(( $(date +%s) - T0 )) s"
timeout 150 python "$REPO/benchmarks/bench_pnp.py" --json "$OUT/pnp.json" 2>&1 | tail -20 | tee "$OUT/pnp.txt"
echo "bench_pnp done at +$(( $(date +%s) - T0 )) s"
timeout 300 python "$REPO/benchmarks/bench_estimator.py" --json "$OUT/estimator.json" 2>&1 | tail -30 \
  | tee "$OUT/estimator.txt"
echo "bench_estimator done at +$(( $(date +%s) - T0 )) s"
ls -la "$OUT"
