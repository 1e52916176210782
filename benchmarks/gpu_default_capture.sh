#!/usr/bin/env bash
# One device call (~300 s, carry .gl and .whl): what breaks `default`'s 31st training-step capture (issue 24;
# BENCHMARKS.md, "Pose noise at 512 px with a weaker regulariser and two passes"). It failed at about step 92, before
# any evaluation, three times on the corner capture; the 25th capture is the first that evicts a graph from the
# StepGraphs LRU (24). Two runs of `default:on@90` with a single held-out evaluation at 85 s: as the trainer has it,
# and with the LRU raised to 64 (no eviction). If only the first fails, eviction is the cause. Leaves $OUT/graphs.txt,
# lru24/ and lru64/bench_nerf.json.
source benchmarks/device_setup.sh
R=$PWD; cd /tmp/pkg; mkdir -p $OUT
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader > $OUT/graphs.txt
for lru in 24 64; do
  timeout 200 python - $R $lru $OUT/lru$lru <<'PY' 2>&1 | grep -v -E "Warning|it/s\]|s/it\]" | tail -3 >> $OUT/graphs.txt
import sys
repo, lru, out = sys.argv[1], int(sys.argv[2]), sys.argv[3]
sys.path.insert(0, repo + "/benchmarks")
from opformer_mf.nerf import step_graph
init = step_graph.StepGraphs.__init__
def patched(self, *a, **k):
    init(self, *a, **k)
    self.max_graphs = lru
step_graph.StepGraphs.__init__ = patched
import bench_nerf
sys.argv = ["bench_nerf.py", "--out", out, "--work", "/tmp/bn_d", "--outside", "--views", "120", "--only-onboarding",
            "--budgets", "--no-hashgrid", "--no-profile", "--curve-specs", "default:on@90", "--eval-at", "85",
            "--k-convention", "corner", "--deadline-s", "180"]
bench_nerf.main()
PY
  python - $OUT/lru$lru/bench_nerf.json $lru >> $OUT/graphs.txt 2>&1 <<'PY'
import json, sys
for k, c in json.load(open(sys.argv[1]))["curves"].items():
    s = c["train_stats"]
    print("LRU", sys.argv[2], k, s["steps"], s.get("graph_captures"), s.get("graph_replays"), str(s.get("graph_failed"))[:300])
PY
done
cat $OUT/graphs.txt
