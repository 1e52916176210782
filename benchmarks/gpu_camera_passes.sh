#!/usr/bin/env bash
# One device call (<= 560 s, carry .gl and .whl): camera refinement in two passes at 512 px (issue 24; BENCHMARKS.md,
# "Two passes at 512 px"): the pose-noise capture (0.3 deg / 2 mm on every pose) with the defaults, two passes with
# the 10x weaker regulariser, three passes, and one pass of twice the steps (the two passes' time); the clean capture
# with the defaults and two passes (what a second pass costs where nothing is wrong). Then the estimator's training
# step after 1c5c76a (the cdist as a matmul). Leaves $OUT/env.txt, log.txt, pace.txt, noise/ and clean/.
source benchmarks/device_setup.sh
R=$PWD; cd /tmp/pkg; mkdir -p $OUT; T0=$(date +%s)
left() { echo $(( ${BUDGET_S:-560} - $(date +%s) + T0 )); }
{ nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader
  python -c "import torch, triton; print('torch', torch.__version__, 'triton', triton.__version__)"; } > $OUT/env.txt
timeout 90 python $R/benchmarks/bench_train.py --skip gen --batch 64 --templates 8 --steps 20 2>&1 |
  grep -v Warning | tail -2 > $OUT/pace.txt
echo "pace done at +$(( $(date +%s) - T0 )) s" >> $OUT/env.txt
timeout $(( $(left) - 110 )) python $R/benchmarks/bench_camera_opt.py --out $OUT/noise --work /tmp/bco \
  --captures noise --variants "" "passes=2,camera_opt_reg=1e-5,camera_opt_focal_hold=1000" passes=3 steps=4000 \
  --deadline-s $(( $(left) - 200 )) 2>&1 | grep -E "psnr |pose error|CUDA graphs|Error" > $OUT/log.txt
echo "noise done at +$(( $(date +%s) - T0 )) s" >> $OUT/env.txt
timeout $(( $(left) - 5 )) python $R/benchmarks/bench_camera_opt.py --out $OUT/clean --work /tmp/bco \
  --captures opencv --variants "" passes=2 --deadline-s $(( $(left) - 75 )) 2>&1 |
  grep -E "psnr |CUDA graphs|Error" >> $OUT/log.txt
echo "all done at +$(( $(date +%s) - T0 )) s" >> $OUT/env.txt
