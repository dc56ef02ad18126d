"""Learning benchmark: EMIX, QMIX, TwinQMIX and VDN over seeds and tasks, with greedy learning curves.

    python benchmarks/learning.py --seeds 0 1 2 --jobs 2
    python benchmarks/learning.py --timesteps 100000 rware-tiny-2ag=500000 --resume
    python benchmarks/learning.py --plot-only
    python benchmarks/learning.py --storage postgresql://user:pw@host/optuna --study-name grid   # on every machine

The four methods are settings of the same :class:`~sb3_emix.EMIX` class (see :data:`sb3_emix.presets.METHODS`),
trained on each task with its preset's env and ``model_kwargs`` (:mod:`sb3_emix.presets`), the
method's ``beta``, ``n_target_mixers`` and ``mixer`` taking precedence. Each run (task, method,
seed) is one process with one torch thread.

With ``--storage URL`` (any SQLAlchemy URL Optuna takes; needs the ``tune`` extra) the same grid
is a shared Optuna study: each cell (task, method, seed) is a queued trial, each machine running
the command is a worker that takes queued cells, and Optuna hands a queued trial to exactly one
worker. A worker that dies stops its heartbeat and its cell is queued again. A finished run's
rows are kept in its trial, so every machine, including one that ran nothing
(``--plot-only --storage URL``), writes the same per-run CSVs, plots and table.

Written in ``--out``:

- ``runs/<task>/<method>_seed<seed>.csv``: one run's learning curve. It is written as
  ``.csv.part`` while the run goes and renamed when the run is complete, so ``--resume`` skips
  exactly the runs that finished.
- ``learning.csv``: every run's rows together.
- ``learning_<task>.png``: greedy return against joint env steps, mean over seeds with a 95%
  t-interval band, one line per method.
- ``energy_ratio.png``: EMIX's energy ratio E over training, one panel per task.
- ``results.md``: final greedy return per method and task (mean ± 95% CI half-width over
  seeds), the budgets, seeds, command lines and the wall time of every run.

Columns of the CSVs:

- ``timesteps``: joint env steps trained so far (0 is the untrained policy).
- ``eval_return_mean`` / ``eval_return_std``: greedy (epsilon 0) team return over
  ``--eval-episodes`` episodes of a separate team env. It is reseeded identically before every
  evaluation, so the points of a curve differ by the policy only, not by the episodes drawn.
- ``energy_ratio``: mean of ``train/energy_ratio`` (E = lse' - lse, see ``docs/algorithm.md``)
  over the gradient steps since the previous row; empty for methods with ``beta=0`` (they have
  no energy term) and before the first gradient step.
- ``wall_time_s``: seconds since the run started, evaluations included.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import multiprocessing
import os
import shlex
import signal
import socket
import sys
import time
import traceback
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_emix import EMIX, make_team_vec_env
from sb3_emix.policies import SURPRISE_UPDATES
from sb3_emix.presets import METHODS, PRESETS, get_preset, make_env

DEFAULT_TASKS = ("simple_spread", "lbf-8x8-2p-2f-coop", "rware-tiny-2ag")
DEFAULT_OUT = "benchmarks/results/learning"
CSV_FIELDS = (
    "task",
    "method",
    "seed",
    "timesteps",
    "eval_return_mean",
    "eval_return_std",
    "energy_ratio",
    "energy_lag",
    "energy_temporal",
    "surprise_to_reward",
    "wall_time_s",
)
# The surprise term's train/ diagnostics (docs/metrics.md), averaged between evaluations.
# (energy_lag and energy_temporal stay CSV columns for runs of the retired trained readings.)
DIAGNOSTICS = ("energy_ratio", "surprise_to_reward")
# The paper's methods, EMIX under each reading of its surprise term (docs/algorithm.md), and overlap_learning.
BENCH_METHODS: dict[str, dict[str, Any]] = {
    **METHODS,
    **{f"EMIX-{reading}": {**METHODS["EMIX"], "surprise_update": reading} for reading in SURPRISE_UPDATES},
    # Issue 9's learning-parity check: the same methods with their gradient steps overlapped.
    **{f"{name}-overlap": {**METHODS[name], "overlap_learning": True} for name in ("EMIX", "QMIX")},
}
# Evaluation episodes come from seeds of their own, apart from the training env's.
EVAL_SEED_OFFSET = 10_000
# Two-sided 95% quantiles t_{0.975, df} of Student's t distribution. scipy is not a dependency;
# between the listed degrees of freedom the quantile is interpolated linearly in 1 / df.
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


@dataclass(frozen=True)
class RunSpec:
    """
    One benchmark run: a method trained on a task with a seed.

    :param task: preset name (:data:`sb3_emix.presets.PRESETS`)
    :param method: key of :data:`BENCH_METHODS`
    :param seed: random seed of the model and the training env
    :param timesteps: joint env steps to train for
    :param eval_every: joint env steps between greedy evaluations
    :param eval_episodes: episodes per greedy evaluation
    :param out_dir: the benchmark's output folder
    """

    task: str
    method: str
    seed: int
    timesteps: int
    eval_every: int
    eval_episodes: int
    out_dir: str

    @property
    def csv_path(self) -> Path:
        """The run's CSV once it is complete."""
        return run_csv_path(Path(self.out_dir), self.task, self.method, self.seed)

    @property
    def label(self) -> str:
        """``task method seed N``, for progress lines."""
        return f"{self.task} {self.method} seed {self.seed}"


