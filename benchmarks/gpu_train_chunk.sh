#!/usr/bin/env bash
# One stretch of a training run longer than one GPU job (one device call, <= 600 s): generate this chunk's data on
# the machine, resume the run from a carried state (or start it), train until the chunk's budget, validate on the
# fixed unseen split, score BOP19 AR with GT boxes, and leave under $OUT (<= 8 files, each <= 16 MiB):
#   state/{state.json,weights-00,moments-00,moments-01,rng}.safetensors   resumable state (compact: ~33 MiB)
#   model.safetensors (float16)   metrics.jsonl (the run's log: train, val/, heldout/, bop/ rows)   report.txt
# Run from the repository root (device_setup.sh is sourced here). Settings (environment):
#   RESUME      folder holding state/ and metrics.jsonl of the previous chunk, absolute or relative to the repository
#               root (absent: a new run). Two chunks in one call: run the script twice, the second with RESUME=$OUT
#               copied elsewhere (the second's $OUT then replaces the first's files; report.txt keeps both)
#   CHUNK_MIN   training minutes in this job (default 4)      TOTAL_MIN  the whole run's cosine schedule (default 12)
#   OBJECTS     new procedural objects of this chunk (default 500; chunk k uses seeds SEED0 + k*OBJECTS..)   DATA_MIN (1.4)
#   SEED0       first object seed of the run (default 0; a run from INIT takes seeds its model never saw)
#   LR (5e-4)  WARMUP (200)  VAL_OBJECTS (8 per validation set)  VAL_IMAGES (48)
#   PRESET (small)  VIT_DEPTH (preset's)  INIT (a model file to start a new run from)  RUN_NAME (run)
#   CONTINUE=1 with INIT and LOG: carry on the run that wrote INIT (committed float16 weights and the run's
#               metrics log LOG, both relative to the repository root), without its state: `train --continue-run`
#   EVAL (1: BOP19 AR with GT boxes of this model on the model card's 10 test objects and on 10 of the held-out family)
#   EVAL_SETS ("ev10 evh": the model card's set, the held-out family's; "ev10" alone for a shorter call)
#   BASELINES / BASELINES_EV10: eval_bop methods (e.g. model,retrieval,random) run with the shipped model on the
#   held-out-family / model-card set        BUDGET_S (560: the whole script's deadline)
#   REUSE_DATA=1: keep the training data and test sets a previous run of this script left in /tmp (two runs on the
#               same data in one call, e.g. the architecture comparison of issue 21 item 3)
#   SAVE (all: state/, model, metrics.jsonl; metrics: only metrics-$RUN_NAME.jsonl, so a second run keeps the first's)
#   BATCH (32: samples a step; with another, scale LR with it)   COMPILE=1: `train --compile` (the backbone under
#               torch.compile; BENCHMARKS.md, "The step on one NVIDIA H200")
#   PROFILE=1: before training, bench_train.py on synthetic batches of each PROFILE_BATCHES ("32 128": does a
#               larger batch give more samples a second?) and on this chunk's data at BATCH (the loader alone, and
#               20 steps' stage times)
REPO=$PWD; T0=$(date +%s); BUDGET_S=${BUDGET_S:-560}
source benchmarks/device_setup.sh
cd /tmp/pkg  # the repo root would shadow the package shim (device_setup.sh)
set -o pipefail
left() { echo $(( BUDGET_S - $(date +%s) + T0 )); }
CHUNK_MIN=${CHUNK_MIN:-4}; TOTAL_MIN=${TOTAL_MIN:-12}; OBJECTS=${OBJECTS:-500}; DATA_MIN=${DATA_MIN:-1.4}
PRESET=${PRESET:-small}; RUN=/tmp/${RUN_NAME:-run}; EVAL=${EVAL:-1}
if [ "$REUSE_DATA" = 1 ] && [ -d /tmp/d224 ]; then rm -rf /tmp/ev_* $RUN; else
  rm -rf /tmp/d224 /tmp/ev10 /tmp/evh /tmp/ev_* $RUN  # a warm machine keeps /tmp: 30+ GB of old data fill its disk
