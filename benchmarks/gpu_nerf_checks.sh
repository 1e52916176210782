#!/usr/bin/env bash
# One device call (<= 600 s): issue 24's checks at 512 px, `fast` at its own budget with camera refinement on and off,
# on the outside capture in the kinds named by CAPTURES (default "opencv corner"; also "noise" = K right + 0.3 deg /
# 2 mm on every pose, "small" = K half a pixel off + object spanning 0.25-0.35 of the frame). PRE (optional) runs
# first, e.g. CUDA tests. Keeps each run's bench_nerf.json (OUT/nerf_KIND.json) and a log; the plots are redrawn
# here with `bench_nerf.py --replot`.
source benchmarks/device_setup.sh
set -o pipefail
mkdir -p $OUT
REPO=$PWD; T0=$(date +%s)
{ nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv; } | tee $OUT/env.txt
cd /tmp/pkg
[ -n "$PRE" ] && { timeout ${PRE_S:-150} bash -c "$PRE" 2>&1 | grep -v Warning | tail -${PRE_LINES:-30} | tee $OUT/pre.txt; }
for kind in ${CAPTURES:-opencv corner}; do
  case $kind in
    opencv) flags="--k-convention opencv" ;;
    corner) flags="--k-convention corner" ;;
    noise) flags="--k-convention opencv --pose-noise 0.3 2" ;;
    small) flags="--k-convention corner --object-span 0.25 0.35" ;;
    *) echo "unknown capture kind $kind"; exit 2 ;;
  esac
  LEFT=$(( 590 - $(date +%s) + T0 ))
  [ $LEFT -lt 60 ] && { echo "skipped $kind: $LEFT s left" | tee -a $OUT/log.txt; continue; }
  echo "== $kind ($flags) at +$(( $(date +%s) - T0 )) s" | tee -a $OUT/log.txt
  timeout $(( LEFT - 5 )) python $REPO/benchmarks/bench_nerf.py --out /tmp/bn_out_$kind --work /tmp/bn_$kind --outside \
    --views 120 --only-onboarding --budgets --no-hashgrid --no-profile --curve-specs ${SPECS:-fast:on fast:off} \
    --deadline-s $(( LEFT - 20 )) $flags 2>&1 | grep -v -E "Warning|it/s\]|s/it\]" | tee -a $OUT/log.txt | tail -12
  cp /tmp/bn_out_$kind/bench_nerf.json $OUT/nerf_$kind.json 2>/dev/null
done
echo "done at +$(( $(date +%s) - T0 )) s" | tee -a $OUT/log.txt
ls -la $OUT
