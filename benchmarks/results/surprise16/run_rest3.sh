#!/bin/bash
# Replaces run_rest2.sh's last step (started 21:00): the QMIX reference on simple_spread gets one
# worker as soon as a core is free (the 8x8 screen's third seed runs alone) and a second once the
# screen is over, both on the study spread-qmix, so that no core idles and none is shared by three.
set -u
cd "$RUNS"
export PYTHONPATH="$RUNS" OMP_NUM_THREADS=1 MPLBACKEND=Agg
. "$MAIN/.venv/bin/activate"
OUT="$MAIN/benchmarks/results/surprise16"
DB="sqlite:///$OUT/grid.db"
qmix_worker() {
  python benchmarks/learning.py --tasks simple_spread --methods QMIX --seeds 0 1 2 3 4 5 6 7 8 9 \
    --timesteps 100000 --eval-every 10000 --eval-episodes 20 --jobs 1 --out "$OUT" --storage "$DB" --study-name spread-qmix
}
# A core is free once the spread lane and one of the screen's first two seeds are done.
until ! pgrep -f "study-name spread$" > /dev/null && [ "$(ls "$OUT"/prescreen-8x8/runs/lbf-8x8-2p-2f-coop/*.csv 2>/dev/null | wc -l)" -ge 1 ]; do sleep 20; done
qmix_worker > "$OUT/../../../../run_qmix_a.log" 2>&1 &
while pgrep -f "lbf-8x8-2p-2f-coop --methods TwinQMIX" > /dev/null; do sleep 20; done
qmix_worker
wait
echo "run_rest3 done"
