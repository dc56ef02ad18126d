"""Comparing methods over seeds the way the field asks (Agarwal et al. 2021, rliable).

The interquartile mean (IQM) with stratified-bootstrap 95% intervals, the probability that each
method improves on a named baseline, and performance profiles, all computed by rliable. Used by
``sb3-emix compare`` on the user's run folders and by ``benchmarks/learning.py`` on its grid.
rliable comes with the ``compare`` extra (``pip install -e ".[compare]"``).
"""

from __future__ import annotations

import shlex
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, TypedDict

import numpy as np

from sb3_emix.zoo.presets import METHODS
from sb3_emix.zoo.run import RunSummary

# Bootstrap resamples: rliable's examples use 50,000; 2,000 keeps a CLI call to seconds, and the
# interval ends move by well under 1% of their width past that.
DEFAULT_REPS = 2000


class Comparison(TypedDict):
    """
    rliable's estimates for one task: per method, a point estimate and its 95% interval.

    :param task: the task's name
    :param baseline: the method the probabilities of improvement are taken against
    :param runs: runs per method
    :param iqm: ``{method: (estimate, low, high)}``, the interquartile mean of the scores
    :param improvement: ``{method: (estimate, low, high)}``, P(method > baseline) for each other method
    """

    task: str
    baseline: str
    runs: dict[str, int]
    iqm: dict[str, tuple[float, float, float]]
    improvement: dict[str, tuple[float, float, float]]


def _rliable() -> tuple[Any, Any, Any]:
    try:
        from rliable import library, metrics, plot_utils
    except ImportError as error:
        raise ImportError(
            f'comparing runs needs rliable ({error}); install it with: pip install -e ".[compare]"'
        ) from error
    return library, metrics, plot_utils


def compare(
    scores: Mapping[str, Sequence[float]], baseline: str, task: str = "", reps: int = DEFAULT_REPS, seed: int = 0
) -> Comparison:
    """
    IQM with stratified-bootstrap 95% intervals and the probability of improvement over ``baseline``.

    :param scores: each method's final scores, one per run (seed)
    :param baseline: a key of ``scores``
    :param task: the task's name, for the record
    :param reps: bootstrap resamples
    :param seed: seed of the bootstrap
    :return: the estimates
    """
    if baseline not in scores:
        raise ValueError(f"baseline {baseline!r} is not among the methods compared: {sorted(scores)}")
    short = {m: len(s) for m, s in scores.items() if len(s) < 2}
    if short:
        raise ValueError(f"each method needs at least 2 runs to compare, got {short}")
    library, metrics, _ = _rliable()
    matrices = {m: np.asarray(s, dtype=float).reshape(-1, 1) for m, s in scores.items()}  # [runs, 1 task]
    np.random.seed(seed)  # rliable's bootstrap draws from numpy's global generator

    def iqm(x: np.ndarray) -> np.ndarray:
        return np.array([metrics.aggregate_iqm(x)])

    point, interval = library.get_interval_estimates(matrices, iqm, reps=reps)
    others = [m for m in matrices if m != baseline]
    pairs = {m: (matrices[m], matrices[baseline]) for m in others}
    p_point, p_interval = (
        library.get_interval_estimates(pairs, metrics.probability_of_improvement, reps=reps) if pairs else ({}, {})
    )

    def triple(points: dict, intervals: dict, m: str) -> tuple[float, float, float]:
        return float(np.ravel(points[m])[0]), float(intervals[m][0].item()), float(intervals[m][1].item())

    return Comparison(
        task=task,
        baseline=baseline,
        runs={m: len(s) for m, s in scores.items()},
        iqm={m: triple(point, interval, m) for m in matrices},
        improvement={m: triple(p_point, p_interval, m) for m in others},
    )


def plot_comparison(scores: Mapping[str, Sequence[float]], result: Comparison, path: str | Path) -> Path:
    """
    One labelled PNG: IQM with 95% intervals, probability of improvement over the baseline, and
    the performance profile (fraction of runs scoring above each threshold) of every method.

    :param scores: each method's final scores, one per run
    :param result: :func:`compare` of the same scores
    :param path: the PNG to write
    :return: the path written
    """
    import matplotlib.pyplot as plt

    library, _, _ = _rliable()
    methods = list(scores)
    fig, axes = plt.subplots(1, 3, figsize=(15, 0.5 * len(methods) + 3.2))
    ax = axes[0]
    for i, m in enumerate(methods):
        estimate, low, high = result["iqm"][m]
        ax.plot([low, high], [i, i], color=f"C{i}", lw=6, alpha=0.6, solid_capstyle="butt")
        ax.plot([estimate], [i], "k|", ms=14)
    ax.set_yticks(range(len(methods)), methods)
    ax.set_xlabel("IQM of final greedy return (95% stratified bootstrap)")
    ax = axes[1]
    others = [m for m in methods if m in result["improvement"]]
    for i, m in enumerate(others):
        estimate, low, high = result["improvement"][m]
        ax.plot([low, high], [i, i], color=f"C{methods.index(m)}", lw=6, alpha=0.6, solid_capstyle="butt")
        ax.plot([estimate], [i], "k|", ms=14)
    ax.axvline(0.5, color="grey", ls="--", lw=1)
    ax.set_xlim(0, 1)
    ax.set_yticks(range(len(others)), [f"P({m} > {result['baseline']})" for m in others])
    ax.set_xlabel("probability of improvement (95% bootstrap)")
    ax = axes[2]
    matrices = {m: np.asarray(s, dtype=float).reshape(-1, 1) for m, s in scores.items()}
    values = np.concatenate([v.ravel() for v in matrices.values()])
    taus = np.linspace(values.min(), values.max(), 101)
    profiles, _ = library.create_performance_profile(matrices, taus)
    for i, m in enumerate(methods):
        ax.plot(taus, profiles[m], color=f"C{i}", label=m)
    ax.set_xlabel("greedy return threshold tau")
    ax.set_ylabel("fraction of runs with return > tau")
    ax.legend(loc="best", fontsize=8)
    runs = ", ".join(f"{m}: {n}" for m, n in result["runs"].items())
    fig.suptitle(f"{result['task'] or 'comparison'}: runs per method {runs} (rliable; Agarwal et al. 2021)")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def comparison_table(result: Comparison) -> str:
    """
    A Markdown table of :func:`compare`'s estimates.

    :param result: the estimates
    :return: the table
    """
    lines = [
        f"| method | runs | IQM [95% CI] | P(method > {result['baseline']}) [95% CI] |",
        "|---|---:|---|---|",
    ]
    for m, (estimate, low, high) in result["iqm"].items():
        poi = result["improvement"].get(m)
        poi_text = "(baseline)" if poi is None else f"{poi[0]:.2f} [{poi[1]:.2f}, {poi[2]:.2f}]"
        lines.append(f"| {m} | {result['runs'][m]} | {estimate:.4g} [{low:.4g}, {high:.4g}] | {poi_text} |")
    return "\n".join(lines)


