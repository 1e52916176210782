#!/usr/bin/env bash
# One device call: the batched PnP Triton kernels against their torch twin (CUDA tests, bench_pnp.py), then the
# estimator end to end (bench_estimator.py, composite templates; COMPILE=1 adds its torch.compile'd run), and with
# CAPTURE="VARIANT ..." the capture orbit (bench_capture.py) with one more object NeRF per NerfConfig variant (and
# PLANE="VARIANT ..." the IoU of more PlaneMaskConfig variants of the refined masks; CAPTURE_ARGS: more bench_capture.py
# flags, e.g. --reference). PNP=0 / EST=0 / TESTS=0 skip the PnP kernel part / bench_estimator.py / the CUDA tests.
# Device run from the repo root, carry .gl and .whl:
#   COMPILE=1 CAPTURE="distortion_loss_weight=0" bash benchmarks/gpu_pnp_kernels.sh
#   -> $OUT/{pnp.json, estimator.json, estimator_compiled.json, bench_capture.json}
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
exec > >(tee "$OUT/log.txt") 2>&1  # what ran comes back even if the call is cut short
source benchmarks/device_setup.sh; R=$PWD; cd /tmp/pkg || exit 1
nvidia-smi --query-gpu=name --format=csv,noheader; python -c "import torch, triton; print(torch.__version__, triton.__version__)"
T0=$(date +%s)
if [ "${PNP:-1}" = 1 ]; then  # PNP=0 skips the PnP kernel tests and bench_pnp.py (already measured at that commit)
timeout 150 python -m pytest $R/tests/estimator/test_pnp_batched.py -p no:cacheprovider -q -k "cuda or triton or kernel" \
  -rs -W ignore::UserWarning 2>&1 | grep -v "^  " | tail -25
fi
if [ "${TESTS:-1}" = 1 ]; then  # TESTS=0 skips the refit and bf16 CUDA tests too
timeout 120 python -m pytest $R/tests/estimator/test_pnp_batched.py -k "refit" -p no:cacheprovider -q -rs 2>&1 | tail -3
timeout 120 python -m pytest $R/tests/estimator/test_pipeline.py $R/tests/estimator/test_backbone.py $R/tests/estimator/test_model.py -p no:cacheprovider \
  -q -k "bf16" -rs 2>&1 | grep -v "^  " | tail -25
fi
echo "tests +$(( $(date +%s) - T0 ))s"
if [ "${PNP:-1}" = 1 ]; then
timeout 150 python $R/benchmarks/bench_pnp.py --kernels torch triton --round-size auto --repeats 10 --json $OUT/pnp.json \
  2>&1 | grep -v Warn | tail -14
echo "pnp +$(( $(date +%s) - T0 ))s"
fi
if [ "${EST:-1}" = 1 ]; then
timeout 170 python $R/benchmarks/bench_estimator.py --templates composite --json $OUT/estimator.json --repeats 5 2>&1 \
  | grep -v Warn | tail -18
echo "est +$(( $(date +%s) - T0 ))s"
fi
if [ -n "$COMPILE" ]; then
  timeout 150 python $R/benchmarks/bench_estimator.py --templates composite --json $OUT/estimator_compiled.json \
    --repeats 5 --compile 2>&1 | grep -v Warn | tail -8
  echo "est compiled +$(( $(date +%s) - T0 ))s"
fi
if [ -n "$CAPTURE" ]; then
  V=(); for v in $CAPTURE; do V+=(--nerf-variant "$v"); done
  for v in $PLANE; do V+=(--plane-variant "$v"); done  # PLANE="band_px=6 threshold=0.05;rounds=5": mask IoU only
  # to a file under $OUT, not through tail, so what was printed comes back if the call is cut short
  timeout ${CAPTURE_S:-330} python $R/benchmarks/bench_capture.py --out /tmp/bc --sampler torch $CAPTURE_ARGS "${V[@]}" 2>&1 \
    | grep -v -E "Warn|INFO|^\{" > "$OUT/capture_log.txt"; tail -22 "$OUT/capture_log.txt"
  cp /tmp/bc/bench_capture.json "$OUT/" 2>/dev/null
  echo "capture +$(( $(date +%s) - T0 ))s"
fi
