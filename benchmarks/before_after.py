"""Learner time, acting speed and RWARE peak memory of several commits, measured one after another.

    python benchmarks/before_after.py c7059bc HEAD            # speed on each commit
    python benchmarks/before_after.py c7059bc HEAD --memory   # also RWARE peak RSS (slow)
    python benchmarks/before_after.py c7059bc HEAD --rounds 5 # medians of 5 turns each

Each commit is checked out into a temporary git worktree and measured in a fresh process that
imports ``sb3_emix`` from there (simple_spread N=3; learner = median of 25 gradient steps on 32
episodes, for EMIX's default reading, its "frozen" and "scaled" readings where the commit has
them, TwinQMIX and QMIX, with the page faults and system time per step; acting = median of
3 x 2500 steps with learning off; memory = peak RSS after 25k steps of rware tiny-2ag with
training). This produced the before/after tables of ``docs/changelog.md``; the load averages
before and after are printed with them.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

MEASURE = r"""
import json, resource, statistics, sys, time
sys.path.insert(0, sys.argv[1])
import torch as th
th.set_num_threads(1)
import sb3_emix
try:  # mpe2 >= 1.2 renamed it; the measured commits predate sb3_emix.envs.simple_spread
    from mpe2 import simple_spread_v4 as simple_spread_module
except ImportError:
    from mpe2 import simple_spread_v3 as simple_spread_module
from sb3_emix import EMIX
from sb3_emix.envs import RwareParallelEnv  # what every measured commit has (presets came later)
assert sb3_emix.__file__.startswith(sys.argv[1]), sb3_emix.__file__
def spread():
    return simple_spread_module.parallel_env(N=3, local_ratio=0.0, max_cycles=25, continuous_actions=False)
out = {}
if sys.argv[2] == "learner":
    name, kw = sys.argv[3], json.loads(sys.argv[4])
    try:
        model = EMIX("MlpPolicy", spread(), seed=0, device="cpu", learning_starts=10**9, **kw)
    except (TypeError, ValueError):  # a commit before surprise_update, or without this reading
        print(json.dumps(out))
        sys.exit(0)
    model.learn(1000)
    for _ in range(3):
        model.train(1, 32)
    times = []
    before = resource.getrusage(resource.RUSAGE_SELF)
    for _ in range(25):
        start = time.perf_counter()
        model.train(1, 32)
        times.append(time.perf_counter() - start)
    after = resource.getrusage(resource.RUSAGE_SELF)
    out[f"learner_{name}_ms"] = 1000 * statistics.median(times)
    # Fresh pages taken and kernel time per step (what reuse_freed_memory removes).
    out[f"learner_{name}_page_faults"] = (after.ru_minflt - before.ru_minflt) / 25
    out[f"learner_{name}_system_ms"] = 1000 * (after.ru_stime - before.ru_stime) / 25
elif sys.argv[2] == "acting":
    model = EMIX("MlpPolicy", spread(), seed=0, device="cpu", learning_starts=10**9)
    model.learn(200)
    rates = []
    for _ in range(3):
        start = time.perf_counter()
        model.learn(2500, reset_num_timesteps=False)
        rates.append(2500 / (time.perf_counter() - start))
    out["acting_sps"] = statistics.median(rates)
else:
    model = EMIX("MlpPolicy", RwareParallelEnv("rware-tiny-2ag-v2"), seed=0, device="cpu")
    model.learn(25000)
    out["rware_peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
print(json.dumps(out))
"""


# The learner's settings, each measured in a process of its own: in one process a model measured
# after others ran slower (by up to 1.5x), and glibc had by then raised its mmap threshold.
LEARNER_SETTINGS = {
    "EMIX": dict(beta=0.01, n_target_mixers=2),  # the commit's default reading
    "EMIX_frozen": dict(beta=0.01, n_target_mixers=2, surprise_update="frozen"),
    "EMIX_scaled": dict(beta=0.01, n_target_mixers=2, surprise_update="scaled"),
    "TwinQMIX": dict(beta=0.0, n_target_mixers=2),
    "QMIX": dict(beta=0.0, n_target_mixers=1),
}


def measure(tree: Path, what: str, *args: str) -> dict[str, float]:
    """
    Run one measurement in a fresh process importing ``sb3_emix`` from ``tree``.

    :param tree: a checkout of the repository
    :param what: ``"learner"`` (with a name and JSON settings), ``"acting"`` or ``"memory"``
    :param args: the learner's name and settings
    :return: the figures measured
    """
    command = [sys.executable, "-c", MEASURE, str(tree), what, *args]
    run = subprocess.run(command, check=True, capture_output=True, text=True)
    return json.loads(run.stdout.strip().splitlines()[-1])


def speed(tree: Path) -> dict[str, float]:
    """
    Every learner setting (one process each) and the acting rate of ``tree``.

    :param tree: a checkout of the repository
    :return: the figures measured
    """
    figures: dict[str, float] = {}
    for name, settings in LEARNER_SETTINGS.items():
        figures.update(measure(tree, "learner", name, json.dumps(settings)))
    figures.update(measure(tree, "acting"))
    return figures


def main() -> None:
    """Measure each commit given on the command line and print one JSON line per commit."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("commits", nargs="+", help="commits to measure, in order")
    parser.add_argument("--memory", action="store_true", help="also measure RWARE peak RSS (about a minute each)")
    parser.add_argument(
        "--rounds",
        type=int,
        default=1,
        help="measure the commits this many times, in turn, and report each figure's median over the rounds "
        "(the spread between fresh processes is 10-20%% on this machine)",
    )
    args = parser.parse_args()
    print(json.dumps({"load_average_before": os.getloadavg()}), flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        trees = {commit: Path(tmp) / commit for commit in args.commits}
        try:
            for commit, tree in trees.items():
                subprocess.run(["git", "worktree", "add", "--detach", "-q", str(tree), commit], check=True)
            rounds: dict[str, list[dict[str, float]]] = {commit: [] for commit in trees}
            for _ in range(args.rounds):
                # In turn, so that a slow spell of the machine falls on every commit alike.
                for commit, tree in trees.items():
                    figures = speed(tree)
                    if args.memory:
                        figures.update(measure(tree, "memory"))
                    rounds[commit].append(figures)
            print(json.dumps({"load_average_after": os.getloadavg()}), flush=True)
            for commit, runs in rounds.items():
                medians = {key: statistics.median(run[key] for run in runs) for key in runs[0]}
                print(json.dumps({"commit": commit, "rounds": len(runs), **medians}), flush=True)
        finally:
            for tree in trees.values():
                if tree.exists():
                    subprocess.run(["git", "worktree", "remove", "--force", str(tree)], check=True)


if __name__ == "__main__":
    main()
