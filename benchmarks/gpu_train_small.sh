#!/usr/bin/env bash
# One device call (<= 600 s): GPU data generation, then a time-limited training run of the small OPFormer whose
# model.safetensors comes back under $OUT. Optional: INIT=path/to/model.safetensors continues from earlier weights
# (fresh optimizer, short warm-up). Stage limits keep a slow stage from starving the export.
#   TRAIN_MIN (default 5.5)  DATA_MIN (default 1.4)  OBJECTS (default 250)  SEED (default 0)
source benchmarks/device_setup.sh
cd /tmp/pkg  # the repo root would shadow the package shim (device_setup.sh)
set -o pipefail
mkdir -p $OUT
TRAIN_MIN=${TRAIN_MIN:-5.5}; DATA_MIN=${DATA_MIN:-1.4}; OBJECTS=${OBJECTS:-250}; SEED=${SEED:-0}
{ nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv; git log -1 --format=%H 2>/dev/null;
  python -c "import torch, triton; print('torch', torch.__version__, 'triton', triton.__version__)"; } | tee $OUT/env.txt
T0=$(date +%s)
timeout 130 python -m opformer_mf.estimator.training.data --out /tmp/d224 --objects $OBJECTS --images 100000 --size 224 \
  --workers 14 --shard-images 256 --max-minutes $DATA_MIN --seed $SEED --no-progress 2>&1 | tail -5 | tee $OUT/datagen.txt
echo "data done at +$(( $(date +%s) - T0 )) s" | tee -a $OUT/datagen.txt
EXTRA=""; [ -n "$INIT" ] && EXTRA="--init-weights $INIT"
timeout $(( 600 - 25 - $(date +%s) + T0 )) python -m opformer_mf.estimator.training.loop --data /tmp/d224 --out /tmp/run \
  --model-preset small --batch 32 --templates-per-step 8 --lr 5e-4 --warmup ${WARMUP:-200} --steps 100000 \
  --max-minutes $TRAIN_MIN --time-schedule --workers 12 --val-every 1000 --ckpt-every 1000 --log-every 50 \
  --seed $SEED --no-progress $EXTRA 2>&1 | grep -v Warning | tail -40 | tee $OUT/train.txt
echo "train done at +$(( $(date +%s) - T0 )) s" | tee -a $OUT/train.txt
nvidia-smi --query-gpu=memory.used --format=csv >> $OUT/env.txt
cp /tmp/run/model.safetensors /tmp/run/metrics.jsonl /tmp/run/plot.png /tmp/run/summary.json /tmp/run/config.json $OUT/ 2>/dev/null
ls -la $OUT