def run_csv_path(out_dir: Path, task: str, method: str, seed: int) -> Path:
    """
    Where the complete CSV of a run lives.

    :param out_dir: the benchmark's output folder
    :param task: preset name
    :param method: method name
    :param seed: seed
    :return: ``out_dir/runs/<task>/<method>_seed<seed>.csv``
    """
    return out_dir / "runs" / task / f"{method}_seed{seed}.csv"


def model_kwargs_for(task: str, method: str) -> dict[str, Any]:
    """
    The EMIX keyword arguments of ``method`` on ``task``: the preset's, overridden by the method's.

    :param task: preset name
    :param method: key of :data:`BENCH_METHODS`
    :return: keyword arguments for :class:`~sb3_emix.EMIX`
    """
    return {**get_preset(task)["model_kwargs"], **BENCH_METHODS[method]}


class LearningCurveCallback(BaseCallback):
    """
    Greedy evaluations every ``eval_every`` joint env steps and at the end, with the mean of each
    of :data:`DIAGNOSTICS` over the gradient steps in between; stops training at ``total_timesteps``.

    :param eval_env: a team VecEnv used for evaluations only
    :param eval_every: joint env steps between evaluations
    :param n_eval_episodes: episodes per evaluation
    :param eval_seed: seed of the evaluation env before every evaluation
    :param total_timesteps: the budget: training stops exactly there (episodes end at
        different times, and an exact budget keeps every seed's curve on the same grid)
    :param on_row: called after every evaluation with ``timesteps``, ``eval_return_mean``,
        ``eval_return_std`` and the :data:`DIAGNOSTICS` (NaN when no gradient step recorded one)
    """

    def __init__(
        self,
        eval_env: Any,
        eval_every: int,
        n_eval_episodes: int,
        eval_seed: int,
        total_timesteps: int,
        on_row: Callable[[dict[str, Any]], None],
    ) -> None:
        super().__init__()
        self.eval_env = eval_env
        self.eval_every = eval_every
        self.n_eval_episodes = n_eval_episodes
        self.eval_seed = eval_seed
        self.total_timesteps = total_timesteps
        self.on_row = on_row
        self._diagnostics: dict[str, list[float]] = {key: [] for key in DIAGNOSTICS}
        self._seen_updates = 0
        self._next_eval = 0

    def _read_energy(self) -> None:
        # EMIX.train records train/<diagnostic> (the mean over its gradient steps) in the
        # logger; the update counter tells a fresh value from one already read. learn() is
        # called with log_interval=None so the logger is never dumped, which would clear it.
        n_updates = self.model._n_updates
        if n_updates > self._seen_updates:
            for key, values in self._diagnostics.items():
                value = self.model.logger.name_to_value.pop(f"train/{key}", None)
                if value is not None:
                    values.append(float(value))
        self._seen_updates = n_updates

    def _evaluate(self) -> None:
        self._read_energy()
        self.eval_env.seed(self.eval_seed)
        mean, std = evaluate_policy(self.model, self.eval_env, n_eval_episodes=self.n_eval_episodes, deterministic=True)
        diagnostics = {key: float(np.mean(values)) if values else math.nan for key, values in self._diagnostics.items()}
        self._diagnostics = {key: [] for key in DIAGNOSTICS}
        self.on_row(
            {
                "timesteps": self.num_timesteps,
                "eval_return_mean": float(mean),
                "eval_return_std": float(std),
                **diagnostics,
            }
        )
        self._next_eval = (self.num_timesteps // self.eval_every + 1) * self.eval_every

    def _on_training_start(self) -> None:
        self._evaluate()  # the untrained policy, at step 0

    def _on_rollout_start(self) -> None:
        # A rollout starts right after the previous train(): the place to read its energy.
        self._read_energy()

    def _on_step(self) -> bool:
        done = self.num_timesteps >= self.total_timesteps
        if done or self.num_timesteps >= self._next_eval:
            self._evaluate()
        return not done


def _format(value: Any) -> Any:
    if isinstance(value, float):
        return "" if math.isnan(value) else f"{value:.6g}"
    return value


def run_one(spec: RunSpec) -> dict[str, Any]:
    """
    Train one method on one task and write its learning curve CSV (the worker of :func:`run_all`).

    :param spec: the run
    :return: the final row of the run's CSV
    """
    # Tiny networks: one thread is fastest and lets --jobs runs share the cores without contention.
    th.set_num_threads(1)

    start = time.perf_counter()
    team_kwargs = get_preset(spec.task)["team_kwargs"]
    env = make_team_vec_env(make_env(spec.task), **team_kwargs)
    model = EMIX("MlpPolicy", env, seed=spec.seed, device="cpu", verbose=0, **model_kwargs_for(spec.task, spec.method))
    eval_env = make_team_vec_env(make_env(spec.task), **team_kwargs)

    final_path = spec.csv_path
    final_path.parent.mkdir(parents=True, exist_ok=True)
    part_path = final_path.with_suffix(".csv.part")
    rows: list[dict[str, Any]] = []
    with part_path.open("w", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=CSV_FIELDS)
        writer.writeheader()

        def on_row(values: dict[str, Any]) -> None:
            # wall time counts from before the model was built: setup is part of a run's cost.
            values["wall_time_s"] = time.perf_counter() - start
            row = {"task": spec.task, "method": spec.method, "seed": spec.seed, **values}
            rows.append(row)
            writer.writerow({k: _format(v) for k, v in row.items()})
            file.flush()
            print(
                f"  {spec.label}: {row['timesteps']:>9,} steps  greedy return {row['eval_return_mean']:9.3f}  "
                f"({row['wall_time_s']:.0f} s)",
                flush=True,
            )

        callback = LearningCurveCallback(
            eval_env, spec.eval_every, spec.eval_episodes, spec.seed + EVAL_SEED_OFFSET, spec.timesteps, on_row
        )
        model.learn(spec.timesteps, callback=callback, log_interval=None)
    model.env.close()
    eval_env.close()
    if rows[-1]["timesteps"] != spec.timesteps:
        raise RuntimeError(f"{spec.label} stopped at {rows[-1]['timesteps']} steps, not {spec.timesteps}")
    part_path.replace(final_path)
    return rows[-1]


def read_run_csv(path: Path) -> list[dict[str, Any]]:
    """
    The rows of a per-run CSV, with numbers parsed (an empty or missing diagnostic is NaN).

    :param path: the CSV
    :return: its rows
    """
    rows = []
    with path.open(newline="") as file:
        for row in csv.DictReader(file):
            rows.append(
                {
                    "task": row["task"],
                    "method": row["method"],
                    "seed": int(row["seed"]),
                    "timesteps": int(row["timesteps"]),
                    **{
                        k: float(row[k]) if row.get(k) else math.nan
                        for k in ("eval_return_mean", "eval_return_std", *DIAGNOSTICS, "wall_time_s")
                    },
                }
            )
    return rows


def is_complete(spec: RunSpec) -> bool:
    """
    Whether ``spec`` has a complete CSV with its budget (what ``--resume`` skips).

    :param spec: the run
    :return: ``True`` when the CSV exists and ends at ``spec.timesteps``
    """
    if not spec.csv_path.exists():
        return False
    try:
        rows = read_run_csv(spec.csv_path)
    except (OSError, KeyError, ValueError):
        return False
    return bool(rows) and rows[-1]["timesteps"] == spec.timesteps


def _ignore_sigint() -> None:
    # Ctrl-C reaches every process of the terminal's group. A worker that died of it between two
    # runs would leave ProcessPoolExecutor waiting for it (it can hang on shutdown), so the
    # workers ignore it and the parent, which gets it too, terminates them.
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def run_all(specs: Sequence[RunSpec], jobs: int) -> list[tuple[RunSpec, str]]:
    """
    Run ``specs`` in ``jobs`` worker processes (spawned, one fresh process per run).

    :param specs: the runs
    :param jobs: number of worker processes
    :return: the runs that failed, each with its error
    """
    failures: list[tuple[RunSpec, str]] = []
    # A fresh process per run frees its replay buffer and leaves no torch state to the next.
    extra = {"max_tasks_per_child": 1} if sys.version_info >= (3, 11) else {}
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=jobs, mp_context=context, initializer=_ignore_sigint, **extra) as pool:
        futures: dict[Future, RunSpec] = {pool.submit(run_one, spec): spec for spec in specs}
        try:
            for done, future in enumerate(as_completed(futures), start=1):
                spec = futures[future]
                try:
                    final = future.result()
                except Exception as error:  # one failed run must not lose the others
                    message = "".join(traceback.format_exception_only(type(error), error)).strip()
                    failures.append((spec, message))
                    print(f"[{done}/{len(specs)}] {spec.label}: FAILED: {message}", flush=True)
                    continue
                print(
                    f"[{done}/{len(specs)}] {spec.label}: final greedy return {final['eval_return_mean']:.3f} "
                    f"in {final['wall_time_s']:.0f} s",
                    flush=True,
                )
        except KeyboardInterrupt:
            # The workers ignore Ctrl-C (see _ignore_sigint): end them here, every one at once, so
            # no queued run starts after the interrupt. Their .csv.part files are not complete runs.
            for process in multiprocessing.active_children():
                process.terminate()
            pool.shutdown(wait=True, cancel_futures=True)
            raise
    return failures


