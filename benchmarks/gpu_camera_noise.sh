#!/usr/bin/env bash
# One device call (<= 600 s, carry .gl and .whl): what is left of issue 24 after the sixth session of 2026-12-25
# (BENCHMARKS.md, "Pose noise at 512 px: what limits refinement").
#   1. the CUDA tests of the graph step (the forced failed capture: does the one-op capture end the generator's
#      capture mode?) and of camera refinement;
#   2. the 512 px pose-noise capture: the defaults, the regulariser 10x and 100x weaker (focal hold raised to keep the
#      focal as firm: at 512 px the L2 pull towards the given poses is estimated to hold back a few tenths of a px),
#      and two passes (the second trained afresh from the first's cameras); the clean capture with the defaults and
#      the 10x weaker regulariser, to see what it costs there;
#   3. `default` with the curve's held-out evaluations between steps (its capture failed 30 captures in, twice).
# Leaves under $OUT: env.txt, pytest.txt, log_noise.txt, log_default.txt, noise/ and clean/bench_camera_opt.json,
# default/bench_nerf.json, graphs.txt (8 files).
source benchmarks/device_setup.sh
R=$PWD; cd /tmp/pkg; mkdir -p $OUT; T0=$(date +%s)
left() { echo $(( ${BUDGET_S:-575} - $(date +%s) + T0 )); }
{ nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader
  python -c "import torch, triton; print('torch', torch.__version__, 'triton', triton.__version__)"; } > $OUT/env.txt
timeout 150 python -m pytest $R/tests/nerf/test_step_graph.py $R/tests/nerf/test_camera_opt.py -p no:cacheprovider \
  -q -rfs 2>&1 | tail -25 > $OUT/pytest.txt
echo "tests done at +$(( $(date +%s) - T0 )) s" >> $OUT/env.txt
timeout $(( $(left) - 150 )) python $R/benchmarks/bench_camera_opt.py --out $OUT/noise --work /tmp/bco \
  --captures noise --variants "" "camera_opt_reg=1e-5,camera_opt_focal_hold=1000" \
  "camera_opt_reg=1e-6,camera_opt_focal_hold=10000" passes=2 \
  --deadline-s $(( $(left) - 250 )) 2>&1 | grep -E "psnr |pose error|CUDA graphs|Error" > $OUT/log_noise.txt
timeout $(( $(left) - 130 )) python $R/benchmarks/bench_camera_opt.py --out $OUT/clean --work /tmp/bco \
  --captures opencv --variants "" "camera_opt_reg=1e-5,camera_opt_focal_hold=1000" --deadline-s $(( $(left) - 200 )) 2>&1 |
  grep -E "psnr |CUDA graphs|Error" >> $OUT/log_noise.txt
echo "noise done at +$(( $(date +%s) - T0 )) s" >> $OUT/env.txt
timeout $(( $(left) - 10 )) python $R/benchmarks/bench_nerf.py --out $OUT/default --work /tmp/bn_d --outside \
  --views 120 --only-onboarding --budgets --no-hashgrid --no-profile --curve-specs default:on@90 --k-convention corner \
  --deadline-s $(( $(left) - 40 )) 2>&1 | grep -v -E "Warning|it/s\]|s/it\]" | tail -8 > $OUT/log_default.txt
python - $OUT/default/bench_nerf.json > $OUT/graphs.txt 2>&1 <<'PY'
import json, sys
for k, c in json.load(open(sys.argv[1]))["curves"].items():
    s = c["train_stats"]
    print(k, s["steps"], round(s["seconds"], 1), s.get("graph_captures"), s.get("graph_replays"),
          str(s.get("graph_failed"))[:500], round(c["final"]["psnr"], 2),
          [(round(p["seconds"], 1), round(p["psnr"], 2)) for p in c["points"]])
PY
echo "all done at +$(( $(date +%s) - T0 )) s" >> $OUT/env.txt
