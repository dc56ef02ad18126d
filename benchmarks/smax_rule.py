"""The decision rules of the SMAX comparisons, applied: the first (benchmarks/results/smax/PLAN.md)
and the second (benchmarks/results/smax2/PLAN.md).

    python benchmarks/smax_rule.py                      # the first study's committed runs (learning.csv)
    python benchmarks/smax_rule.py --study smax2        # the second study's (--figures DIR: its figures)
    python benchmarks/smax_rule.py --out OTHER_FOLDER   # a grid's own output folder (runs/)

Prints the pre-screen (the second study's with its choice of maps and the grid's power), then per
map every cell's final greedy win rate and area under the win-rate curve, the paired differences
EMIX - QMIX, EMIX - TwinQMIX and TwinQMIX - QMIX (mean with its 95% t-interval, Wilcoxon p) with
the plan's verdict, rliable's IQM and probability of improvement, and the beta ablation where it
ran. Missing cells leave a verdict open.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from learning_report import collect_rows, diagnostics_table, mean_ci95, wilcoxon_p
from learning_runs import TRAIN_METRICS

CANDIDATES = ("smax-3s_vs_5z", "smax-10m_vs_11m", "smax-5m_vs_6m")
MAPS = ("smax-3m", *CANDIDATES)
METHODS = ("EMIX", "TwinQMIX", "QMIX")
PAIRS = (("EMIX", "QMIX"), ("EMIX", "TwinQMIX"), ("TwinQMIX", "QMIX"))
BETAS = ("EMIX-beta0.001", "EMIX-beta0.1")
SEEDS = (0, 1, 2, 3, 4)
PRESCREEN_SEED = 100
BUDGET = 1_000_000

# The second study. The paper's Table 1 (SMAC, 2M steps, 5 seeds): EMIX and QMIX success rates
# (mean, +-) on the maps SMAX has, as the first plan recorded them; None where it did not.
PAPER_TABLE1: dict[str, tuple[tuple[float, float], tuple[float, float]] | None] = {
    "smax-3s_vs_5z": ((52.91, 11.80), (43.44, 7.09)),
    "smax-10m_vs_11m": ((75.35, 2.30), (70.36, 2.87)),
    "smax-5m_vs_6m": ((37.07, 2.42), (34.42, 2.63)),
    "smax-3m": ((94.90, 0.39), (93.43, 0.20)),
    "smax-8m": None,
    "smax-2s3z": None,
    "smax-3s5z": None,
}
PRESCREEN2_SEEDS = (300, 301)
BUDGET2 = 2_000_000
QUALIFY = (20.0, 90.0)  # both seeds' final win rates in this range, in %
EVAL_EPISODES = 128
# The grid's seeds per chosen map, as smax2/PLAN.md fixes them before the grid's first run.
SEEDS2 = (0, 1, 2, 3, 4)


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
        # A run resumed by the second study's code ends at the first step past the budget (2,000,002).
        if not budget <= run[-1]["timesteps"] < budget + 1000 or math.isnan(run[-1]["eval_win_rate"]):
            continue
        steps = np.minimum([r["timesteps"] for r in run], budget).astype(float)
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
    rows: Sequence[dict],
    task: str,
    methods: Sequence[str],
    pairs: Sequence[tuple[str, str]],
    baseline: str,
    seeds: Sequence[int] = SEEDS,
    budget: int = BUDGET,
) -> dict[str, list[float]]:
    """
    Print one map's cells, paired differences with verdicts and rliable's estimates.

    :param rows: rows of :func:`collect_rows`
    :param task: the map's preset
    :param methods: the methods whose cells are printed
    :param pairs: the ``(first, second)`` differences to judge
    :param baseline: the method rliable's probability of improvement is taken over
    :param seeds: the seeds the plan asks for
    :param budget: the runs' budget
    :return: each method's final win rates (%) of the complete runs
    """
    scores = run_scores(rows, budget)
    print("| method | " + " | ".join(f"seed {s}" for s in seeds) + " | final: mean [95% CI] | AUC: mean [95% CI] |")
    print("|---|" + "---:|" * len(seeds) + "---|---|")
    finals = {}
    for method in methods:
        cells = [scores.get((task, method, s)) for s in seeds]
        done = [c for c in cells if c is not None]
        finals[method] = [c[0] for c in done]
        text = " | ".join("" if c is None else f"{c[0]:.1f} ({c[1]:.1f})" for c in cells)
        print(f"| {method} | {text} | {interval(finals[method], False)} | {interval([c[1] for c in done], False)} |")
    state = map_state(finals)
    complete = all(len(v) == len(seeds) for v in finals.values())
    print(f"\n(each cell: final win rate % (AUC %)); the map is {state}{'' if complete else ' so far'}\n")
    print("| difference | seeds | final: mean [95% CI] | Wilcoxon p | AUC: mean [95% CI] | verdict |")
    print("|---|---:|---|---:|---|---|")
    for first, second in pairs:
        paired = [s for s in seeds if (task, first, s) in scores and (task, second, s) in scores]
        if len(paired) < 2:
            print(f"| {first} - {second} | {len(paired)} | (not enough cells) | | | |")
            continue
        final = np.array([scores[task, first, s][0] - scores[task, second, s][0] for s in paired])
        auc = [scores[task, first, s][1] - scores[task, second, s][1] for s in paired]
        said = verdict(final, first, second, len(seeds))
        if state != "judged":
            said = f"{state}: described only ({said})"
        print(
            f"| {first} - {second} | {len(paired)} | {interval(final)} | {wilcoxon_p(final):.3g} | "
            f"{interval(auc)} | {said} |"
        )
    complete = {m: v for m, v in finals.items() if len(v) >= 2}
    if baseline in complete and len(complete) > 1:
        from sb3_emix.zoo.compare import compare, comparison_table

        print(f"\nrliable over the final win rates (IQM, probability of improvement over {baseline}):\n")
        print(comparison_table(compare(complete, baseline, task=task)))
    print()
    return finals


def paper_gap(task: str) -> float | None:
    """The paper's EMIX - QMIX gap on ``task`` (Table 1, points), or None where it was not recorded."""
    row = PAPER_TABLE1.get(task)
    return None if row is None else round(row[0][0] - row[1][0], 2)