def collect_rows(out_dir: Path, tasks: Sequence[str], methods: Sequence[str], seeds: Sequence[int]) -> list[dict]:
    """
    Rows of every complete run of ``tasks`` x ``methods`` x ``seeds`` found in ``out_dir``.

    :param out_dir: the benchmark's output folder
    :param tasks: preset names
    :param methods: method names
    :param seeds: seeds
    :return: the rows, run after run
    """
    rows = []
    for task in tasks:
        for method in methods:
            for seed in seeds:
                path = run_csv_path(out_dir, task, method, seed)
                if path.exists():
                    rows.extend(read_run_csv(path))
    return rows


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
            writer.writerow({k: _format(row[k]) for k in CSV_FIELDS})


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
    Write ``learning_<task>.png`` for every task with results, and ``energy_ratio.png``.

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
        fig, ax = plt.subplots(figsize=(7, 4.5))
        _plot_curves(ax, [r for r in rows if r["task"] == task], "eval_return_mean", methods)
        ax.set_ylabel("greedy team return")
        ax.set_title(f"{task}: mean over seeds, 95% t-interval")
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


def diagnostics_table(rows: Sequence[dict[str, Any]], tasks: Sequence[str], methods: Sequence[str]) -> str:
    """
    A Markdown table of each diagnostic, averaged over a run's evaluations and then over seeds.

    :param rows: rows of :func:`collect_rows`
    :param tasks: preset names
    :param methods: method names (those without an energy term are left out)
    :return: the table (empty when no run has an energy term)
    """
    lines = [
        "| task | method | " + " | ".join(DIAGNOSTICS) + " |",
        "|---|---|" + "---:|" * len(DIAGNOSTICS),
    ]
    for task in tasks:
        for method in methods:
            cell_rows = [r for r in rows if r["task"] == task and r["method"] == method]
            seeds = sorted({r["seed"] for r in cell_rows})
            cells = []
            for key in DIAGNOSTICS:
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


