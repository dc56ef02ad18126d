"""The decision rule of the ablation grid (benchmarks/results/ablations/PLAN.md), applied.

    python benchmarks/ablation_rule.py                       # the committed grid's runs
    python benchmarks/ablation_rule.py --out OTHER_FOLDER    # another copy of the grid

Prints every cell's final greedy return, then for each EMIX beta (and QMIX, described only) the
paired difference from TwinQMIX: mean with its 95% t-interval, the same for the mean of the last
three evaluations, and the Wilcoxon p. The term is helpful at a beta only where the lower end of
the interval is above 0; the default reading changes only if EMIX-beta0.01 is worse than TwinQMIX
beyond delta (mean below -delta and the upper end below 0). Missing cells leave the verdict open.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from learning_report import collect_rows, final_rows, mean_ci95, paired_differences, wilcoxon_p

TASK = "simple_spread"
BASELINE = "TwinQMIX"
BETAS = ("EMIX-beta0.001", "EMIX-beta0.01", "EMIX-beta0.1")
DEFAULT = "EMIX-beta0.01"
REFERENCE = "QMIX"
SEEDS = tuple(range(10))


def delta(rows: list[dict]) -> float:
    """
    5% of TwinQMIX's mean gain over the untrained policy (NaN when it is not positive).

    :param rows: the grid's rows
    :return: delta
    """
    start = [r["eval_return_mean"] for r in rows if r["timesteps"] == 0]
    final = [r["eval_return_mean"] for r in final_rows(rows) if r["method"] == BASELINE]
    if not start or not final:
        return math.nan
    gain = float(np.mean(final) - np.mean(start))
    return 0.05 * gain if gain > 0 else math.nan


def interval(values: np.ndarray) -> str:
    """``mean [low, high]`` of the 95% t-interval."""
    mean, half = mean_ci95(list(values))
    return f"{mean:+.2f} [{mean - half:+.2f}, {mean + half:+.2f}]"


def main(argv: Sequence[str] | None = None) -> int:
    """
    Print the cells, the paired table and the verdict.

    :param argv: the command line's arguments (default: ``sys.argv[1:]``)
    :return: the exit status
    """
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="benchmarks/results/ablations", help="the grid's output folder")
    args = parser.parse_args(argv)
    methods = [BASELINE, *BETAS, REFERENCE]
    rows = collect_rows(Path(args.out), [TASK], methods, list(SEEDS))
    finals = {(r["method"], r["seed"]): r["eval_return_mean"] for r in final_rows(rows)}
    print("Final greedy return (20 episodes, 100k steps), every cell run:\n")
    print("| method | " + " | ".join(f"seed {s}" for s in SEEDS) + " | mean [95% CI] |")
    print("|---|" + "---:|" * (len(SEEDS) + 1))
    for method in methods:
        values = [finals.get((method, s)) for s in SEEDS]
        done = np.array([v for v in values if v is not None])
        cells = " | ".join("" if v is None else f"{v:.1f}" for v in values)
        summary = interval(done) if len(done) > 1 else ""
        print(f"| {method} | {cells} | {summary} |")
    d = delta(rows)
    print(f"\ndelta = 5% of TwinQMIX's gain over the untrained policy = {d:.2f}\n")
    print("| method - TwinQMIX | seeds | final: mean [95% CI] | last three: mean [95% CI] | Wilcoxon p | verdict |")
    print("|---|---:|---|---|---:|---|")
    complete, helpful, default_worse = True, [], False
    for method in (*BETAS, REFERENCE):
        seeds, final, last3 = paired_differences(rows, TASK, method, BASELINE)
        complete &= len(seeds) == len(SEEDS) or method == REFERENCE
        if len(seeds) < 2:
            print(f"| {method} | {len(seeds)} | (not enough cells) | | | |")
            continue
        mean, half = mean_ci95(list(final))
        if method == REFERENCE:
            verdict = "described only"
        else:
            verdict = "helpful" if mean - half > 0 else "not helpful"
            if mean - half > 0:
                helpful.append(method)
            if method == DEFAULT and mean < -d and mean + half < 0:
                default_worse = True
                verdict += "; worse beyond delta"
        p = wilcoxon_p(final)
        print(f"| {method} | {len(seeds)} | {interval(final)} | {interval(last3)} | {p:.3g} | {verdict} |")
    print()
    if not complete or math.isnan(d):
        print("Verdict: open (cells missing, or no positive TwinQMIX gain to size delta).")
        return 0
    print(f"Helpful at: {', '.join(helpful) if helpful else 'no beta'}.")
    print(
        "The default reading becomes `frozen`."
        if default_worse
        else "The default reading stays `scaled` (EMIX-beta0.01 is not worse than TwinQMIX beyond delta)."
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
