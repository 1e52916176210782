#!/usr/bin/env bash
# One device call (<= 600 s): renderer + estimator latency benchmarks, then GPU data generation and a short training
# run of the small OPFormer. Each stage has its own time limit so a slow one cannot starve the rest.
source benchmarks/device_setup.sh
set -o pipefail
mkdir -p $OUT
{ nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv; git log -1 --format=%H 2>/dev/null;
  python -c "import torch, triton; print('torch', torch.__version__, 'triton', triton.__version__)"; } | tee $OUT/env.txt
T0=$(date +%s)
timeout 60 python benchmarks/bench_renderer.py --levels 1 2 --repeats 2 2>&1 | tail -15 | tee $OUT/renderer.txt
timeout 100 python benchmarks/bench_estimator.py --json $OUT/estimator.json 2>&1 | tail -30 | tee $OUT/estimator.txt
echo "benchmarks done at +$(( $(date +%s) - T0 )) s"
timeout 110 python -m opformer_mf.estimator.training.data --out /tmp/d224 --objects 200 --images 40000 --size 224 \
  --workers 14 --shard-images 256 --max-minutes 1.4 --no-progress 2>&1 | tail -5 | tee $OUT/datagen.txt
echo "data done at +$(( $(date +%s) - T0 )) s"
timeout 240 python -m opformer_mf.estimator.training.loop --data /tmp/d224 --out /tmp/run --model-preset small --batch 32 \
  --templates-per-step 8 --lr 5e-4 --warmup 200 --steps 100000 --max-minutes 3.0 --time-schedule --workers 12 \
  --val-every 400 --ckpt-every 400 --log-every 50 --no-progress 2>&1 | tail -25 | tee $OUT/train.txt
echo "train done at +$(( $(date +%s) - T0 )) s"
cp /tmp/run/model.safetensors /tmp/run/metrics.jsonl /tmp/run/plot.png /tmp/run/summary.json $OUT/ 2>/dev/null
ls -la $OUT