def write_results_md(
    rows: Sequence[dict[str, Any]],
    path: Path,
    tasks: Sequence[str],
    methods: Sequence[str],
    seeds: Sequence[int],
    commands: Sequence[str],
) -> str:
    """
    Write ``results.md`` and return its returns table.

    :param rows: rows of :func:`collect_rows`
    :param path: the Markdown file
    :param tasks: preset names
    :param methods: method names
    :param seeds: seeds asked for
    :param commands: the command lines that produced the runs
    :return: the returns table (as in the file)
    """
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
        "task preset's settings (`sb3_emix.presets`) with:",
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


def cell_key(task: str, method: str, seed: int) -> str:
    """
    The name of a grid cell in a shared study (the trial's ``cell`` user attribute).

    :param task: preset name
    :param method: method name
    :param seed: seed
    :return: ``"<task>/<method>/seed<seed>"``
    """
    return f"{task}/{method}/seed{seed}"


def grid_settings(specs: Sequence[RunSpec]) -> dict[str, Any]:
    """
    What a shared study's cells are and how they train; every worker of the study must agree.

    :param specs: the runs of the grid
    :return: tasks, methods, seeds and, per task, budget and evaluation settings
    """
    return {
        "tasks": list(dict.fromkeys(s.task for s in specs)),
        "methods": list(dict.fromkeys(s.method for s in specs)),
        "seeds": list(dict.fromkeys(s.seed for s in specs)),
        "timesteps": {s.task: s.timesteps for s in specs},
        "eval_every": {s.task: s.eval_every for s in specs},
        "eval_episodes": specs[0].eval_episodes if specs else None,
    }


