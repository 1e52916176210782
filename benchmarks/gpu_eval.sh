#!/usr/bin/env bash
# One device call (<= 600 s): issue 6's acceptance table on a generated BOP test set of unseen objects (model vs
# retrieval-only vs untrained network; GT and default detections; CAD and NeRF templates), then issue 5's latency
# benchmark if time is left. WEIGHTS (default the shipped model), OBJ (default 10) objects.
source benchmarks/device_setup.sh
set -o pipefail
mkdir -p $OUT
REPO=$PWD; T0=$(date +%s)
WEIGHTS=${WEIGHTS:-$REPO/estimator/weights/opformer_small.safetensors}
{ nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv; git log -1 --format=%H 2>/dev/null; } | tee $OUT/env.txt
cd /tmp/pkg
timeout ${EVAL_S:-420} python $REPO/benchmarks/eval_bop.py --dataset /tmp/evalsynth --make-synth ${OBJ:-10} \
  --synth-scenes ${SCENES:-5} --synth-images 10 --weights $WEIGHTS --templates both --detections both --level 1 \
  --nerf-preset ${NERF_PRESET:-fast} --nerf-steps ${NERF_STEPS:-800} --nerf-views 40 --nerf-capture-size 256 \
  --template-cache /tmp/tcache --out /tmp/eval --progress 2>&1 | grep -v Warning | tail -30 | tee $OUT/eval.txt
echo "eval done at +$(( $(date +%s) - T0 )) s" | tee -a $OUT/eval.txt
cp /tmp/eval/eval_bop.json $OUT/ 2>/dev/null
LEFT=$(( 590 - $(date +%s) + T0 ))
[ -n "$BENCH" ] && [ $LEFT -gt 60 ] && { timeout $(( LEFT - 10 )) bash -c "$BENCH" 2>&1 | tail -40 | tee $OUT/bench.txt; }
ls -la $OUT
