"""The learning benchmark's grid as a shared Optuna study: each cell a queued trial, each machine a worker."""

from __future__ import annotations

import csv
import json
import multiprocessing
import os
import socket
import traceback
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from learning_runs import CSV_FIELDS, RunSpec, run_csv_path, run_one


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

    from sb3_emix.zoo.tune import TuneError, open_storage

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

    from sb3_emix.zoo.tune.storage import quiet_experimental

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

    from sb3_emix.zoo.tune.storage import quiet_experimental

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