def open_grid_study(url: str, study_name: str, specs: Sequence[RunSpec], heartbeat_interval: int) -> Any:
    """
    Create or load the shared study of ``specs``, and check that it holds the same grid.

    :param url: SQLAlchemy URL of the storage
    :param study_name: the study's name
    :param specs: the grid's runs
    :param heartbeat_interval: seconds between a running cell's heartbeats
    :return: the ``optuna.Study``
    """
    import optuna

    from sb3_emix.tune import TuneError, open_storage

    study = optuna.create_study(
        storage=open_storage(url, heartbeat_interval), study_name=study_name, direction="maximize", load_if_exists=True
    )
    grid = json.loads(json.dumps(grid_settings(specs)))  # as the storage gives it back
    stored = study.user_attrs.get("grid")
    if stored is None:
        study.set_user_attr("grid", grid)
    elif stored != grid:
        differ = sorted(k for k in grid if grid[k] != stored.get(k))
        raise TuneError(
            f"study {study_name!r} holds another grid ({'; '.join(f'{k}: {stored.get(k)}' for k in differ)}); "
            "run it with its arguments or choose another --study-name"
        )
    return study


def enqueue_missing_cells(study: Any, specs: Sequence[RunSpec]) -> int:
    """
    Queue every cell that has no complete, running or queued trial (new cells, and cells whose
    run raised, which are retried as ``--resume`` retries them). A dead worker's running cell is
    failed first, and queued again by the storage's retry callback.

    :param study: the shared study
    :param specs: the grid's runs
    :return: the number of cells queued
    """
    import optuna
    from optuna.trial import TrialState

    from sb3_emix.tune.storage import quiet_experimental

    with quiet_experimental():
        optuna.storages.fail_stale_trials(study)
    states = (TrialState.COMPLETE, TrialState.RUNNING, TrialState.WAITING)
    claimed = {t.user_attrs.get("cell") for t in study.get_trials(deepcopy=False, states=states)}
    queued = 0
    for spec in specs:
        key = cell_key(spec.task, spec.method, spec.seed)
        if key not in claimed:
            study.enqueue_trial({"task": spec.task, "method": spec.method, "seed": spec.seed}, user_attrs={"cell": key})
            queued += 1
    return queued


class CellNotRun(Exception):
    """A trial that does not run its cell: the queue was empty, or another trial has the cell."""


