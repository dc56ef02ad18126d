#!/bin/bash
# Issue 19's figures on a quiet machine (nothing else running), one after another:
# the learner before/after, the main job before/after, throughput.py, the JaxMARL-cadence row.
# BEFORE: a worktree of f7edd96 (the commit before this session's speed changes).
set -eu
cd "$MAIN"
. .venv/bin/activate
export OMP_NUM_THREADS=1 MPLBACKEND=Agg
OUT=benchmarks/results/issue19
stamp() { echo "$1 $(date +%H:%M:%S) load $(cut -d' ' -f1-3 /proc/loadavg)" >> $OUT/log.txt; }
stamp start
python benchmarks/before_after.py f7edd96 HEAD --rounds 3 > $OUT/before_after.jsonl
stamp before_after
# The main job as it was before issue 19 (sequential learner, glibc's defaults) and as it is now.
PYTHONPATH="$BEFORE" sb3-emix train --no-overlap-learning --no-gif --output /tmp/mainjob_before > $OUT/mainjob_before.txt 2>&1
cp /tmp/mainjob_before/summary.json $OUT/mainjob_before_summary.json
stamp mainjob_before
sb3-emix train --no-gif --output /tmp/mainjob_after > $OUT/mainjob_after.txt 2>&1
cp /tmp/mainjob_after/summary.json $OUT/mainjob_after_summary.json
stamp mainjob_after
python benchmarks/throughput.py > $OUT/throughput.txt 2>&1
stamp throughput
python benchmarks/cadence.py > $OUT/cadence.txt 2>&1
stamp cadence
