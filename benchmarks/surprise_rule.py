"""The decision rule of the surprise comparison (benchmarks/results/surprise16/PLAN.md), applied.

    python benchmarks/surprise_rule.py                       # the committed grid's runs
    python benchmarks/surprise_rule.py --out OTHER_FOLDER    # another copy of the grid

For each task and EMIX reading: the paired difference from TwinQMIX (mean, 95% t-interval,
Wilcoxon p), the task's delta as the plan fixes it, and whether the lower end clears -delta.
``scaled`` becomes the default only if every task of the grid clears it and the mean difference
is positive on at least two tasks; a task with missing cells leaves the verdict open. No sparse
task passed the pre-screen (both of the plan's candidates failed it), so, as the plan says, the grid
runs without one.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from learning_report import collect_rows, final_rows, mean_ci95, paired_differences, wilcoxon_p

# The sparse task of the plan, had one passed its pre-screen: TwinQMIX's final greedy return was 0.000
# on lbf-5x5-2p-1f-coop (seed 100, 100k steps) and on lbf-8x8-2p-2f-coop (seeds 100 and 101, 500k),
# against the screen's 0.5 on every seed (prescreen/, prescreen-8x8/).
SPARSE_TASK: str | None = None
SPARSE_SCREENED = True
TASKS = ("climbing", "penalty", "simple_spread", *([SPARSE_TASK] if SPARSE_TASK else []))
READINGS = ("EMIX-frozen", "EMIX-scaled")
BASELINE = "TwinQMIX"
SEEDS = tuple(range(10))
# The plan's delta: 5% of the payoff range for the matrix games (max - min joint payoff).
PAYOFF_RANGE = {"climbing": 11 - (-30), "penalty": 10 - (-100)}


def delta(rows: list[dict], task: str) -> float:
    """
    The plan's delta for ``task``: 5% of the payoff range, or of TwinQMIX's gain over the
    untrained policy (NaN when that gain is not positive: the task cannot judge the rule).

    :param rows: the grid's rows
    :param task: preset name
    :return: delta
    """
    if task in PAYOFF_RANGE:
        return 0.05 * PAYOFF_RANGE[task]
    start = [r["eval_return_mean"] for r in rows if r["task"] == task and r["timesteps"] == 0]
    final = [r["eval_return_mean"] for r in final_rows(rows) if r["task"] == task and r["method"] == BASELINE]
    if not start or not final:
        return float("nan")
    gain = float(np.mean(final) - np.mean(start))
    return 0.05 * gain if gain > 0 else float("nan")


def main(argv: Sequence[str] | None = None) -> int:
    """
    Print the rule's table and verdict.

    :param argv: the command line's arguments (default: ``sys.argv[1:]``)
    :return: the exit status
    """
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="benchmarks/results/surprise16", help="the grid's output folder")
    args = parser.parse_args(argv)
    rows = collect_rows(Path(args.out), list(TASKS), [BASELINE, *READINGS], list(SEEDS))
    print("| task | delta | reading | seeds | mean [95% CI] | Wilcoxon p | lower end > -delta |")
    print("|---|---:|---|---:|---|---:|---|")
    verdict_open = SPARSE_TASK is None and not SPARSE_SCREENED
    clears, positive = {r: True for r in READINGS}, {r: 0 for r in READINGS}
    for task in TASKS:
        d = delta(rows, task)
        for reading in READINGS:
            seeds, final, _ = paired_differences(rows, task, reading, BASELINE)
            if len(seeds) < len(SEEDS) or np.isnan(d):
                verdict_open = True
            if not seeds:
                print(f"| {task} | {d:.3g} | {reading} | 0 | (not run) | | |")
                continue
            mean, half = mean_ci95(list(final))
            ok = mean - half > -d
            clears[reading] &= bool(ok)
            positive[reading] += int(mean > 0)
            print(
                f"| {task} | {d:.3g} | {reading} | {len(seeds)} | {mean:+.3f} [{mean - half:+.3f}, {mean + half:+.3f}] "
                f"| {wilcoxon_p(final):.3g} | {'yes' if ok else 'NO'} |"
            )
    print()
    if SPARSE_TASK is None:
        print(
            "No sparse task: both candidates failed the pre-screen, so the grid runs without one (the plan)."
            if SPARSE_SCREENED
            else "The plan's sparse task has not entered the grid: its pre-screen has not been run."
        )

    def counts(reading: str) -> str:
        return f"every lower end clears -delta: {clears[reading]}; positive means: {positive[reading]} (2 needed)"

    scaled_passes = clears["EMIX-scaled"] and positive["EMIX-scaled"] >= 2
    if verdict_open:
        print(f"Verdict: open, cells are missing (so far {counts('EMIX-scaled')}).")
    else:
        print(
            f"Verdict ({counts('EMIX-scaled')}): `scaled` {'becomes' if scaled_passes else 'does not become'}"
            " the default."
        )
    # The same criteria for `frozen`, whose term is about 1e-5 of the reward: what a perturbation of
    # training that carries no information meets (described only; it decides nothing).
    print(f"For comparison, EMIX-frozen: {counts('EMIX-frozen')}.")
    return 0


if __name__ == "__main__":
    sys.exit(main())