def qualifies(finals: Sequence[float]) -> bool:
    """Whether a map qualifies: both pre-screen seeds' final win rates (%) within :data:`QUALIFY`."""
    low, high = QUALIFY
    return len(finals) == len(PRESCREEN2_SEEDS) and all(low <= f <= high for f in finals)


def choose_maps(finals: dict[str, list[float]]) -> tuple[list[str], str]:
    """
    The second plan's choice of the grid's maps from the pre-screen: the two qualifying maps
    with the largest paper gap (maps without one after, ties to the lower mean QMIX rate);
    decided only once every map that could outrank the choice has run.

    :param finals: each map's complete pre-screen runs' final win rates (%)
    :return: the chosen maps and why (no maps while the choice is open or none qualifies)
    """
    gaps = sorted({g for m in PAPER_TABLE1 if (g := paper_gap(m)) is not None}, reverse=True)
    groups = [[m for m in PAPER_TABLE1 if paper_gap(m) == g] for g in [*gaps, None]]
    chosen: list[str] = []
    for group in groups:
        waiting = [m for m in group if len(finals.get(m, [])) < len(PRESCREEN2_SEEDS)]
        if waiting:
            return [], f"open: {', '.join(waiting)} not complete"
        chosen += sorted((m for m in group if qualifies(finals[m])), key=lambda m: np.mean(finals[m]))
        if len(chosen) >= 2:
            return chosen[:2], "two maps qualify"
    if not chosen:
        return [], "no map qualifies: the grid does not run on this rule's maps (a new plan is written)"
    fallback = [m for m in PAPER_TABLE1 if m not in chosen and min(finals[m]) >= 10]
    if not fallback:
        return chosen, "one map qualifies, and no other map has both seeds at 10% or more"
    second = min(fallback, key=lambda m: abs(np.mean(finals[m]) - 55))
    return [*chosen, second], f"one map qualifies; {second} (both seeds >= 10%, mean closest to 55%) did not"


def spread(finals: Sequence[float]) -> float:
    """
    The plan's ``s``: the larger of the seeds' standard deviation and the binomial floor.

    :param finals: the pre-screen's final win rates (%) on one map
    :return: ``s`` in points
    """
    p = float(np.mean(finals)) / 100
    return max(float(np.std(finals, ddof=1)), 100 * math.sqrt(p * (1 - p) / EVAL_EPISODES))


def detectable_difference(s: float, n_seeds: int) -> float:
    """
    The smallest paired mean difference a two-sided 95% t-interval detects with 80% power,
    the paired difference's standard deviation taken as ``sqrt(2) s``.

    :param s: the spread of one method's final win rates (points)
    :param n_seeds: the paired seeds
    :return: the difference in points
    """
    from scipy.stats import t

    df = n_seeds - 1
    return float((t.ppf(0.975, df) + t.ppf(0.80, df)) * math.sqrt(2) * s / math.sqrt(n_seeds))