class CellObjective:
    """
    The objective of a shared grid study: run the trial's cell (:func:`run_one`), keep its rows
    in the trial and return its final greedy return.

    :param specs: the grid's runs
    :param command: this worker's command line, kept with each trial for ``results.md``
    """

    def __init__(self, specs: Sequence[RunSpec], command: str) -> None:
        self.specs = {cell_key(s.task, s.method, s.seed): s for s in specs}
        self.grid = grid_settings(specs)
        self.command = command

    def __call__(self, trial: Any) -> float:
        from optuna.trial import TrialState

        key = trial.user_attrs.get("cell")
        if key is None:
            # Another worker took the last queued cell between this worker's check and its ask.
            raise CellNotRun("no queued cell left")
        # Two workers queueing the same missing cell at once make two trials of it. Queued trials
        # are handed out lowest number first, so the later one finds the earlier running (or
        # done) and stands down: each cell runs once.
        others = trial.study.get_trials(deepcopy=False, states=(TrialState.RUNNING, TrialState.COMPLETE))
        earlier = [
            t.number
            for t in others
            if t.user_attrs.get("cell") == key
            and t.number != trial.number
            and (t.state == TrialState.COMPLETE or t.number < trial.number)
        ]
        if earlier:
            trial.set_user_attr("duplicate_of", earlier[0])
            raise CellNotRun(f"{key} is trial {earlier[0]}'s")
        spec = self.specs[key]
        trial.suggest_categorical("task", self.grid["tasks"])
        trial.suggest_categorical("method", self.grid["methods"])
        trial.suggest_categorical("seed", self.grid["seeds"])
        trial.set_user_attr("host", f"{socket.gethostname()}:{os.getpid()}")
        trial.set_user_attr("command", self.command)
        try:
            final = run_one(spec)
        except Exception as error:
            trial.set_user_attr("error", "".join(traceback.format_exception_only(type(error), error)).strip())
            raise
        with spec.csv_path.open(newline="") as file:
            trial.set_user_attr("rows", list(csv.DictReader(file)))
        return float(final["eval_return_mean"])


def _stop_when_queue_is_empty(study: Any, trial: Any) -> None:
    from optuna.trial import TrialState

    if not study.get_trials(deepcopy=False, states=(TrialState.WAITING,)):
        study.stop()


def grid_worker(url: str, study_name: str, specs: Sequence[RunSpec], heartbeat_interval: int, command: str) -> None:
    """
    One worker of a shared grid: queue the missing cells, then run queued cells until none is left.

    :param url: SQLAlchemy URL of the storage
    :param study_name: the study's name
    :param specs: the grid's runs
    :param heartbeat_interval: seconds between a running cell's heartbeats
    :param command: the command line, kept with each trial
    """
    from optuna.trial import TrialState

    from sb3_emix.tune.storage import quiet_experimental

    study = open_grid_study(url, study_name, specs, heartbeat_interval)
    enqueue_missing_cells(study, specs)
    if study.get_trials(deepcopy=False, states=(TrialState.WAITING,)):
        with quiet_experimental():
            # A failed run fails its trial only, as one failed run does not stop run_all.
            study.optimize(CellObjective(specs, command), callbacks=[_stop_when_queue_is_empty], catch=(Exception,))


def export_grid(study: Any, out_dir: Path) -> tuple[list[tuple[str, str]], list[str]]:
    """
    Write every complete cell of a shared study to its per-run CSV in ``out_dir``.

    :param study: the shared study
    :param out_dir: the benchmark's output folder
    :return: the cells that failed and have no complete trial, each with its error, and the
        command lines the trials were run with
    """
    from optuna.trial import TrialState

    done: set[str] = set()
    commands: list[str] = []
    for trial in study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)):
        rows = trial.user_attrs["rows"]
        path = run_csv_path(out_dir, trial.params["task"], trial.params["method"], trial.params["seed"])
        path.parent.mkdir(parents=True, exist_ok=True)
        part = path.with_suffix(".csv.part")
        with part.open("w", newline="") as file:
            writer = csv.DictWriter(file, fieldnames=CSV_FIELDS)
            writer.writeheader()
            writer.writerows(rows)
        part.replace(path)
        done.add(trial.user_attrs["cell"])
        if trial.user_attrs.get("command") not in commands:
            commands.append(trial.user_attrs.get("command"))
    failures = {
        t.user_attrs["cell"]: t.user_attrs["error"]
        for t in study.get_trials(deepcopy=False, states=(TrialState.FAIL,))
        if "error" in t.user_attrs and t.user_attrs["cell"] not in done
    }
    return sorted(failures.items()), [c for c in commands if c]


