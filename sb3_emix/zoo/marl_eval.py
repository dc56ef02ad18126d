"""Evaluations in marl-eval's JSON, the raw-data format of InstaDeep's marl-eval (Gorsane et al.
2022, https://github.com/instadeepai/marl-eval), which BenchMARL, Mava and JaxMARL write.

One file holds ``environment -> task -> algorithm -> seed_<seed> -> step_<k>``, where ``step_<k>``
is the k-th evaluation of the run (from 0, in the order of training) with ``step_count`` (joint
env steps), ``elapsed_time`` (seconds) and one list per metric, and ``absolute_metrics`` holds the
run's final evaluation. The metrics are ``return`` (the greedy team return: one value per episode
where the source keeps them, else a one-element list with the evaluation's mean) and, where the
env reports wins (SMAX), ``win_rate`` (a one-element list: the fraction of the episodes won, as
marl-eval's README writes win rates). Used by ``sb3-emix compare --marl-eval`` on run folders and
by ``benchmarks/learning_report.py --marl-eval`` on the learning benchmark's rows; marl-eval itself
is not needed to write the file.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from sb3_emix.utils import atomic_save
from sb3_emix.zoo.run import RunSummary

ABSOLUTE_METRICS = "absolute_metrics"
# What run_from_folder's values are, for the line that says where the file was written.
RUN_FOLDER_VALUES = (
    "steps: each episode's return of EvalCallback's evaluations; absolute_metrics: the final greedy "
    "evaluation's mean return, one value"
)


class MarlEvalStep(NamedTuple):
    """
    One greedy evaluation of a run.

    :param step_count: joint env steps trained when it was taken
    :param returns: the greedy team return of each episode, or one value, their mean, where the
        source keeps no more
    :param win_rate: the fraction of its episodes won (``None``: the env reports no wins)
    :param elapsed_time: seconds of training when it was taken (``None``: not recorded)
    """

    step_count: int
    returns: Sequence[float]
    win_rate: float | None = None
    elapsed_time: float | None = None


class MarlEvalRun(NamedTuple):
    """
    One run (a seed of an algorithm on a task) and its evaluations.

    :param environment: the environment family (``"mpe"``, ``"smax"``, ...; :func:`environment_name`)
    :param task: the task (a preset's name, else the env spec)
    :param algorithm: the method (commas, which marl-eval refuses in names, become semicolons)
    :param seed: the run's seed
    :param steps: its evaluations during training, in the order they were taken
    :param final: its final evaluation, marl-eval's ``absolute_metrics``
    """

    environment: str
    task: str
    algorithm: str
    seed: int
    steps: Sequence[MarlEvalStep]
    final: MarlEvalStep


def environment_name(env_spec: str) -> str:
    """
    The environment family of an env spec: for the package's envs, the module that defines them
    (``"sb3_emix.envs:simple_spread"`` -> ``"mpe"``, ``"sb3_emix.envs:smax"`` -> ``"smax"``), else
    the spec's module (``"mymodule:make_env"`` -> ``"mymodule"``).

    :param env_spec: the ``"module:callable"`` env spec
    :return: the name
    """
    module, _, name = env_spec.partition(":")
    if module == "sb3_emix.envs":
        from sb3_emix import envs

        builder = getattr(envs, name, None)
        if builder is not None:
            return builder.__module__.rsplit(".", 1)[-1]
    return module


def _metrics(step: MarlEvalStep) -> dict[str, list[float]]:
    metrics = {"return": [float(r) for r in step.returns]}
    if step.win_rate is not None:
        metrics["win_rate"] = [float(step.win_rate)]
    return metrics


def marl_eval_data(runs: Iterable[MarlEvalRun]) -> dict[str, Any]:
    """
    The nested dict of marl-eval's raw-data JSON.

    :param runs: the runs
    :return: ``{environment: {task: {algorithm: {"seed_<seed>": {"step_<k>": ..., "absolute_metrics": ...}}}}}``
    :raises ValueError: two runs with the same environment, task, algorithm and seed
    """
    data: dict[str, Any] = {}
    for run in runs:
        algorithm = run.algorithm.replace(",", ";")
        seeds = data.setdefault(run.environment, {}).setdefault(run.task, {}).setdefault(algorithm, {})
        seed = f"seed_{run.seed}"
        if seed in seeds:
            raise ValueError(f"two runs of {algorithm} on {run.task} with seed {run.seed}: export one of them")
        record: dict[str, Any] = {}
        for k, step in enumerate(sorted(run.steps, key=lambda s: s.step_count)):
            record[f"step_{k}"] = {"step_count": int(step.step_count)}
            if step.elapsed_time is not None:
                record[f"step_{k}"]["elapsed_time"] = float(step.elapsed_time)
            record[f"step_{k}"].update(_metrics(step))
        record[ABSOLUTE_METRICS] = _metrics(run.final)
        seeds[seed] = record
    return data


def write_marl_eval(runs: Iterable[MarlEvalRun], path: str | Path) -> Path:
    """
    Write the runs as marl-eval's raw-data JSON, atomically.

    :param runs: the runs
    :param path: the JSON file
    :return: the path written
    """
    text = json.dumps(marl_eval_data(runs), indent=2) + "\n"
    return atomic_save(Path(path), lambda file: file.write(text.encode()), "json")


def run_from_folder(folder: str | Path) -> MarlEvalRun:
    """
    A run folder of ``sb3-emix train`` (or a tune trial's) as a marl-eval run: its steps are
    ``EvalCallback``'s evaluations in ``evaluations.npz`` (each episode's return; the win rate
    from ``successes``; ``elapsed_time`` from ``elapsed_s`` where the folder records it), its
    ``absolute_metrics`` the final greedy evaluation of ``summary.json`` (its mean return, one
    value, and its win rate).

    :param folder: the run folder
    :return: the run
    :raises ValueError: the folder is not a run, or has no ``evaluations.npz``
    """
    summary = RunSummary.read(folder)
    path = Path(folder) / "evaluations.npz"
    if not path.exists():
        raise ValueError(f"{folder} has no evaluations.npz (EvalCallback's): nothing to export for marl-eval")
    with np.load(path) as npz:
        data = dict(npz)
    successes = data.get("successes")
    if successes is not None and successes.size == 0:
        successes = None
    elapsed = data.get("elapsed_s")
    if elapsed is not None and len(elapsed) != len(data["timesteps"]):
        elapsed = None  # a run resumed from a folder that did not record the times: they are unknown
    steps = [
        MarlEvalStep(
            step_count=int(step),
            returns=data["results"][k].tolist(),
            win_rate=None if successes is None else float(np.mean(successes[k])),
            elapsed_time=None if elapsed is None else float(elapsed[k]),
        )
        for k, step in enumerate(data["timesteps"])
    ]
    final = MarlEvalStep(summary.timesteps, [summary.trained_return_mean], summary.trained_win_rate)
    return MarlEvalRun(environment_name(summary.env), summary.task, summary.method, summary.seed, steps, final)
