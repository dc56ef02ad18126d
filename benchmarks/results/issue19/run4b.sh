#!/bin/bash
# run4.sh's main-job "before" imported the new code in its learner process: sb3-emix puts the
# working directory first on sys.path, and the spawned learner process inherits that path, so
# from the repository root it took main's sb3_emix while the acting process had the worktree's
# (its greedy returns and train/ logs equal the after run's to the last digit). This reruns the
# pair in turns, each from its own checkout's folder. Run: MAIN=$PWD BEFORE=... bash run4b.sh
set -eu
cd "$MAIN"
. .venv/bin/activate
export OMP_NUM_THREADS=1 MPLBACKEND=Agg
OUT=$MAIN/benchmarks/results/issue19
stamp() { echo "$1 $(date +%H:%M:%S) load $(cut -d' ' -f1-3 /proc/loadavg)" >> $OUT/log4.txt; }
stamp mainjob_pair_start
(cd "$BEFORE" && PYTHONPATH="$BEFORE" sb3-emix train --no-gif --output /tmp/mainjob_before4b > $OUT/mainjob_before4b.txt 2>&1)
cp /tmp/mainjob_before4b/summary.json $OUT/mainjob_before4b_summary.json
stamp mainjob_before4b
sb3-emix train --no-gif --output /tmp/mainjob_after4b > $OUT/mainjob_after4b.txt 2>&1
cp /tmp/mainjob_after4b/summary.json $OUT/mainjob_after4b_summary.json
stamp mainjob_after4b