def run_grid(
    url: str, study_name: str, specs: Sequence[RunSpec], jobs: int, heartbeat_interval: int, command: str
) -> None:
    """
    Run ``jobs`` workers of the shared grid on this machine (in this process for one).

    :param url: SQLAlchemy URL of the storage
    :param study_name: the study's name
    :param specs: the grid's runs
    :param jobs: worker processes
    :param heartbeat_interval: seconds between a running cell's heartbeats
    :param command: the command line, kept with each trial
    """
    args = (url, study_name, specs, heartbeat_interval, command)
    if jobs == 1:
        grid_worker(*args)
        return
    # Separate processes, each its own Optuna worker with its own heartbeat: a killed one loses
    # only its cell, which the storage queues again.
    context = multiprocessing.get_context("spawn")
    workers = [context.Process(target=grid_worker, args=args) for _ in range(jobs)]
    for worker in workers:
        worker.start()
    for worker in workers:
        worker.join()


def parse_timesteps(tokens: Sequence[str] | None, tasks: Sequence[str]) -> dict[str, int]:
    """
    The budget of every task from ``--timesteps``: ``N`` for all, ``task=N`` for one.

    :param tokens: the ``--timesteps`` values (``None``: every preset's own ``timesteps``)
    :param tasks: the tasks to run
    :return: joint env steps per task
    """
    default: int | None = None
    overrides: dict[str, int] = {}
    for token in tokens or []:
        name, sep, value = token.rpartition("=")
        try:
            steps = int(value.replace("_", ""))
        except ValueError:
            raise ValueError(f"--timesteps takes N or task=N, got {token!r}") from None
        if steps < 1:
            raise ValueError(f"--timesteps must be positive, got {token!r}")
        if not sep:
            default = steps
        elif name not in tasks:
            raise ValueError(f"--timesteps {token!r} names a task that is not run (tasks: {', '.join(tasks)})")
        else:
            overrides[name] = steps
    return {task: overrides.get(task, default or get_preset(task)["timesteps"]) for task in tasks}


