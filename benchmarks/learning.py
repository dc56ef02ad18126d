"""Learning benchmark: EMIX, QMIX, TwinQMIX and VDN over seeds and tasks, with greedy learning curves.

    python benchmarks/learning.py --seeds 0 1 2 --jobs 2
    python benchmarks/learning.py --timesteps 100000 rware-tiny-2ag=500000 --resume
    python benchmarks/learning.py --plot-only
    python benchmarks/learning.py --storage postgresql://user:pw@host/optuna --study-name grid   # on every machine

The four methods are settings of the same :class:`~sb3_emix.EMIX` class (see :data:`sb3_emix.zoo.presets.METHODS`),
trained on each task with its preset's env and ``model_kwargs`` (:mod:`sb3_emix.zoo.presets`), the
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
import shlex
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from learning_grid import export_grid, open_grid_study, run_grid
from learning_report import write_reports
from learning_runs import BENCH_METHODS, DEFAULT_OUT, DEFAULT_TASKS, RunSpec, is_complete, run_all

from sb3_emix.zoo.presets import METHODS, PRESETS, get_preset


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
    parser.add_argument(
        "--checkpoint-every",
        type=int,
        default=0,
        help="joint env steps between checkpoints a killed run resumes from exactly (a multiple of "
        "--eval-every; 0: none)",
    )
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
    parser.add_argument(
        "--baseline",
        choices=list(BENCH_METHODS),
        help="method the paired differences and rliable's probabilities of improvement are taken against "
        "(default: TwinQMIX when run, else the first method)",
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
    if args.checkpoint_every < 0:
        parser.error(f"--checkpoint-every must be 0 or more, got {args.checkpoint_every}")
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
    try:
        specs = [
            RunSpec(
                task,
                method,
                seed,
                budgets[task],
                args.eval_every or max(1, budgets[task] // 20),
                args.eval_episodes,
                str(out_dir),
                args.checkpoint_every,
            )
            for task in args.tasks
            for seed in args.seeds
            for method in args.methods
        ]
    except ValueError as error:
        parser.error(str(error))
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

    if not write_reports(out_dir, args.tasks, args.methods, args.seeds, baseline=args.baseline):
        return 1
    for spec, message in failures:
        print(f"FAILED: {spec.label}: {message}", file=sys.stderr)
    return 1 if failures else 0


def _main_with_storage(args: argparse.Namespace, specs: Sequence[RunSpec], command: str, out_dir: Path) -> int:
    """``main`` with ``--storage``: run this machine's workers of the shared grid, then report from the storage."""
    try:
        from sb3_emix.zoo.tune import TuneError
        from sb3_emix.zoo.tune.storage import shown_url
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
    if not write_reports(out_dir, args.tasks, args.methods, args.seeds, commands, args.baseline):
        return 1
    for cell, message in failures:
        print(f"FAILED: {cell}: {message}", file=sys.stderr)
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
