"""Where the time of an overlapped EMIX run goes on this guest: CPU time of the acting (main)
process against the wall time, over fresh processes in a row.

    python benchmarks/results/issue19/overlap_cpu.py     # 6 processes; one JSON line each

Each process: 1,000 steps of warm-up (the learner process started), then 5,000 timed steps of
simple_spread at the paper's cadence with EMIX's defaults. ``main_cpu`` is the acting process's
CPU time over the timed steps; ``learner_cpu_total`` the learner process's over its whole life
(its start and imports included).
"""

from __future__ import annotations

import json
import resource
import subprocess
import sys
import time
import warnings


def child() -> None:
    """One process's measurement, printed as a JSON line."""
    import torch as th

    from sb3_emix import EMIX
    from sb3_emix.presets import make_env

    th.set_num_threads(1)
    warnings.simplefilter("ignore")
    model = EMIX(
        "MlpPolicy", make_env("simple_spread"), seed=0, device="cpu", learning_starts=32, overlap_learning=True
    )
    model.learn(1000)
    before = resource.getrusage(resource.RUSAGE_SELF)
    start = time.perf_counter()
    model.learn(5000, reset_num_timesteps=False)
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_SELF)
    model._overlap.process.close()
    learner = resource.getrusage(resource.RUSAGE_CHILDREN)
    main_cpu = after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime
    row = {
        "sps": round(5000 / wall),
        "wall_s": round(wall, 2),
        "main_cpu_s": round(main_cpu, 2),
        "main_cpu_ms_per_step": round(1000 * main_cpu / 5000, 3),
        "learner_cpu_total_s": round(learner.ru_utime + learner.ru_stime, 2),
    }
    print(json.dumps(row), flush=True)


if __name__ == "__main__":
    if sys.argv[1:] == ["--child"]:
        child()
    else:
        for _ in range(6):
            out = subprocess.run([sys.executable, __file__, "--child"], capture_output=True, text=True, check=True)
            print(out.stdout.strip().splitlines()[-1], flush=True)