def build_parser() -> argparse.ArgumentParser:
    """
    The benchmark's argument parser.

    :return: the parser
    """
    parser = argparse.ArgumentParser(
        description="EMIX, QMIX, TwinQMIX and VDN x seeds x tasks: greedy learning curves, plots and a table.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument("--tasks", nargs="+", default=list(DEFAULT_TASKS), help="preset names")
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(BENCH_METHODS), help="methods")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2], help="seeds")
    parser.add_argument(
        "--timesteps",
        nargs="+",
        metavar="N|TASK=N",
        help="joint env steps per run: N for every task, TASK=N for one (default: each preset's timesteps)",
    )
    parser.add_argument(
        "--eval-every", type=int, help="joint env steps between greedy evaluations (default: a task's budget / 20)"
    )
    parser.add_argument("--eval-episodes", type=int, default=10, help="episodes per greedy evaluation")
    parser.add_argument("--out", default=DEFAULT_OUT, help="output folder")
    parser.add_argument("--jobs", type=int, default=1, help="runs in parallel, one process each")
    parser.add_argument("--resume", action="store_true", help="skip runs whose CSV is complete")
    parser.add_argument("--plot-only", action="store_true", help="only rebuild learning.csv, plots and results.md")
    parser.add_argument(
        "--storage",
        help="Optuna storage URL (sqlite:///grid.db, postgresql://...): run as a worker of a grid shared by "
        "every machine given the same URL and study (the storage knows what is done: no --resume needed); "
        "with --plot-only, write the CSVs and plots from it",
    )
    parser.add_argument("--study-name", default="learning", help="the shared grid's study name in --storage")
    parser.add_argument(
        "--heartbeat-interval",
        type=int,
        default=60,
        help="with --storage: seconds between a run's heartbeats; a run silent for twice this is queued again",
    )
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """
    Run the benchmark (unless ``--plot-only``), then write the combined CSV, plots and table.

    :param argv: command-line arguments without the program name (default ``sys.argv[1:]``)
    :return: exit status: 0, 1 when a run failed, 2 for a bad command line, 130 when interrupted
    """
    parser = build_parser()
    args = parser.parse_args(argv)

    unknown = [t for t in args.tasks if t not in PRESETS]
    if unknown:
        parser.error(f"unknown tasks {unknown}; presets: {', '.join(PRESETS)}")
    for name in ("eval_every", "eval_episodes", "jobs", "heartbeat_interval"):
        value = getattr(args, name)
        if value is not None and value < 1:
            parser.error(f"--{name.replace('_', '-')} must be at least 1, got {value}")
    try:
        budgets = parse_timesteps(args.timesteps, args.tasks)
    except ValueError as error:
        parser.error(str(error))
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    commands_path = out_dir / "commands.txt"

    failures: list[tuple[RunSpec, str]] = []
    # Within a task, seed by seed: an interrupted benchmark has every method on its first seeds.
    specs = [
        RunSpec(
            task,
            method,
            seed,
            budgets[task],
            args.eval_every or max(1, budgets[task] // 20),
            args.eval_episodes,
            str(out_dir),
        )
        for task in args.tasks
        for seed in args.seeds
        for method in args.methods
    ]
    command = shlex.join(["python", *sys.argv]) if argv is None else shlex.join(argv)
    if args.storage:
        return _main_with_storage(args, specs, command, out_dir)
    if not args.plot_only:
        with commands_path.open("a") as file:
            file.write(command + "\n")
        todo = [s for s in specs if not (args.resume and is_complete(s))]
        if len(todo) < len(specs):
            print(f"--resume: {len(specs) - len(todo)} of {len(specs)} runs are complete and skipped")
        print(f"{len(todo)} runs, {args.jobs} at a time; budgets: {budgets}", flush=True)
        start = time.perf_counter()
        try:
            failures = run_all(todo, args.jobs)
        except KeyboardInterrupt:
            print("Interrupted: complete runs are kept; rerun the same command with --resume to go on.")
            return 130
        print(f"Benchmark wall time {time.perf_counter() - start:.0f} s", flush=True)

    if not write_reports(out_dir, args.tasks, args.methods, args.seeds):
        return 1
    for spec, message in failures:
        print(f"FAILED: {spec.label}: {message}", file=sys.stderr)
    return 1 if failures else 0


def write_reports(
    out_dir: Path,
    tasks: Sequence[str],
    methods: Sequence[str],
    seeds: Sequence[int],
    extra_commands: Sequence[str] = (),
) -> bool:
    """
    Write ``learning.csv``, the plots and ``results.md`` from the complete per-run CSVs in ``out_dir``.

    :param out_dir: the benchmark's output folder
    :param tasks: preset names
    :param methods: method names
    :param seeds: seeds
    :param extra_commands: command lines not in ``commands.txt`` (other machines' workers)
    :return: whether there was any complete run to report
    """
    rows = collect_rows(out_dir, tasks, methods, seeds)
    if not rows:
        print(f"No complete runs in {out_dir} for these tasks, methods and seeds.")
        return False
    write_combined_csv(rows, out_dir / "learning.csv")
    plot_results(rows, out_dir, tasks, methods)
    commands_path = out_dir / "commands.txt"
    commands = commands_path.read_text().splitlines() if commands_path.exists() else []
    commands += [c for c in extra_commands if c not in commands]
    table = write_results_md(rows, out_dir / "results.md", tasks, methods, seeds, commands)
    print(table)
    print(f"Written: {out_dir}/learning.csv, learning_<task>.png, energy_ratio.png, results.md")
    return True


def _main_with_storage(args: argparse.Namespace, specs: Sequence[RunSpec], command: str, out_dir: Path) -> int:
    """``main`` with ``--storage``: run this machine's workers of the shared grid, then report from the storage."""
    try:
        from sb3_emix.tune import TuneError
        from sb3_emix.tune.storage import shown_url
    except ImportError as error:
        print(f"learning.py: error: --storage {error}", file=sys.stderr)
        return 2
    # The command is kept in the storage and in results.md: never with the database password.
    command = command.replace(args.storage, shown_url(args.storage))
    try:
        if not args.plot_only:
            print(f"Worker of study {args.study_name!r} ({len(specs)} cells), {args.jobs} process(es)", flush=True)
            start = time.perf_counter()
            try:
                run_grid(args.storage, args.study_name, specs, args.jobs, args.heartbeat_interval, command)
            except KeyboardInterrupt:
                print("Interrupted: the interrupted cells are failed in the storage and queued again by the next run.")
                return 130
            print(f"Worker wall time {time.perf_counter() - start:.0f} s", flush=True)
        study = open_grid_study(args.storage, args.study_name, specs, args.heartbeat_interval)
    except TuneError as error:
        print(f"learning.py: error: {error}", file=sys.stderr)
        return 2
    failures, commands = export_grid(study, out_dir)
    if not write_reports(out_dir, args.tasks, args.methods, args.seeds, commands):
        return 1
    for cell, message in failures:
        print(f"FAILED: {cell}: {message}", file=sys.stderr)
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
