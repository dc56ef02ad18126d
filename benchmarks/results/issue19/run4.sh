#!/bin/bash
# Issue 19's third pass (the surprise mixer's first layer in one gather, F.embedding_bag), on a
# quiet machine (nothing else running), one after another: learner and acting before/after
# (a699f9c, the end of the second pass), throughput.py, the overlap rates in fresh processes,
# the main job before and after in turns, the micro figures, what bounds QMIX's step, the
# fingerprints of both commits, and the JaxMARL-cadence row.
# BEFORE: a worktree of a699f9c. Run from the repository root: MAIN=$PWD BEFORE=... bash run4.sh
set -eu
cd "$MAIN"
. .venv/bin/activate
export OMP_NUM_THREADS=1 MPLBACKEND=Agg
OUT=benchmarks/results/issue19
stamp() { echo "$1 $(date +%H:%M:%S) load $(cut -d' ' -f1-3 /proc/loadavg)" >> $OUT/log4.txt; }
stamp start
python benchmarks/before_after.py a699f9c HEAD --rounds 2 > $OUT/before_after4.jsonl
stamp before_after
python benchmarks/throughput.py > $OUT/throughput4.txt 2>&1
stamp throughput
python $OUT/overlap_rates.py --rounds 5 > $OUT/overlap_rates4.txt 2>&1
stamp overlap_rates
PYTHONPATH="$BEFORE" sb3-emix train --no-gif --output /tmp/mainjob_before4 > $OUT/mainjob_before4.txt 2>&1
cp /tmp/mainjob_before4/summary.json $OUT/mainjob_before4_summary.json
stamp mainjob_before
sb3-emix train --no-gif --output /tmp/mainjob_after4 > $OUT/mainjob_after4.txt 2>&1
cp /tmp/mainjob_after4/summary.json $OUT/mainjob_after4_summary.json
stamp mainjob_after
python $OUT/micro.py > $OUT/micro4.txt 2>&1
stamp micro
python $OUT/gru_bound.py > $OUT/gru_bound.txt 2>&1
stamp gru_bound
python benchmarks/fingerprint.py --root "$BEFORE" > $OUT/fingerprint4_before.txt 2>&1
python benchmarks/fingerprint.py > $OUT/fingerprint4_after.txt 2>&1
stamp fingerprints
python benchmarks/cadence.py > $OUT/cadence4.txt 2>&1
stamp cadence