def prescreen2(rows: Sequence[dict]) -> list[str]:
    """
    Print the second study's pre-screen, its choice of maps and the grid's power.

    :param rows: rows of the pre-screen's runs
    :return: the chosen maps
    """
    scores = run_scores(rows, BUDGET2)
    wall = {(r["task"], r["seed"]): r["wall_time_s"] for r in rows if r["timesteps"] >= BUDGET2}
    seeds = PRESCREEN2_SEEDS
    print(f"Stage 1, pre-screen (QMIX, seeds {seeds[0]} and {seeds[1]}, 2M steps, {EVAL_EPISODES} greedy episodes):\n")
    head = " | ".join(f"seed {s}" for s in seeds)
    print(f"| map | paper's EMIX - QMIX | {head} | qualifies | wall time per run |")
    print("|---|---:|" + "---:|" * len(seeds) + "---|---:|")
    finals = {}
    for task in PAPER_TABLE1:
        finals[task] = [scores[task, "QMIX", s][0] for s in seeds if (task, "QMIX", s) in scores]
        cells = " | ".join(f"{scores[task, 'QMIX', s][0]:.1f}%" if (task, "QMIX", s) in scores else "" for s in seeds)
        gap = paper_gap(task)
        done = len(finals[task]) == len(seeds)
        said = ("yes" if qualifies(finals[task]) else "no") if done else "(not complete)"
        times = [wall[task, s] for s in seeds if (task, s) in wall]
        cost = f"{np.mean(times):,.0f} s" if times else ""
        print(f"| {task} | {'' if gap is None else f'{gap:+.2f}'} | {cells} | {said} | {cost} |")
    chosen, why = choose_maps(finals)
    print(f"\nChosen maps: {', '.join(chosen) or 'none'} ({why})\n")
    if chosen:
        print(power_table({task: finals[task] for task in chosen}) + "\n")
    return chosen


def power_table(finals: dict[str, list[float]]) -> str:
    """
    The plan's power per chosen map: ``s``, the smallest detectable paired difference at 5 and
    10 seeds, beside the paper's gap.

    :param finals: per chosen map, the pre-screen's final win rates (%)
    :return: a Markdown table
    """
    lines = [
        "| map | s | detectable at 5 seeds | at 10 seeds | paper's gap | the grid detects the paper's gap |",
        "|---|---:|---:|---:|---:|---|",
    ]
    for task, values in finals.items():
        s, gap = spread(values), paper_gap(task)
        at5, at10 = detectable_difference(s, 5), detectable_difference(s, 10)
        if gap is None:
            can, shown = "(no gap recorded)", ""
        else:
            can, shown = ("yes" if at5 <= gap else "at 10 seeds" if at10 <= gap else "no"), f"{gap:+.2f}"
        lines.append(f"| {task} | {s:.1f} | {at5:.1f} | {at10:.1f} | {shown} | {can} |")
    return "\n".join(lines)


def ablation_map(finals: dict[str, dict[str, list[float]]], n_seeds: int) -> str | None:
    """
    The second plan's map for the beta ablation: of the maps whose grid is complete, the one
    where the methods' mean final win rate is highest, none of them below 20%.

    :param finals: per chosen map, each method's final win rates (%)
    :param n_seeds: the seeds each cell needs
    :return: the map, or None while the grid is incomplete or where no map qualifies
    """
    if any(len(v) < n_seeds for cells in finals.values() for v in cells.values()):
        return None
    means = {task: [float(np.mean(v)) for v in cells.values()] for task, cells in finals.items()}
    learned = [task for task, m in means.items() if m and min(m) >= 20]
    return max(learned, key=lambda task: np.mean(means[task])) if learned else None


def seeds_shown(counts: np.ndarray) -> str:
    """
    The paired seeds' count over a curve's evaluations: ``5``, or ``3-5`` where it varies.

    :param counts: the count at each evaluation
    :return: the label
    """
    low, high = int(counts.min()), int(counts.max())
    return f"{low}" if low == high else f"{low}-{high}"


