#!/bin/bash
# The rest of issue 16's grid, second session: simple_spread seed 9 beside the sparse task's
# pre-screen (one core each), the pre-screen's rule, then the sparse grid, then the QMIX references.
# Run from a worktree of commit 35547ca: RUNS=/work/runs16 MAIN=/work/main bash run_rest.sh
set -u
cd "$RUNS"
export PYTHONPATH="$RUNS" OMP_NUM_THREADS=1 MPLBACKEND=Agg
. "$MAIN/.venv/bin/activate"
OUT="$MAIN/benchmarks/results/surprise16"
DB="sqlite:///$OUT/grid.db"
SEEDS="0 1 2 3 4 5 6 7 8 9"
python benchmarks/learning.py --tasks simple_spread --methods TwinQMIX EMIX-frozen EMIX-scaled --seeds $SEEDS \
  --timesteps 100000 --eval-every 10000 --eval-episodes 20 --jobs 1 --out "$OUT" --storage "$DB" --study-name spread &
python benchmarks/learning.py --tasks lbf-5x5-2p-1f-coop --methods TwinQMIX --seeds 100 101 102 \
  --eval-every 5000 --eval-episodes 20 --jobs 1 --out "$OUT/prescreen"
wait
screen() {  # the plan's screen: every seed's final greedy return >= 0.5
  python - "$1" <<'P'
import csv, sys
rows = list(csv.DictReader(open(sys.argv[1])))
final = {}
for r in rows:
    key = r["seed"]
    if key not in final or int(r["timesteps"]) > int(final[key]["timesteps"]):
        final[key] = r
returns = {k: float(v["eval_return_mean"]) for k, v in sorted(final.items())}
print("pre-screen final returns:", returns)
sys.exit(0 if len(returns) == 3 and all(v >= 0.5 for v in returns.values()) else 1)
P
}
if screen "$OUT/prescreen/learning.csv"; then
  TASK=lbf-5x5-2p-1f-coop; EXTRA=""
else
  python benchmarks/learning.py --tasks lbf-8x8-2p-2f-coop --methods TwinQMIX --seeds 100 101 102 \
    --eval-every 25000 --eval-episodes 20 --jobs 2 --out "$OUT/prescreen-8x8"
  if screen "$OUT/prescreen-8x8/learning.csv"; then
    TASK=lbf-8x8-2p-2f-coop; EXTRA="--eval-every 25000"
  else
    echo "no sparse task passed the pre-screen"; TASK=""
  fi
fi
if [ -n "${TASK:-}" ]; then
  python benchmarks/learning.py --tasks $TASK --methods TwinQMIX EMIX-frozen EMIX-scaled --seeds $SEEDS \
    --eval-every 5000 $EXTRA --eval-episodes 20 --jobs 2 --out "$OUT" --storage "$DB" --study-name lbf
  python benchmarks/learning.py --tasks $TASK --methods QMIX --seeds $SEEDS \
    --eval-every 5000 $EXTRA --eval-episodes 20 --jobs 2 --out "$OUT" --storage "$DB" --study-name lbf-qmix
fi
python benchmarks/learning.py --tasks simple_spread --methods QMIX --seeds $SEEDS \
  --timesteps 100000 --eval-every 10000 --eval-episodes 20 --jobs 2 --out "$OUT" --storage "$DB" --study-name spread-qmix
echo "run_rest done"
