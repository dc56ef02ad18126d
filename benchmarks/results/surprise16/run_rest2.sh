#!/bin/bash
# Second half of run_rest.sh, started by hand at 20:17: seed 100 of lbf-5x5-2p-1f-coop ended at
# 0.000, which fails the pre-screen (every seed >= 0.5) whatever seeds 101 and 102 give, so their
# runs were stopped and the plan's next candidate screened. simple_spread seed 9 keeps running.
set -u
cd "$RUNS"
export PYTHONPATH="$RUNS" OMP_NUM_THREADS=1 MPLBACKEND=Agg
. "$MAIN/.venv/bin/activate"
OUT="$MAIN/benchmarks/results/surprise16"
DB="sqlite:///$OUT/grid.db"
SEEDS="0 1 2 3 4 5 6 7 8 9"
python benchmarks/learning.py --tasks lbf-8x8-2p-2f-coop --methods TwinQMIX --seeds 100 101 102 \
  --eval-every 25000 --eval-episodes 20 --jobs 2 --out "$OUT/prescreen-8x8"
while pgrep -f "study-name spread " > /dev/null; do sleep 30; done
python benchmarks/learning.py --tasks simple_spread --methods QMIX --seeds $SEEDS \
  --timesteps 100000 --eval-every 10000 --eval-episodes 20 --jobs 2 --out "$OUT" --storage "$DB" --study-name spread-qmix
echo "run_rest2 done"
