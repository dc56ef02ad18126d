"""One run of the learning benchmark (a task, a method, a seed) and running many: the CSVs they write.

The column meanings are in ``learning.py``'s docstring; ``learning.py`` is the command line.
"""

from __future__ import annotations

import csv
import json
import math
import multiprocessing
import shutil
import signal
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

from sb3_emix import EMIX
from sb3_emix.evaluation import evaluate_team
from sb3_emix.surprise import SURPRISE_UPDATES
from sb3_emix.utils import atomic_save
from sb3_emix.zoo.presets import METHODS, get_preset
from sb3_emix.zoo.run import build_run

DEFAULT_TASKS = ("simple_spread", "lbf-8x8-2p-2f-coop", "rware-tiny-2ag")
DEFAULT_OUT = "benchmarks/results/learning"
CSV_FIELDS = (
    "task",
    "method",
    "seed",
    "timesteps",
    "eval_return_mean",
    "eval_return_std",
    "eval_win_rate",
    "energy_ratio",
    "surprise_to_reward",
    "head_gap",
    "oldest_head_min",
    "replay_ratio",
    "wall_time_s",
)
# The surprise term's train/ diagnostics (docs/metrics.md), averaged between evaluations.
DIAGNOSTICS = ("energy_ratio", "surprise_to_reward")
# Every train/ metric a row keeps: the diagnostics and the Maxmin heads' (docs/metrics.md).
TRAIN_METRICS = (*DIAGNOSTICS, "head_gap", "oldest_head_min")
# The probe's rounds: 64 collected episodes each; epsilon over 100k steps (about 3,900 gradient
# steps of QMIX-moresteps on smax-3m, JaxMARL's count).
SMAX_PROBE_CADENCE = {"train_freq": (64, "episode"), "exploration_steps": 100_000}
# The paper's methods, EMIX under each reading of its surprise term (docs/algorithm.md), and overlap_learning.
BENCH_METHODS: dict[str, dict[str, Any]] = {
    **METHODS,
    **{f"EMIX-{reading}": {**METHODS["EMIX"], "surprise_update": reading} for reading in SURPRISE_UPDATES},
    # The paper's beta study (0.001, 0.01, 0.1 with two target mixers; 0.01 is EMIX itself).
    **{f"EMIX-beta{beta:g}": {**METHODS["EMIX"], "beta": beta} for beta in (0.001, 0.01, 0.1)},
    # The SMAX cadence probe (results/smax_cadence/PLAN.md): two ways to the anchors' replay ratio
    # (about 18 real sampled transitions per env step): more gradient steps, or bigger batches.
    "QMIX-moresteps": {**METHODS["QMIX"], **SMAX_PROBE_CADENCE, "gradient_steps": 36, "batch_size": 32},
    "QMIX-bigbatch": {**METHODS["QMIX"], **SMAX_PROBE_CADENCE, "gradient_steps": 4, "batch_size": 288},
    # The learning-parity check of overlap_learning (docs/results.md): the same methods, steps overlapped.
    **{f"{name}-overlap": {**METHODS[name], "overlap_learning": True} for name in ("EMIX", "QMIX")},
}
# Evaluation episodes come from seeds of their own, apart from the training env's.
EVAL_SEED_OFFSET = 10_000