def plot_paired_differences(
    rows: Sequence[dict], task: str, pairs: Sequence[tuple[str, str]], seeds: Sequence[int], path: Path
) -> None:
    """
    Write the figure of the paired win-rate differences at every evaluation, each with its 95%
    t-interval (the plan judges the one at the last evaluation only).

    :param rows: rows of :func:`collect_rows`
    :param task: the map's preset
    :param pairs: the ``(first, second)`` differences
    :param seeds: the seeds that pair the runs
    :param path: the PNG to write
    """
    import matplotlib

    matplotlib.use("Agg")  # no display on servers and CI
    import matplotlib.pyplot as plt

    win = {(r["method"], r["seed"], r["timesteps"]): 100 * r["eval_win_rate"] for r in rows if r["task"] == task}
    steps = sorted({step for _, _, step in win})
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for first, second in pairs:
        points = []
        for step in steps:
            diffs = [
                win[first, s, step] - win[second, s, step]
                for s in seeds
                if {(first, s, step), (second, s, step)} <= win.keys()
            ]
            if len(diffs) >= 2:
                points.append((step, *mean_ci95(diffs), len(diffs)))
        if points:
            x, mean, half, n = (np.array(v) for v in zip(*points, strict=True))
            (line,) = ax.plot(x, mean, marker="o", markersize=3, label=f"{first} - {second} (n={seeds_shown(n)})")
            ax.fill_between(x, mean - half, mean + half, color=line.get_color(), alpha=0.2)
    ax.axhline(0.0, color="grey", lw=0.8)
    ax.set_xlabel("joint env steps")
    ax.set_ylabel("paired difference of the greedy win rate (points)")
    ax.set_title(f"{task}: paired differences, mean over seeds, 95% t-interval", fontsize=10)
    ax.grid(alpha=0.3)
    if ax.lines[1:]:
        ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def beta_ablation(rows: Sequence[dict], task: str, seeds: Sequence[int], budget: int) -> None:
    """
    Print the beta ablation on ``task``: each beta of EMIX against TwinQMIX (beta 0).

    :param rows: rows of :func:`collect_rows`
    :param task: the map's preset
    :param seeds: the seeds the plan asks for
    :param budget: the runs' budget
    """
    print(f"### beta ablation on {task}\n")
    pairs = [(beta, "TwinQMIX") for beta in (*BETAS, "EMIX")]
    compare_map(rows, task, ("TwinQMIX", *BETAS, "EMIX"), pairs, "TwinQMIX", seeds, budget)


def second_study(out: Path, figures: Path | None = None) -> None:
    """
    Print the second study: the pre-screen, the grid on the chosen maps, the beta ablation.

    :param out: the study's folder (``learning.csv`` or ``runs/``, the pre-screen in ``prescreen/``)
    :param figures: where to write each chosen map's ``paired_<task>.png`` (None: no figures)
    """
    chosen = prescreen2(collect_rows(out / "prescreen", list(PAPER_TABLE1), ["QMIX"], list(PRESCREEN2_SEEDS)))
    rows = collect_rows(out, chosen, [*METHODS, *BETAS], list(SEEDS2))
    finals = {}
    for task in chosen:
        print(f"## {task}\n")
        finals[task] = compare_map(rows, task, METHODS, PAIRS, "QMIX", SEEDS2, BUDGET2)
        if figures is not None:
            plot_paired_differences(rows, task, PAIRS, SEEDS2, figures / f"paired_{task}.png")
        if table := diagnostics_table(rows, [task], METHODS, TRAIN_METRICS):
            print(f"Maxmin heads and energy, each run's mean over its evaluations, then over seeds:\n\n{table}\n")
    beta_map = ablation_map(finals, len(SEEDS2))
    print(f"Beta ablation map: {beta_map or 'open'}\n")
    if beta_map:
        beta_ablation(rows, beta_map, SEEDS2, BUDGET2)


def first_study(out: Path) -> None:
    """
    Print the first study: the pre-screen, the comparison per map and the beta ablation.

    :param out: the study's folder
    """
    prescreen(out)
    rows = collect_rows(out, list(MAPS), [*METHODS, *BETAS], list(SEEDS))
    for task in MAPS:
        if any(r["task"] == task for r in rows):
            print(f"## {task}\n")
            compare_map(rows, task, METHODS, PAIRS, "QMIX")
            if any(r["task"] == task and r["method"] in BETAS for r in rows):
                beta_ablation(rows, task, SEEDS, BUDGET)


def main(argv: Sequence[str] | None = None) -> int:
    """
    Print a study's tables.

    :param argv: the command line's arguments (default: ``sys.argv[1:]``)
    :return: the exit status
    """
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--study", choices=["smax", "smax2"], default="smax", help="which comparison")
    parser.add_argument("--out", help="the study's output folder (default: benchmarks/results/STUDY)")
    parser.add_argument("--figures", help="smax2: write each chosen map's paired differences per evaluation here")
    args = parser.parse_args(argv)
    out = Path(args.out or f"benchmarks/results/{args.study}")
    if args.study == "smax":
        first_study(out)
    else:
        second_study(out, Path(args.figures) if args.figures else None)
    return 0


if __name__ == "__main__":
    sys.exit(main())
