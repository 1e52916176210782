#!/usr/bin/env bash
# One device call: the batched PnP Triton kernels against their torch twin (CUDA tests, bench_pnp.py), then the
# estimator end to end (bench_estimator.py, composite templates). Device run from the repo root, carry .gl and .whl:
#   bash benchmarks/gpu_pnp_kernels.sh   -> $OUT/{pnp.json, estimator.json}
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
source benchmarks/device_setup.sh; R=$PWD; cd /tmp/pkg || exit 1
nvidia-smi --query-gpu=name --format=csv,noheader; python -c "import torch, triton; print(torch.__version__, triton.__version__)"
T0=$(date +%s)
timeout 240 python -m pytest $R/tests/estimator/test_pnp_batched.py -p no:cacheprovider -q -k "cuda or triton or kernel" -rs 2>&1 | tail -6
echo "tests +$(( $(date +%s) - T0 ))s"
timeout 200 python $R/benchmarks/bench_pnp.py --kernels torch triton --round-size auto --repeats 10 --json $OUT/pnp.json 2>&1 | grep -v Warn | tail -14
echo "pnp +$(( $(date +%s) - T0 ))s"
timeout 240 python $R/benchmarks/bench_estimator.py --templates composite --json $OUT/estimator.json --repeats 5 2>&1 | grep -v Warn | tail -22
echo "est +$(( $(date +%s) - T0 ))s"
