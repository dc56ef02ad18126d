"""The learning benchmark's reports from its per-run CSVs: the combined CSV, plots and ``results.md``;
run as a script, its rows as marl-eval's JSON::

    python benchmarks/learning_report.py benchmarks/results/smax --marl-eval smax_marl_eval.json
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from learning_runs import BENCH_METHODS, CSV_FIELDS, DIAGNOSTICS, format_cell, read_run_csv, run_csv_path

from sb3_emix.zoo.marl_eval import MarlEvalRun, MarlEvalStep, environment_name, write_marl_eval
from sb3_emix.zoo.presets import PRESETS

# What marl_eval_runs' values are, said where the file is written and in benchmarks/README.md.
MARL_EVAL_VALUES = (
    "learning.csv keeps each evaluation's mean return only, so every 'return' list, absolute_metrics' "
    "too (the run's last evaluation), holds one value, that mean"
)

# Two-sided 95% quantiles t_{0.975, df} of Student's t distribution (the benchmark runs without
# scipy; the paired section's Wilcoxon test takes it from the compare extra); between the listed
# degrees of freedom the quantile is interpolated linearly in 1 / df.
T_975 = {
    1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262, 10: 2.228,
    11: 2.201, 12: 2.179, 13: 2.160, 14: 2.145, 15: 2.131, 16: 2.120, 17: 2.110, 18: 2.101, 19: 2.093,
    20: 2.086, 21: 2.080, 22: 2.074, 23: 2.069, 24: 2.064, 25: 2.060, 26: 2.056, 27: 2.052, 28: 2.048,
    29: 2.045, 30: 2.042, 40: 2.021, 60: 2.000, 120: 1.980,
}  # fmt: skip
Z_975 = 1.960


def t_quantile_975(df: int) -> float:
    """
    The 0.975 quantile of Student's t distribution, for two-sided 95% intervals.

    :param df: degrees of freedom (at least 1)
    :return: the quantile, accurate to about 1e-3
    """
    if df < 1:
        raise ValueError(f"df must be at least 1, got {df}")
    if df in T_975:
        return T_975[df]
    known = sorted(T_975)
    upper = next((d for d in known if d > df), None)
    if upper is None:
        lower, hi_inv, hi_q = known[-1], 0.0, Z_975  # df = infinity is the normal quantile
    else:
        lower, hi_inv, hi_q = max(d for d in known if d < df), 1.0 / upper, T_975[upper]
    lo_inv, lo_q = 1.0 / lower, T_975[lower]
    weight = (1.0 / df - hi_inv) / (lo_inv - hi_inv)
    return hi_q + weight * (lo_q - hi_q)


def mean_ci95(values: Sequence[float]) -> tuple[float, float]:
    """
    Mean and 95% confidence-interval half-width (t distribution, sample std) of ``values``.

    :param values: one value per seed
    :return: ``(mean, half_width)``; the half-width is NaN for fewer than two values
    """
    x = np.asarray(values, dtype=float)
    if len(x) == 0:
        return math.nan, math.nan
    if len(x) < 2:
        return float(x.mean()), math.nan
    return float(x.mean()), t_quantile_975(len(x) - 1) * float(x.std(ddof=1)) / math.sqrt(len(x))


def collect_rows(out_dir: Path, tasks: Sequence[str], methods: Sequence[str], seeds: Sequence[int]) -> list[dict]:
    """
    Rows of every complete run of ``tasks`` x ``methods`` x ``seeds`` found in ``out_dir``.

    :param out_dir: the benchmark's output folder
    :param tasks: preset names
    :param methods: method names
    :param seeds: seeds
    :return: the rows, run after run
    """
    if not (out_dir / "runs").is_dir() and (out_dir / "learning.csv").is_file():
        return read_combined_csv(out_dir / "learning.csv", tasks, methods, seeds)
    rows = []
    for task in tasks:
        for method in methods:
            for seed in seeds:
                path = run_csv_path(out_dir, task, method, seed)
                if path.exists():
                    rows.extend(read_run_csv(path))
    return rows


def read_combined_csv(path: Path, tasks: Sequence[str], methods: Sequence[str], seeds: Sequence[int]) -> list[dict]:
    """
    The rows of ``tasks`` x ``methods`` x ``seeds`` in a combined ``learning.csv``: a committed
    study keeps that file alone, without its per-run CSVs.

    :param path: the combined CSV (:func:`write_combined_csv`)
    :param tasks: preset names
    :param methods: method names
    :param seeds: seeds
    :return: the rows, run after run, in the order :func:`collect_rows` gives them
    """
    rows = [r for r in read_run_csv(path) if r["task"] in tasks and r["method"] in methods and r["seed"] in seeds]
    # sorted() is stable: each run's rows keep their order in the file
    return sorted(rows, key=lambda r: (tasks.index(r["task"]), methods.index(r["method"]), seeds.index(r["seed"])))


def write_combined_csv(rows: Sequence[dict[str, Any]], path: Path) -> None:
    """
    Write all runs' rows to one CSV.

    :param rows: rows of :func:`collect_rows`
    :param path: the CSV to write
    """
    with path.open("w", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=CSV_FIELDS)
        writer.writeheader()
        for row in rows:
            writer.writerow({k: format_cell(row.get(k, math.nan)) for k in CSV_FIELDS})


def curve(rows: Sequence[dict[str, Any]], key: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """
    Mean over seeds of column ``key`` at each timestep, with its 95% CI half-width.

    :param rows: rows of one task and method
    :param key: the column
    :return: timesteps, means and half-widths (NaN where fewer than two seeds have a value)
    """
    by_step: dict[int, list[float]] = {}
    for row in rows:
        if not math.isnan(row[key]):
            by_step.setdefault(row["timesteps"], []).append(row[key])
    steps = np.array(sorted(by_step), dtype=float)
    stats = [mean_ci95(by_step[int(s)]) for s in steps]
    return steps, np.array([m for m, _ in stats]), np.array([h for _, h in stats])


def _plot_curves(ax: Any, rows: Sequence[dict[str, Any]], key: str, methods: Sequence[str]) -> None:
    for method in methods:
        method_rows = [r for r in rows if r["method"] == method]
        steps, mean, half = curve(method_rows, key)
        if not len(steps):
            continue
        n_seeds = len({r["seed"] for r in method_rows})
        (line,) = ax.plot(steps, mean, marker="o", markersize=3, label=f"{method} (n={n_seeds})")
        band = ~np.isnan(half)
        if band.any():
            ax.fill_between(steps[band], (mean - half)[band], (mean + half)[band], color=line.get_color(), alpha=0.2)
    ax.set_xlabel("joint env steps")
    ax.grid(alpha=0.3)


def plot_results(rows: Sequence[dict[str, Any]], out_dir: Path, tasks: Sequence[str], methods: Sequence[str]) -> None:
    """
    Write ``learning_<task>.png`` for every task with results (the greedy return, and the greedy
    win rate where the runs have one), and ``energy_ratio.png``.

    :param rows: rows of :func:`collect_rows`
    :param out_dir: where the PNGs go
    :param tasks: preset names, in plotting order
    :param methods: method names, in legend order
    """
    import matplotlib

    matplotlib.use("Agg")  # no display on servers and CI
    import matplotlib.pyplot as plt

    tasks = [t for t in tasks if any(r["task"] == t for r in rows)]
    for task in tasks:
        task_rows = [r for r in rows if r["task"] == task]
        # SMAX's runs also have a greedy win rate (the paper's metric): a second panel.
        keys = {"eval_return_mean": "greedy team return"}
        if any(not math.isnan(r.get("eval_win_rate", math.nan)) for r in task_rows):
            keys["eval_win_rate"] = "greedy win rate"
        fig, axes = plt.subplots(1, len(keys), figsize=(7 * len(keys), 4.5), squeeze=False)
        for ax, (key, label) in zip(axes[0], keys.items()):
            _plot_curves(ax, task_rows, key, methods)
            ax.set_ylabel(label)
            ax.set_title(f"{task}: {label}, mean over seeds, 95% t-interval", fontsize=10)
            ax.legend(loc="best")
        fig.tight_layout()
        fig.savefig(out_dir / f"learning_{task}.png", dpi=100)
        plt.close(fig)

    # Only methods with beta > 0 have an energy term.
    energy_methods = [m for m in methods if BENCH_METHODS[m].get("beta", 0.0) > 0]
    if not tasks or not energy_methods:
        return
    labels = {
        "energy_ratio": "E = lse' - lse",
        "surprise_to_reward": "mean|surprise term| / mean|r|",
    }
    fig, axes = plt.subplots(len(DIAGNOSTICS), len(tasks), figsize=(5.5 * len(tasks), 3.2 * len(DIAGNOSTICS)))
    axes = np.asarray(axes).reshape(len(DIAGNOSTICS), len(tasks))
    for col, task in enumerate(tasks):
        for row_index, key in enumerate(DIAGNOSTICS):
            ax = axes[row_index, col]
            _plot_curves(ax, [r for r in rows if r["task"] == task], key, energy_methods)
            ax.axhline(0.0, color="grey", lw=0.8)
            ax.set_title(f"{task}: {labels[key]}", fontsize=9)
            if key == "surprise_to_reward" and ax.lines[:-1]:
                ax.set_yscale("log")  # a ratio of absolute values: positive, and spans decades
            if ax.lines[:-1]:  # the last line is the zero line; short runs may have no gradient step
                ax.legend(loc="best", fontsize=7)
    fig.suptitle("Surprise-term diagnostics\n(mean over the updates between evaluations, then over seeds)", fontsize=10)
    fig.tight_layout()
    fig.savefig(out_dir / "energy_ratio.png", dpi=100)
    plt.close(fig)


def diagnostics_table(
    rows: Sequence[dict[str, Any]], tasks: Sequence[str], methods: Sequence[str], keys: Sequence[str] = DIAGNOSTICS
) -> str:
    """
    A Markdown table of each diagnostic, averaged over a run's evaluations and then over seeds.

    :param rows: rows of :func:`collect_rows`
    :param tasks: preset names
    :param methods: method names (those without any of ``keys`` logged are left out)
    :param keys: the row's metrics to average
    :return: the table (empty when no run has any of them)
    """
    lines = [
        "| task | method | " + " | ".join(keys) + " |",
        "|---|---|" + "---:|" * len(keys),
    ]
    for task in tasks:
        for method in methods:
            cell_rows = [r for r in rows if r["task"] == task and r["method"] == method]
            seeds = sorted({r["seed"] for r in cell_rows})
            cells = []
            for key in keys:
                per_seed = [
                    float(np.mean(values))
                    for seed in seeds
                    if (values := [r[key] for r in cell_rows if r["seed"] == seed and not math.isnan(r[key])])
                ]
                mean, half = mean_ci95(per_seed)
                cells.append("" if math.isnan(mean) else f"{mean:.3g} ± {half:.2g}")
            if any(cells):
                lines.append(f"| {task} | {method} | " + " | ".join(cells) + " |")
    return "\n".join(lines) if len(lines) > 2 else ""


def final_rows(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """
    The last row (the end of training) of every run.

    :param rows: rows of :func:`collect_rows`
    :return: one row per (task, method, seed)
    """
    last: dict[tuple[str, str, int], dict[str, Any]] = {}
    for row in rows:
        key = (row["task"], row["method"], row["seed"])
        if key not in last or row["timesteps"] >= last[key]["timesteps"]:
            last[key] = row
    return list(last.values())


def results_table(rows: Sequence[dict[str, Any]], tasks: Sequence[str], methods: Sequence[str]) -> str:
    """
    The Markdown table of final greedy returns: mean ± 95% CI half-width over seeds.

    :param rows: rows of :func:`collect_rows`
    :param tasks: preset names (table rows)
    :param methods: method names (table columns)
    :return: the table
    """
    finals = final_rows(rows)
    lines = [
        "| task | budget (steps) | " + " | ".join(methods) + " |",
        "|---|---:|" + "---:|" * len(methods),
    ]
    for task in tasks:
        task_finals = [r for r in finals if r["task"] == task]
        if not task_finals:
            continue
        budgets = sorted({r["timesteps"] for r in task_finals})
        cells = []
        for method in methods:
            values = [r["eval_return_mean"] for r in task_finals if r["method"] == method]
            mean, half = mean_ci95(values)
            if not values:
                cells.append("—")
            elif math.isnan(half):
                cells.append(f"{mean:.2f} (n=1)")
            else:
                cells.append(f"{mean:.2f} ± {half:.2f} (n={len(values)})")
        lines.append(f"| {task} | {' / '.join(f'{b:,}' for b in budgets)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def last_three_mean(rows: Sequence[dict[str, Any]], task: str, method: str, seed: int) -> float:
    """
    The mean greedy return of a run's last three evaluations (the secondary metric).

    :param rows: rows of :func:`collect_rows`
    :param task: preset name
    :param method: method name
    :param seed: seed
    :return: the mean
    """
    run = sorted(
        (r for r in rows if (r["task"], r["method"], r["seed"]) == (task, method, seed)), key=lambda r: r["timesteps"]
    )
    return float(np.mean([r["eval_return_mean"] for r in run[-3:]]))


def paired_differences(
    rows: Sequence[dict[str, Any]], task: str, method: str, baseline: str
) -> tuple[list[int], np.ndarray, np.ndarray]:
    """
    ``method - baseline`` seed by seed, on the seeds both completed.

    :param rows: rows of :func:`collect_rows`
    :param task: preset name
    :param method: method name
    :param baseline: the method differences are taken against
    :return: the seeds, the differences of final returns and of the last-three means
    """
    finals = {(r["method"], r["seed"]): r["eval_return_mean"] for r in final_rows(rows) if r["task"] == task}
    seeds = sorted(s for (m, s) in finals if m == method and (baseline, s) in finals)
    final = np.array([finals[method, s] - finals[baseline, s] for s in seeds])
    last3 = np.array([last_three_mean(rows, task, method, s) - last_three_mean(rows, task, baseline, s) for s in seeds])
    return seeds, final, last3


def wilcoxon_p(differences: np.ndarray) -> float:
    """
    The two-sided Wilcoxon signed-rank p-value of paired differences (zeros dropped, scipy's default).

    :param differences: the paired differences
    :return: the p-value, NaN when every difference is 0 or there are fewer than two
    """
    from scipy.stats import wilcoxon

    if len(differences) < 2 or not np.any(differences != 0):
        return math.nan
    return float(wilcoxon(differences).pvalue)


def paired_table(rows: Sequence[dict[str, Any]], tasks: Sequence[str], methods: Sequence[str], baseline: str) -> str:
    """
    Paired differences from ``baseline``: mean with its 95% t-interval and the Wilcoxon p-value,
    for the final return and for the mean of the last three evaluations.

    :param rows: rows of :func:`collect_rows`
    :param tasks: preset names
    :param methods: method names (``baseline`` among them)
    :param baseline: the method differences are taken against
    :return: the Markdown table
    """
    lines = [
        f"| task | untrained (step 0) | {baseline} final | method | n | final - {baseline}: mean [95% CI] | "
        f"Wilcoxon p | last-3 mean - {baseline}: mean [95% CI] |",
        "|---|---:|---:|---|---:|---|---:|---|",
    ]
    for task in tasks:
        start = [r["eval_return_mean"] for r in rows if r["task"] == task and r["timesteps"] == 0]
        base = [r["eval_return_mean"] for r in final_rows(rows) if r["task"] == task and r["method"] == baseline]
        for method in methods:
            if method == baseline:
                continue
            seeds, final, last3 = paired_differences(rows, task, method, baseline)
            if not seeds:
                continue
            cells = []
            for d in (final, last3):
                mean, half = mean_ci95(list(d))
                cells.append(f"{mean:+.3f} [{mean - half:+.3f}, {mean + half:+.3f}]" if len(d) > 1 else f"{mean:+.3f}")
            lines.append(
                f"| {task} | {np.mean(start):.3f} | {np.mean(base):.3f} | {method} | {len(seeds)} | {cells[0]} | "
                f"{wilcoxon_p(final):.3g} | {cells[1]} |"
            )
    return "\n".join(lines)


def rliable_section(
    rows: Sequence[dict[str, Any]], out_dir: Path, tasks: Sequence[str], methods: Sequence[str], baseline: str
) -> list[str]:
    """
    rliable's estimates per task (IQM with stratified-bootstrap 95% intervals, probability of
    improvement over ``baseline``, performance profiles), as Markdown lines, and one
    ``comparison_<task>.png`` per task.

    :param rows: rows of :func:`collect_rows`
    :param out_dir: where the figures go
    :param tasks: preset names
    :param methods: method names
    :param baseline: the method the probability of improvement is taken against
    :return: the lines (a note instead when rliable is not installed)
    """
    try:
        from sb3_emix.zoo.compare import compare, comparison_table, plot_comparison
    except ImportError as error:  # pragma: no cover - the compare extra is part of the test extra
        return [f"(rliable's estimates need the compare extra: {error})"]
    lines = []
    finals = final_rows(rows)
    for task in tasks:
        scores = {m: [r["eval_return_mean"] for r in finals if r["task"] == task and r["method"] == m] for m in methods}
        scores = {m: v for m, v in scores.items() if len(v) >= 2}
        if baseline not in scores or len(scores) < 2:
            continue
        try:
            result = compare(scores, baseline, task=task)
        except ImportError as error:
            return [f"(rliable's estimates need the compare extra: {error})"]
        plot_comparison(scores, result, out_dir / f"comparison_{task}.png")
        lines += [f"### {task}", "", comparison_table(result), "", f"Figure: `comparison_{task}.png`.", ""]
    return lines


def write_results_md(
    rows: Sequence[dict[str, Any]],
    path: Path,
    tasks: Sequence[str],
    methods: Sequence[str],
    seeds: Sequence[int],
    commands: Sequence[str],
    baseline: str | None = None,
) -> str:
    """
    Write ``results.md`` and return its returns table.

    :param rows: rows of :func:`collect_rows`
    :param path: the Markdown file
    :param tasks: preset names
    :param methods: method names
    :param seeds: seeds asked for
    :param commands: the command lines that produced the runs
    :param baseline: the method paired differences and probabilities of improvement are taken
        against (default: TwinQMIX when run, else the first method)
    :return: the returns table (as in the file)
    """
    if baseline is None:
        baseline = "TwinQMIX" if "TwinQMIX" in methods else methods[0]
    table = results_table(rows, tasks, methods)
    finals = sorted(final_rows(rows), key=lambda r: (tasks.index(r["task"]), methods.index(r["method"]), r["seed"]))
    settings = "\n".join(
        f"- **{m}**: " + ", ".join(f"`{k}={v!r}`" for k, v in BENCH_METHODS[m].items()) for m in methods
    )
    lines = [
        "# Learning benchmark",
        "",
        "Greedy (epsilon 0) team return at the end of training: mean ± 95% confidence-interval half-width",
        "over seeds (Student's t, n - 1 degrees of freedom); n = number of seeds. Each method is the",
        "task preset's settings (`sb3_emix.zoo.presets`) with:",
        "",
        settings,
        "",
        f"Seeds: {' '.join(map(str, seeds))}.",
        "",
        table,
        "",
        "Curves: `learning_<task>.png`; the surprise-term diagnostics: `energy_ratio.png`; all rows: `learning.csv`.",
        "",
        "Surprise-term diagnostics (docs/metrics.md), each averaged over a run's evaluations, then mean ± 95%",
        "half-width over seeds:",
        "",
        diagnostics_table(rows, tasks, methods),
        "",
        f"## Paired differences from {baseline}",
        "",
        f"Seed by seed (same seeds, same evaluation episodes), each method minus {baseline}: the mean with its",
        "95% Student-t interval and the two-sided Wilcoxon signed-rank p-value (NaN when every difference",
        "is 0), for the final greedy return and for the mean of each run's last three evaluations.",
        "",
        paired_table(rows, tasks, methods, baseline),
        "",
        f"## rliable: IQM, probability of improvement over {baseline}, performance profiles",
        "",
        "Final greedy returns; interquartile mean with stratified-bootstrap 95% intervals (Agarwal et al. 2021).",
        "",
        *rliable_section(rows, path.parent, tasks, methods, baseline),
        "## Commands",
        "",
        "```",
        *commands,
        "```",
        "",
        "## Wall time per run",
        "",
        "Seconds from the start of the run to its last evaluation, on one torch thread, evaluations included.",
        "",
        "| task | method | seed | steps | final greedy return | wall time (s) |",
        "|---|---|---:|---:|---:|---:|",
        *(
            f"| {r['task']} | {r['method']} | {r['seed']} | {r['timesteps']:,} | {r['eval_return_mean']:.3f} "
            f"| {r['wall_time_s']:.1f} |"
            for r in finals
        ),
        "",
    ]
    path.write_text("\n".join(lines))
    return table


def write_reports(
    out_dir: Path,
    tasks: Sequence[str],
    methods: Sequence[str],
    seeds: Sequence[int],
    extra_commands: Sequence[str] = (),
    baseline: str | None = None,
) -> bool:
    """
    Write ``learning.csv``, the plots and ``results.md`` from the complete per-run CSVs in ``out_dir``
    (from its ``learning.csv`` where it has no ``runs/`` folder; that file is then left as it is).

    :param out_dir: the benchmark's output folder
    :param tasks: preset names
    :param methods: method names
    :param seeds: seeds
    :param extra_commands: command lines not in ``commands.txt`` (other machines' workers)
    :param baseline: the method of the paired differences (:func:`write_results_md`)
    :return: whether there was any complete run to report
    """
    rows = collect_rows(out_dir, tasks, methods, seeds)
    if not rows:
        print(f"No complete runs in {out_dir} for these tasks, methods and seeds.")
        return False
    if (out_dir / "runs").is_dir():  # without runs/, learning.csv is the source: leave it whole
        write_combined_csv(rows, out_dir / "learning.csv")
    plot_results(rows, out_dir, tasks, methods)
    commands_path = out_dir / "commands.txt"
    commands = commands_path.read_text().splitlines() if commands_path.exists() else []
    commands += [c for c in extra_commands if c not in commands]
    table = write_results_md(rows, out_dir / "results.md", tasks, methods, seeds, commands, baseline)
    print(table)
    print(f"Written: {out_dir}/learning.csv, learning_<task>.png, energy_ratio.png, results.md")
    return True


def marl_eval_runs(rows: Sequence[dict[str, Any]]) -> list[MarlEvalRun]:
    """
    The benchmark's runs for marl-eval's JSON (:mod:`sb3_emix.zoo.marl_eval`): each row one
    evaluation (``step_count`` its timesteps, ``elapsed_time`` its ``wall_time_s``), whose
    ``return`` is one value, the evaluation's mean (the CSV keeps no per-episode returns), with
    ``eval_win_rate`` as ``win_rate`` where the run has one; ``absolute_metrics`` is the run's
    last evaluation, the final return of :func:`results_table`.

    :param rows: rows of :func:`collect_rows` (or :func:`read_run_csv`)
    :return: one run per (task, method, seed), in the order the rows first name them
    """
    by_run: dict[tuple[str, str, int], list[dict[str, Any]]] = {}
    for row in rows:
        by_run.setdefault((row["task"], row["method"], row["seed"]), []).append(row)
    runs = []
    for (task, method, seed), run_rows in by_run.items():
        steps = [
            MarlEvalStep(
                step_count=row["timesteps"],
                returns=[row["eval_return_mean"]],
                win_rate=None if math.isnan(row.get("eval_win_rate", math.nan)) else row["eval_win_rate"],
                elapsed_time=None if math.isnan(row.get("wall_time_s", math.nan)) else row["wall_time_s"],
            )
            for row in sorted(run_rows, key=lambda r: r["timesteps"])
        ]
        environment = environment_name(PRESETS[task]["env"]) if task in PRESETS else task
        runs.append(MarlEvalRun(environment, task, method, seed, steps, steps[-1]))
    return runs


def all_rows(out_dir: Path) -> list[dict[str, Any]]:
    """
    Every row of a benchmark folder: its per-run CSVs (``runs/<task>/*.csv``), else its
    ``learning.csv``.

    :param out_dir: the benchmark's output folder
    :return: the rows, run after run
    :raises FileNotFoundError: the folder has neither
    """
    run_csvs = sorted((out_dir / "runs").glob("*/*.csv"))
    if run_csvs:
        return [row for path in run_csvs for row in read_run_csv(path)]
    if (out_dir / "learning.csv").is_file():
        return read_run_csv(out_dir / "learning.csv")
    raise FileNotFoundError(f"{out_dir} has no runs/<task>/*.csv and no learning.csv")


def split_runs(rows: Sequence[dict[str, Any]], out_dir: Path) -> list[Path]:
    """
    Write each run's rows as its own complete CSV under ``out_dir/runs/``, where
    ``benchmarks/learning.py --resume`` finds complete runs and skips them: a grid whose per-run
    CSVs were lost (a new machine) continues from its committed ``learning.csv``.

    :param rows: rows of :func:`all_rows` (each run's rows in order)
    :param out_dir: the grid's output folder
    :return: the CSVs written
    """
    runs: dict[tuple[str, str, int], list[dict[str, Any]]] = {}
    for row in rows:
        runs.setdefault((row["task"], row["method"], row["seed"]), []).append(row)
    paths = []
    for (task, method, seed), run_rows in runs.items():
        path = run_csv_path(out_dir, task, method, seed)
        path.parent.mkdir(parents=True, exist_ok=True)
        write_combined_csv(run_rows, path)
        paths.append(path)
    return paths


def main(argv: Sequence[str] | None = None) -> int:
    """
    Write a benchmark folder's rows as marl-eval's JSON, or as per-run CSVs in a grid's folder.

    :param argv: command-line arguments without the program name (default ``sys.argv[1:]``)
    :return: exit status: 0, or 2 for a folder without rows
    """
    parser = argparse.ArgumentParser(
        description="The learning benchmark's rows as marl-eval's JSON, or as a grid's per-run CSVs."
    )
    parser.add_argument("out", help="the benchmark's output folder (with runs/ or learning.csv)")
    parser.add_argument("--marl-eval", metavar="FILE", help="the marl-eval JSON file to write")
    parser.add_argument(
        "--split-runs",
        metavar="DIR",
        help="write each run as DIR/runs/<task>/<method>_seed<seed>.csv, the complete runs that "
        "benchmarks/learning.py --out DIR --resume skips",
    )
    args = parser.parse_args(argv)
    if not (args.marl_eval or args.split_runs):
        parser.error("say what to write: --marl-eval FILE and/or --split-runs DIR")
    try:
        rows = all_rows(Path(args.out))
    except FileNotFoundError as error:
        parser.error(str(error))
    if args.marl_eval:
        runs = marl_eval_runs(rows)
        path = write_marl_eval(runs, args.marl_eval)
        print(f"marl-eval JSON: {path} ({len(runs)} runs; {MARL_EVAL_VALUES})")
    if args.split_runs:
        paths = split_runs(rows, Path(args.split_runs))
        print(f"{len(paths)} complete runs written under {Path(args.split_runs) / 'runs'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