fi
mkdir -p $OUT $RUN; R=$OUT/report.txt
CHUNK=0
case "$RESUME" in /*|"") ;; *) RESUME=$REPO/$RESUME ;; esac  # relative to the repository root
if [ -n "$RESUME" ] && [ -f "$RESUME/state/state.json" ]; then
  cp $RESUME/metrics.jsonl $RUN/metrics.jsonl
  CHUNK=$(python -c "import json,sys; print(1 + max([-1] + [json.loads(l).get('chunk', -1) for l in open(sys.argv[1])]))" $RUN/metrics.jsonl)
  EXTRA="--resume-from $RESUME/state"
fi
if [ -z "$EXTRA" ] && [ "$CONTINUE" = 1 ] && [ -n "$INIT" ] && [ -f "$REPO/$LOG" ]; then
  cp $REPO/$LOG $RUN/metrics.jsonl
  CHUNK=$(python -c "import json,sys; print(1 + max([-1] + [json.loads(l).get('chunk', -1) for l in open(sys.argv[1])]))" $RUN/metrics.jsonl)
  EXTRA="--continue-run"
fi
[ -n "$VIT_DEPTH" ] && EXTRA="$EXTRA --vit-depth $VIT_DEPTH"
[ "$COMPILE" = 1 ] && EXTRA="$EXTRA --compile"
[ -n "$INIT" ] && EXTRA="$EXTRA --init-weights $REPO/$INIT"  # a new run starting from a model file (ignored on resume)
{ echo "chunk $CHUNK  preset $PRESET ${VIT_DEPTH:+vit_depth $VIT_DEPTH}  $(date -u +%FT%TZ)"
  nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader
  python -c "import torch, skimage; print('torch', torch.__version__, 'skimage', skimage.__version__)"; } | tee -a $R
[ "$REUSE_DATA" = 1 ] && [ -d /tmp/d224 ] && echo "training data reused: $(ls /tmp/d224 | wc -l) files" | tee -a $R ||
timeout $(( ${DATA_MIN%.*} * 60 + 90 )) python -m opformer_mf.estimator.train_data --out /tmp/d224 --objects $OBJECTS --images 100000 --size 224 \
  --workers 14 --shard-images 128 --max-minutes $DATA_MIN --seed $(( ${SEED0:-0} + CHUNK )) --object-seed $(( ${SEED0:-0} + CHUNK * OBJECTS )) \
  --no-progress 2>&1 | grep -v iCCP | tail -3 | tee -a $R
echo "data done at +$(( $(date +%s) - T0 )) s" | tee -a $R
BATCH=${BATCH:-32}
if [ "$PROFILE" = 1 ]; then  # what sets the pace: the step alone per batch size, the loader alone, the step's stages
  for b in ${PROFILE_BATCHES:-32 128}; do
    timeout 90 python $REPO/benchmarks/bench_train.py --skip gen --batch $b --templates 8 --steps 20 2>&1 |
      grep -v Warning | tail -4 | tee -a $R
  done
  timeout 150 python $REPO/benchmarks/bench_train.py --skip gen --data /tmp/d224 --batch $BATCH --templates 8 \
    --workers 12 --steps 20 --profile 20 --loader-workers 12 --loader-seconds 10 2>&1 | grep -v Warning |
    tail -30 | tee -a $R
fi
timeout $(( $(left) - 20 )) python -m opformer_mf.estimator.train --data /tmp/d224 --out $RUN --model-preset $PRESET \
  --batch $BATCH --templates-per-step 8 --lr ${LR:-5e-4} --warmup ${WARMUP:-200} --steps 1000000 --max-minutes $TOTAL_MIN \
  --job-minutes $CHUNK_MIN --time-schedule --workers 12 --val-every 1500 --ckpt-every 100000 --log-every 50 \
  --val-objects ${VAL_OBJECTS:-8} --val-heldout-objects ${VAL_OBJECTS:-8} --val-images ${VAL_IMAGES:-48} --val-workers 8 --state-precision compact \
  --no-progress $EXTRA 2>&1 | grep -v Warning | grep "train:\|step .*val/\|resumed\|Error\|error" | tail -12 | tee -a $R
echo "train done at +$(( $(date +%s) - T0 )) s" | tee -a $R
python - $RUN $CHUNK <<'PY'
import json, sys; from pathlib import Path
run, chunk = Path(sys.argv[1]), int(sys.argv[2])
s = json.loads((run / "summary.json").read_text()) if (run / "summary.json").is_file() else {}
row = {"step": s.get("steps"), "chunk": chunk, "chunk_summary": {k: s.get(k) for k in ("start_step", "steps", "samples",
       "job_train_seconds", "train_minutes_total", "final_loss", "parameters")}}
with open(run / "metrics.jsonl", "a") as f: f.write(json.dumps(row) + "\n")
PY
bop() {  # name dataset weights methods
  [ $(left) -lt 60 ] && { echo "skip $1: $(left) s left" | tee -a $R; return; }
  timeout $(( $(left) - 15 )) python $REPO/benchmarks/eval_bop.py --dataset $2 --weights $3 --methods $4 --templates cad \
    --detections gt --level 1 --device cuda --out /tmp/ev_$1 2>&1 | grep -A8 "^BOP19" | tee -a $R
  python - $RUN /tmp/ev_$1/eval_bop.json $1 <<'PY'
import json, sys; from pathlib import Path
run, res, name = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3]
if res.is_file():
    d = json.loads(res.read_text()); step = json.loads((run / "state" / "state.json").read_text())["step"]
    for r in d["rows"]:
        key = name if r["method"] == "model" else f"{name}_{r['method']}"
        row = {"step": step, f"{key}/ar": r["AR"], f"{key}/ar_vsd": r["AR_VSD"], f"{key}/ar_mssd": r["AR_MSSD"],
               f"{key}/ar_mspd": r["AR_MSPD"], f"{key}/estimates": r["n_estimates"], f"{key}/targets": r["n_targets"]}
        with open(run / "metrics.jsonl", "a") as f: f.write(json.dumps(row) + "\n")
PY
}
EVAL_SETS=${EVAL_SETS:-ev10 evh}
if [ "$EVAL" = 1 ]; then
  if [ -d /tmp/ev10 ] && [ -d /tmp/evh ]; then :; elif [ $(left) -lt 90 ]; then echo "skip the test sets: $(left) s left" | tee -a $R
  else timeout $(( $(left) - 30 )) python - <<'PY'  # the model card's test set (eval_bop.py --make-synth 10: seeds 3,000,000+) and the held-out family's
import numpy as np
from opformer_mf.synthetic.bop_synth import make_bop_synth, procedural_meshes
from opformer_mf.synthetic.objects import HELD_OUT_FAMILY
from opformer_mf.synthetic.procedural import make_object
print(make_bop_synth(procedural_meshes(10, seed=3000), "/tmp/ev10", n_scenes=5, images_per_scene=10,
                     objects_per_image=(3, 5), width=640, height=480, seed=3000, progress=False))
sizes = np.random.default_rng(3500).uniform(70, 180, 10)
meshes = [make_object(3_500_000 + i, HELD_OUT_FAMILY, size_mm=float(s)) for i, s in enumerate(sizes)]
print(make_bop_synth(meshes, "/tmp/evh", n_scenes=5, images_per_scene=10, objects_per_image=(3, 5), width=640,
                     height=480, seed=3500, progress=False))
PY
  fi
  [[ " $EVAL_SETS " == *" ev10 "* ]] && bop bop /tmp/ev10 $RUN/model.safetensors model
  [[ " $EVAL_SETS " == *" evh "* ]] && bop bop_heldout /tmp/evh $RUN/model.safetensors model
  # BASELINES: methods (model,retrieval,random) run with the model file SHIPPED (the repo's, or $SHIPPED)
  SHIPPED=${SHIPPED:-estimator/weights/opformer_small.safetensors}
  [ -n "$BASELINES" ] && bop shipped_heldout /tmp/evh $REPO/$SHIPPED $BASELINES
  [ -n "$BASELINES_EV10" ] && bop shipped /tmp/ev10 $REPO/$SHIPPED $BASELINES_EV10
fi
if [ "${SAVE:-all}" = metrics ]; then cp $RUN/metrics.jsonl $OUT/metrics-${RUN_NAME:-run}.jsonl; else
  mkdir -p $OUT/state
  cp $RUN/state/* $OUT/state/; cp $RUN/model.safetensors $RUN/metrics.jsonl $OUT/
fi
echo "all done at +$(( $(date +%s) - T0 )) s" | tee -a $R
ls -la $OUT $OUT/state
