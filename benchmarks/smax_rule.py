"""The decision rule of the SMAX comparison (benchmarks/results/smax/PLAN.md), applied.

    python benchmarks/smax_rule.py                      # the committed runs (learning.csv)
    python benchmarks/smax_rule.py --out OTHER_FOLDER   # the grid's own output folder (runs/)

Prints the pre-screen, then per map every cell's final greedy win rate and area under the
win-rate curve, the paired differences EMIX - QMIX, EMIX - TwinQMIX and TwinQMIX - QMIX (mean with
its 95% t-interval, Wilcoxon p) with the plan's verdict, rliable's IQM and probability of
improvement, and the beta ablation where it ran. Missing cells leave a verdict open.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from learning_report import collect_rows, mean_ci95, wilcoxon_p

CANDIDATES = ("smax-3s_vs_5z", "smax-10m_vs_11m", "smax-5m_vs_6m")
MAPS = ("smax-3m", *CANDIDATES)
METHODS = ("EMIX", "TwinQMIX", "QMIX")
PAIRS = (("EMIX", "QMIX"), ("EMIX", "TwinQMIX"), ("TwinQMIX", "QMIX"))
BETAS = ("EMIX-beta0.001", "EMIX-beta0.1")
SEEDS = (0, 1, 2, 3, 4)
PRESCREEN_SEED = 100
BUDGET = 1_000_000


def run_scores(rows: Sequence[dict], budget: int = BUDGET) -> dict[tuple[str, str, int], tuple[float, float]]:
    """
    The final win rate and the area under the win-rate curve (trapezoid rule over the
    evaluations from step 0 to ``budget``, divided by ``budget``) of every complete run, in %.

    :param rows: rows of :func:`collect_rows`
    :param budget: the runs' budget
    :return: ``{(task, method, seed): (final, auc)}``
    """
    runs: dict[tuple[str, str, int], list[dict]] = {}
    for row in rows:
        runs.setdefault((row["task"], row["method"], row["seed"]), []).append(row)
    scores = {}
    for key, run in runs.items():
        run.sort(key=lambda r: r["timesteps"])
        if run[-1]["timesteps"] != budget or math.isnan(run[-1]["eval_win_rate"]):
            continue
        steps = np.array([r["timesteps"] for r in run], dtype=float)
        wins = 100 * np.array([r["eval_win_rate"] for r in run])
        auc = float(np.sum((wins[1:] + wins[:-1]) / 2 * np.diff(steps)) / budget)
        scores[key] = (float(wins[-1]), auc)
    return scores


def interval(values: Sequence[float], signed: bool = True) -> str:
    """``mean [low, high]`` of the 95% t-interval, in points (with signs for differences)."""
    if len(values) == 0:
        return ""
    mean, half = mean_ci95(list(values))
    form = "+.1f" if signed else ".1f"
    if math.isnan(half):
        return f"{mean:{form}}"
    return f"{mean:{form}} [{mean - half:{form}}, {mean + half:{form}}]"


def verdict(differences: Sequence[float], first: str, second: str, n_seeds: int) -> str:
    """
    The plan's wording for ``first - second`` on the final win rate.

    :param differences: the paired differences
    :param first: the method ahead in the difference
    :param second: the other method
    :param n_seeds: the seeds the plan asks for
    :return: the verdict
    """
    if len(differences) < n_seeds:
        return "open (cells missing)"
    mean, half = mean_ci95(list(differences))
    if mean - half > 0:
        return f"{first} better than {second}"
    if mean + half < 0:
        return f"{first} worse than {second}"
    return "no difference detected"


def map_state(finals: dict[str, list[float]]) -> str:
    """``saturated``, ``unlearned`` or ``judged``, from each method's mean final win rate."""
    means = [float(np.mean(v)) for v in finals.values() if v]
    if means and min(means) >= 95:
        return "saturated"
    if means and max(means) < 5:
        return "unlearned"
    return "judged"


