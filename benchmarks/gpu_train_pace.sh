#!/usr/bin/env bash
# One device call (~4 min, carry .gl and .whl): which kernels make the estimator's training step slow
# (issue 21; BENCHMARKS.md, "What sets the training pace"): the step alone on synthetic batches, small preset, 224 px,
# K = 8, bf16 autocast; a torch.profiler table of one step (CUDA time per op), the step on the foreground template
# patches against the step on all of them (--no-pack), and the step with the backbone + adapter pass under
# torch.compile, at batches 32 and 64. Leaves $OUT/pace.txt.
source benchmarks/device_setup.sh
R=$PWD; cd /tmp/pkg; mkdir -p $OUT
{ nvidia-smi --query-gpu=name,driver_version --format=csv,noheader
  python -c "import torch; print('torch', torch.__version__)"
  timeout 120 python $R/benchmarks/bench_train.py --skip gen --batch 64 --templates 8 --steps 10 --profile 5 \
    --profile-ops 2>&1 | grep -v Warning | tail -45
  for extra in "" --no-pack; do
    timeout 100 python $R/benchmarks/bench_train.py --skip gen --batch 64 --templates 8 --steps 20 $extra 2>&1 |
      grep -v Warning | tail -2
  done
  for b in 32 64; do
    timeout 150 python $R/benchmarks/bench_train.py --skip gen --batch $b --templates 8 --steps 20 --compile 2>&1 |
      grep -v Warning | tail -2
  done; } > $OUT/pace.txt 2>&1
cat $OUT/pace.txt