def read_run_folders(folders: Sequence[str | Path]) -> list[RunSummary]:
    """
    The summaries of ``sb3-emix train`` run folders of one task and one budget.

    :param folders: run folders, each with the ``summary.json`` of :class:`~sb3_emix.zoo.run.RunSummary`
        (``sb3-emix train``'s, or a tune trial's)
    :return: one summary per folder, in order
    :raises ValueError: a folder is not a run, or the runs differ in task or budget
    """
    summaries = [RunSummary.read(folder) for folder in folders]
    tasks = sorted({s.task for s in summaries})
    if len(tasks) > 1:
        raise ValueError(f"the run folders are of different tasks {tasks}: compare one task at a time")
    budgets = sorted({s.timesteps for s in summaries})
    if len(budgets) > 1:
        raise ValueError(f"the run folders have different budgets {budgets} (timesteps): compare runs of one budget")
    return summaries


def another_seed_command(summary: RunSummary) -> str | None:
    """
    The ``sb3-emix train`` command that trains a run again with the next seed, into a folder of
    its own: the run's own command line with ``--seed`` replaced and ``--output`` left out, else
    (a tune trial's) one from its preset, method and budget.

    :param summary: the run
    :return: the command, or ``None`` for settings no command line names (a tune trial's)
    """
    seed = ["--seed", str(summary.seed + 1)]
    if summary.command:
        words, kept = shlex.split(summary.command), []
        skip_value = False
        for word in words:
            if skip_value:
                skip_value = False
            elif word in ("--seed", "--output"):
                skip_value = True
            elif not word.startswith(("--seed=", "--output=")) and word not in ("--overwrite", "--resume"):
                kept.append(word)
        return shlex.join([*kept, *seed])
    if summary.method not in METHODS:
        return None
    where = ["--preset", summary.preset] if summary.preset else ["--env", summary.env]
    budget = ["--timesteps", str(summary.timesteps)]
    return shlex.join(["sb3-emix", "train", *where, "--method", summary.method, *budget, *seed])


def check_two_runs_per_method(summaries: Sequence[RunSummary]) -> None:
    """
    Refuse a comparison where a method has a single run, saying how to train another seed.

    :param summaries: the runs compared
    :raises ValueError: a method has one run
    """
    by_method: dict[str, list[RunSummary]] = {}
    for summary in summaries:
        by_method.setdefault(summary.method, []).append(summary)
    single = [runs[0] for runs in by_method.values() if len(runs) < 2]
    if not single:
        return
    hints = []
    for run in single:
        command = another_seed_command(run)
        how = f"`{command}`" if command else f"its settings with --seed {run.seed + 1}"
        hints.append(f"{run.method} (one run, seed {run.seed}): {how}")
    raise ValueError(
        "each method needs at least 2 runs (seeds) to compare; train another seed and pass its run folder too: "
        + "; ".join(hints)
    )


def scores_from_run_folders(folders: Sequence[str | Path]) -> tuple[dict[str, list[float]], str, str]:
    """
    The final greedy scores of ``sb3-emix train`` run folders, grouped by method: the win rate
    (in %) where every run has one (SMAX), the team return otherwise.

    :param folders: run folders, each with the ``summary.json`` of :class:`~sb3_emix.zoo.run.RunSummary`
        (``sb3-emix train``'s, or a tune trial's)
    :return: ``{method: [score, ...]}``, the task's name and the metric (``"win rate (%)"`` or
        ``"team return"``)
    :raises ValueError: a folder is not a run, or the runs differ in task or budget
    """
    summaries = read_run_folders(folders)
    wins = all(s.trained_win_rate is not None for s in summaries)
    scores: dict[str, list[float]] = {}
    for summary in summaries:
        value = 100 * summary.trained_win_rate if wins else summary.trained_return_mean
        scores.setdefault(summary.method, []).append(float(value))
    return scores, summaries[0].task if summaries else "", "win rate (%)" if wins else "team return"
