#!/usr/bin/env bash
# One device call: where the estimator's time goes (profile_estimator.py) at this checkout and, when BASE names a
# commit, at that commit too (same card, same call), then bench_estimator.py's table at this checkout.
# Device run from the repo root, carry .gl and .whl:
#   BASE=b41c620 bash benchmarks/gpu_profile_estimator.sh   -> $OUT/{env.txt, prof/, prof_base/, estimator.json}
# Options (environment): EXPERIMENTS=1 (variants of the stages), COMPILE="decoder backbone" (torch.compile
# timings), TESTS=1|all (CUDA tests), BENCH=1 (bench_estimator.py --templates composite; BENCH_COMPILE=1 adds its
# compiled variant), NO_PROFILE=1 (skip profile_estimator.py).
REPO=$PWD
OUT=${OUT:-/tmp/out}
mkdir -p "$OUT"
{ nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv; git -C "$REPO" log -1 --format=%H; } \
  2>&1 | tee "$OUT/env.txt"
T0=$(date +%s)
if [ -n "$BASE" ]; then
  rm -rf /tmp/base && mkdir -p /tmp/base && git -C "$REPO" archive "$BASE" | tar -x -C /tmp/base
  cp "$REPO/benchmarks/profile_estimator.py" /tmp/base/benchmarks/
  cp -r "$REPO/.gl" "$REPO/.whl" /tmp/base/ 2>/dev/null
  (cd /tmp/base && source benchmarks/device_setup.sh && cd /tmp/pkg &&
   timeout 200 python /tmp/base/benchmarks/profile_estimator.py --out "$OUT/prof_base" 2>&1 | grep -v Warn | head -30)
  echo "base profile done at +$(( $(date +%s) - T0 )) s"
fi
source benchmarks/device_setup.sh
cd /tmp/pkg || exit 1
if [ -z "$NO_PROFILE" ]; then
  timeout 330 python "$REPO/benchmarks/profile_estimator.py" --out "$OUT/prof" ${EXPERIMENTS:+--experiments} \
    ${COMPILE:+--compile $COMPILE} 2>&1 | grep -v Warn | head -80
  echo "profile done at +$(( $(date +%s) - T0 )) s"
fi
if [ -n "$BENCH" ]; then
  timeout 300 python "$REPO/benchmarks/bench_estimator.py" --templates composite --json "$OUT/estimator.json" \
    --repeats 5 ${BENCH_COMPILE:+--compile} 2>&1 | grep -v Warn | tail -22
  echo "bench done at +$(( $(date +%s) - T0 )) s"
fi
if [ -n "$TESTS" ]; then  # the estimator's CUDA tests (the torch.compile one only with TESTS=all)
  K="cuda and not compiled"; [ "$TESTS" = all ] && K=cuda
  timeout 200 python -m pytest "$REPO/tests/estimator/test_pnp_batched.py" "$REPO/tests/estimator/test_matching.py" \
    "$REPO/tests/estimator/test_model.py" "$REPO/tests/estimator/test_pipeline.py" -p no:cacheprovider -q -k "$K" \
    -rs 2>&1 | tail -8
  echo "tests done at +$(( $(date +%s) - T0 )) s"
fi