def prescreen(out: Path) -> None:
    """Print stage 1: QMIX's final and best win rates on each candidate run."""
    # The grid's folder keeps the pre-screen in prescreen/; the committed learning.csv holds both.
    folder = out / "prescreen" if (out / "prescreen").is_dir() else out
    rows = collect_rows(folder, list(CANDIDATES), ["QMIX"], [PRESCREEN_SEED])
    print(f"Stage 1, pre-screen (QMIX, seed {PRESCREEN_SEED}, 1M steps, 128 greedy episodes):\n")
    print("| map | final win rate | best evaluation | learns something |")
    print("|---|---:|---:|---|")
    picked = None
    for task in CANDIDATES:
        run = sorted((r for r in rows if r["task"] == task), key=lambda r: r["timesteps"])
        if not run or run[-1]["timesteps"] != BUDGET:
            print(f"| {task} | (not run) | | |")
            continue
        final, best = 100 * run[-1]["eval_win_rate"], 100 * max(r["eval_win_rate"] for r in run)
        learns = final >= 5 or best >= 10
        picked = picked or (task if learns else None)
        print(f"| {task} | {final:.1f}% | {best:.1f}% | {'yes' if learns else 'no'} |")
    print(f"\nHarder map: {picked or 'open'}\n")


def compare_map(
    rows: Sequence[dict], task: str, methods: Sequence[str], pairs: Sequence[tuple[str, str]], baseline: str
) -> None:
    """
    Print one map's cells, paired differences with verdicts and rliable's estimates.

    :param rows: rows of :func:`collect_rows`
    :param task: the map's preset
    :param methods: the methods whose cells are printed
    :param pairs: the ``(first, second)`` differences to judge
    :param baseline: the method rliable's probability of improvement is taken over
    """
    scores = run_scores(rows)
    print("| method | " + " | ".join(f"seed {s}" for s in SEEDS) + " | final: mean [95% CI] | AUC: mean [95% CI] |")
    print("|---|" + "---:|" * len(SEEDS) + "---|---|")
    finals = {}
    for method in methods:
        cells = [scores.get((task, method, s)) for s in SEEDS]
        done = [c for c in cells if c is not None]
        finals[method] = [c[0] for c in done]
        text = " | ".join("" if c is None else f"{c[0]:.1f} ({c[1]:.1f})" for c in cells)
        print(f"| {method} | {text} | {interval(finals[method], False)} | {interval([c[1] for c in done], False)} |")
    state = map_state(finals)
    complete = all(len(v) == len(SEEDS) for v in finals.values())
    print(f"\n(each cell: final win rate % (AUC %)); the map is {state}{'' if complete else ' so far'}\n")
    print("| difference | seeds | final: mean [95% CI] | Wilcoxon p | AUC: mean [95% CI] | verdict |")
    print("|---|---:|---|---:|---|---|")
    for first, second in pairs:
        seeds = [s for s in SEEDS if (task, first, s) in scores and (task, second, s) in scores]
        if len(seeds) < 2:
            print(f"| {first} - {second} | {len(seeds)} | (not enough cells) | | | |")
            continue
        final = np.array([scores[task, first, s][0] - scores[task, second, s][0] for s in seeds])
        auc = [scores[task, first, s][1] - scores[task, second, s][1] for s in seeds]
        said = verdict(final, first, second, len(SEEDS))
        if state != "judged":
            said = f"{state}: described only ({said})"
        print(
            f"| {first} - {second} | {len(seeds)} | {interval(final)} | {wilcoxon_p(final):.3g} | "
            f"{interval(auc)} | {said} |"
        )
    complete = {m: v for m, v in finals.items() if len(v) >= 2}
    if baseline in complete and len(complete) > 1:
        from sb3_emix.zoo.compare import compare, comparison_table

        print(f"\nrliable over the final win rates (IQM, probability of improvement over {baseline}):\n")
        print(comparison_table(compare(complete, baseline, task=task)))
    print()


def main(argv: Sequence[str] | None = None) -> int:
    """
    Print the pre-screen, the comparison per map and the beta ablation.

    :param argv: the command line's arguments (default: ``sys.argv[1:]``)
    :return: the exit status
    """
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="benchmarks/results/smax", help="the comparison's output folder")
    args = parser.parse_args(argv)
    out = Path(args.out)
    prescreen(out)
    rows = collect_rows(out, list(MAPS), [*METHODS, *BETAS], list(SEEDS))
    for task in MAPS:
        if any(r["task"] == task for r in rows):
            print(f"## {task}\n")
            compare_map(rows, task, METHODS, PAIRS, "QMIX")
            if any(r["task"] == task and r["method"] in BETAS for r in rows):
                print(f"### beta ablation on {task}\n")
                pairs = [(beta, "TwinQMIX") for beta in (*BETAS, "EMIX")]
                compare_map(rows, task, ("TwinQMIX", *BETAS, "EMIX"), pairs, "TwinQMIX")
    return 0


if __name__ == "__main__":
    sys.exit(main())