@dataclass(frozen=True)
class RunSpec:
    """
    One benchmark run: a method trained on a task with a seed.

    :param task: preset name (:data:`sb3_emix.zoo.presets.PRESETS`)
    :param method: key of :data:`BENCH_METHODS`
    :param seed: random seed of the model and the training env
    :param timesteps: joint env steps to train for
    :param eval_every: joint env steps between greedy evaluations
    :param eval_episodes: episodes per greedy evaluation
    :param out_dir: the benchmark's output folder
    :param checkpoint_every: joint env steps between checkpoints (model, replay buffer, rows so
        far) from which a killed run resumes exactly; 0 for none. A multiple of ``eval_every``.
    """

    task: str
    method: str
    seed: int
    timesteps: int
    eval_every: int
    eval_episodes: int
    out_dir: str
    checkpoint_every: int = 0

    def __post_init__(self) -> None:
        if self.checkpoint_every and self.checkpoint_every % self.eval_every:
            raise ValueError(
                f"checkpoint_every ({self.checkpoint_every}) must be a multiple of eval_every ({self.eval_every})"
            )

    @property
    def csv_path(self) -> Path:
        """The run's CSV once it is complete."""
        return run_csv_path(Path(self.out_dir), self.task, self.method, self.seed)

    @property
    def checkpoint_dir(self) -> Path:
        """The folder of the run's latest checkpoint, removed when the run is complete."""
        return Path(self.out_dir) / "checkpoints" / self.task / f"{self.method}_seed{self.seed}"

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
    :param total_timesteps: where to stop: training stops exactly there (episodes end at
        different times, and an exact budget keeps every seed's curve on the same grid)
    :param on_row: called after every evaluation with ``timesteps``, ``eval_return_mean``,
        ``eval_return_std``, ``eval_win_rate`` (NaN without wins), the :data:`TRAIN_METRICS`
        (NaN when no gradient step recorded one) and ``replay_ratio`` (:attr:`EMIX.replay_ratio`)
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
        self._diagnostics: dict[str, list[float]] = {key: [] for key in TRAIN_METRICS}
        self._seen_updates = 0
        self._next_eval = 0

    def _read_energy(self) -> None:
        # EMIX.train records train/<diagnostic> (the mean over its gradient steps) in the
        # logger; the update counter tells a fresh value from one already read. learn() is
        # called with log_interval=None so the logger is never dumped, which would clear it.
        n_updates = self.model.n_updates
        if n_updates > self._seen_updates:
            for key, values in self._diagnostics.items():
                value = self.model.logger.name_to_value.pop(f"train/{key}", None)
                if value is not None:
                    values.append(float(value))
        self._seen_updates = n_updates

    def _schedule_next(self) -> None:
        self._next_eval = (self.num_timesteps // self.eval_every + 1) * self.eval_every

    def _evaluate(self) -> None:
        self._read_energy()
        result = evaluate_team(self.model, self.eval_env, self.n_eval_episodes, self.eval_seed)
        diagnostics = {key: float(np.mean(values)) if values else math.nan for key, values in self._diagnostics.items()}
        self._diagnostics = {key: [] for key in TRAIN_METRICS}
        self.on_row(
            {
                "timesteps": self.num_timesteps,
                "eval_return_mean": result.return_mean,
                "eval_return_std": result.return_std,
                "eval_win_rate": math.nan if result.win_rate is None else result.win_rate,
                **diagnostics,
                "replay_ratio": self.model.replay_ratio,
            }
        )
        self._schedule_next()

    def _on_training_start(self) -> None:
        if self.num_timesteps == 0:
            self._evaluate()  # the untrained policy, at step 0
        else:
            self._seen_updates = self.model.n_updates  # a resumed segment: nothing new yet
            self._schedule_next()

    def _on_rollout_start(self) -> None:
        # A rollout starts right after the previous train(): the place to read its energy.
        self._read_energy()

    def _on_step(self) -> bool:
        done = self.num_timesteps >= self.total_timesteps
        if done or self.num_timesteps >= self._next_eval:
            self._evaluate()
        return not done


def format_cell(value: Any) -> Any:
    """
    A CSV cell: floats to 6 significant digits, NaN as empty.

    :param value: the value
    :return: what the CSV writer gets
    """
    if isinstance(value, float):
        return "" if math.isnan(value) else f"{value:.6g}"
    return value


def _save_checkpoint(model: EMIX, spec: RunSpec, rows: list[dict[str, Any]], wall_time: float) -> None:
    """
    Model and replay buffer into a folder of their own, then ``state.json`` naming it with the
    rows so far, then the older folders go: a kill at any point leaves one whole checkpoint.
    """
    folder = spec.checkpoint_dir
    step = folder / f"step{model.num_timesteps}"
    step.mkdir(parents=True, exist_ok=True)
    model.save(step / "model.zip")
    model.save_replay_buffer(step / "replay_buffer.pkl")
    state = {"checkpoint": step.name, "timesteps": model.num_timesteps, "wall_time_s": wall_time, "rows": rows}
    atomic_save(folder / "state.json", lambda file: file.write(json.dumps(state).encode()), "json")
    for old in folder.glob("step*"):
        if old != step:
            shutil.rmtree(old)


def _segment_ends(spec: RunSpec) -> list[int]:
    if not spec.checkpoint_every:
        return [spec.timesteps]
    return [*range(spec.checkpoint_every, spec.timesteps, spec.checkpoint_every), spec.timesteps]


def run_one(spec: RunSpec) -> dict[str, Any]:
    """
    Train one method on one task and write its learning curve CSV (the worker of :func:`run_all`).

    With ``spec.checkpoint_every`` the run goes in segments of that many steps; after each, the
    episodes in progress end (:meth:`EMIX.restart_episodes`) and a checkpoint is saved, and a run
    that finds one resumes from it. Both ways compute the same.

    :param spec: the run
    :return: the final row of the run's CSV
    """
    # Tiny networks: one thread is fastest and lets --jobs runs share the cores without contention.
    th.set_num_threads(1)

    start = time.perf_counter()
    model, env, eval_env = build_run(
        spec.task, {}, get_preset(spec.task)["team_kwargs"], model_kwargs_for(spec.task, spec.method), spec.seed
    )
    state_path = spec.checkpoint_dir / "state.json"
    rows: list[dict[str, Any]] = []
    elapsed = 0.0
    if spec.checkpoint_every and state_path.exists():
        state = json.loads(state_path.read_text())
        saved = spec.checkpoint_dir / state["checkpoint"]
        model = EMIX.load(saved / "model.zip", env=env, device="cpu")
        model.load_replay_buffer(saved / "replay_buffer.pkl")
        rows, elapsed = state["rows"], state["wall_time_s"]
        print(f"  {spec.label}: resumed at {model.num_timesteps:,} steps", flush=True)

    def on_row(values: dict[str, Any]) -> None:
        # wall time counts from before the model was built: setup is part of a run's cost.
        values["wall_time_s"] = elapsed + time.perf_counter() - start
        row = {"task": spec.task, "method": spec.method, "seed": spec.seed, **values}
        rows.append(row)
        win = row["eval_win_rate"]
        print(
            f"  {spec.label}: {row['timesteps']:>9,} steps  greedy return {row['eval_return_mean']:9.3f}"
            + ("" if math.isnan(win) else f"  win rate {100 * win:5.1f}%")
            + f"  ({row['wall_time_s']:.0f} s)",
            flush=True,
        )

    if model.num_timesteps:
        model.restart_episodes()  # the env reset as the uninterrupted run's was at this step
    for end in _segment_ends(spec):
        if model.num_timesteps >= end:
            continue
        callback = LearningCurveCallback(
            eval_env, spec.eval_every, spec.eval_episodes, spec.seed + EVAL_SEED_OFFSET, end, on_row
        )
        model.learn(end - model.num_timesteps, callback=callback, log_interval=None, reset_num_timesteps=False)
        if spec.checkpoint_every and end < spec.timesteps:
            # The episodes in progress end here, resumed or not, so that both compute the same.
            model.restart_episodes()
            _save_checkpoint(model, spec, rows, elapsed + time.perf_counter() - start)
    model.env.close()
    eval_env.close()
    if rows[-1]["timesteps"] != spec.timesteps:
        raise RuntimeError(f"{spec.label} stopped at {rows[-1]['timesteps']} steps, not {spec.timesteps}")
    final_path = spec.csv_path
    final_path.parent.mkdir(parents=True, exist_ok=True)
    part_path = final_path.with_suffix(".csv.part")
    with part_path.open("w", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=CSV_FIELDS)
        writer.writeheader()
        writer.writerows({k: format_cell(v) for k, v in row.items()} for row in rows)
    part_path.replace(final_path)
    if spec.checkpoint_dir.exists():
        shutil.rmtree(spec.checkpoint_dir)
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
                    **{k: float(row[k]) if row.get(k) else math.nan for k in CSV_FIELDS[4:]},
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
