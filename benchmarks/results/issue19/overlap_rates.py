"""Joint steps/s of learn() with overlap_learning on simple_spread, EMIX's defaults and QMIX, in
fresh processes taken in turns: how much one throughput.py figure can move on this guest.

    python benchmarks/results/issue19/overlap_rates.py --rounds 5

Each process: 1,000 steps of warm-up (training from 32 episodes on, the learner process started),
then 5,000 timed steps at the paper's cadence. Prints one JSON line per process and the medians.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
import warnings

METHODS = {"EMIX": {}, "QMIX": {"beta": 0.0, "n_target_mixers": 1}}


def measure(method: str) -> float:
    """Joint steps/s of one process's timed window."""
    import torch as th

    from sb3_emix import EMIX
    from sb3_emix.presets import make_env

    th.set_num_threads(1)
    warnings.simplefilter("ignore")
    model = EMIX(
        "MlpPolicy",
        make_env("simple_spread"),
        seed=0,
        device="cpu",
        learning_starts=32,
        overlap_learning=True,
        **METHODS[method],
    )
    model.learn(1000)
    start = time.perf_counter()
    model.learn(5000, reset_num_timesteps=False)
    return 5000 / (time.perf_counter() - start)


def main() -> None:
    """Run the rounds, one process per figure, and print the medians."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--method", help=argparse.SUPPRESS)  # a child process's one measurement
    args = parser.parse_args()
    if args.method:
        print(json.dumps({"method": args.method, "sps": measure(args.method)}), flush=True)
        return
    rates: dict[str, list[float]] = {method: [] for method in METHODS}
    for _ in range(args.rounds):
        for method in METHODS:
            out = subprocess.run(
                [sys.executable, __file__, "--method", method], capture_output=True, text=True, check=True
            ).stdout
            row = json.loads(out.strip().splitlines()[-1])
            rates[method].append(row["sps"])
            print(json.dumps(row), flush=True)
    for method, values in rates.items():
        print(f"{method}: median {statistics.median(values):.0f}, range {min(values):.0f}-{max(values):.0f} steps/s")


if __name__ == "__main__":
    main()
