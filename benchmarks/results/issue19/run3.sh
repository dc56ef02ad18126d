#!/bin/bash
# Issue 19's second pass after its last two changes (foreach optimizers, the numpy epsilon-greedy
# choice), on a quiet machine (nothing else running), one after another: the learner and acting
# before/after this pass (e3237b8, the end of the first), throughput.py, the main job now (its
# "before" is run2.sh's) and the JaxMARL-cadence row; then, by hand, overlap_rates.py --rounds 5.
# Run from the repository root: MAIN=$PWD bash run3.sh
set -eu
cd "$MAIN"
. .venv/bin/activate
export OMP_NUM_THREADS=1 MPLBACKEND=Agg
OUT=benchmarks/results/issue19
stamp() { echo "$1 $(date +%H:%M:%S) load $(cut -d' ' -f1-3 /proc/loadavg)" >> $OUT/log3.txt; }
stamp start
python benchmarks/before_after.py e3237b8 HEAD --rounds 2 > $OUT/before_after3.jsonl
stamp before_after
python benchmarks/throughput.py > $OUT/throughput3.txt 2>&1
stamp throughput
sb3-emix train --no-gif --output /tmp/mainjob_after3 > $OUT/mainjob_after3.txt 2>&1
cp /tmp/mainjob_after3/summary.json $OUT/mainjob_after3_summary.json
stamp mainjob_after
python benchmarks/cadence.py > $OUT/cadence3.txt 2>&1
stamp cadence
