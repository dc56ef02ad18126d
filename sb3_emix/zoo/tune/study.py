"""Run a study: the trial objective, its evaluation callback, samplers, pruners and :func:`optimize`."""

from __future__ import annotations

import json
import os
import socket
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import optuna
from optuna.distributions import CategoricalDistribution
from optuna.trial import FrozenTrial, TrialState
from stable_baselines3.common.vec_env import VecEnv

from sb3_emix.emix import EMIX
from sb3_emix.zoo.presets import complete_preset, get_preset, jsonable, make_env, method_name
from sb3_emix.zoo.run import RunSummary, TimedEvalCallback, build_run, env_module
from sb3_emix.zoo.tune.report import write_reports
from sb3_emix.zoo.tune.space import (
    EMIX_DEFAULTS,
    SearchSpace,
    TuneError,
    make_search_space,
    search_space_to_jsonable,
    suggest,
    trial_model_kwargs,
)
from sb3_emix.zoo.tune.storage import DEFAULT_HEARTBEAT_INTERVAL, open_storage, quiet_experimental, shown_url

SAMPLERS = ("tpe", "random", "grid")
PRUNERS = ("median", "none")
# The RL Zoo's default is 10; 5 random trials before TPE (and before the pruner judges) leaves
# most of a small study (16 trials) to the model-based sampler.
N_STARTUP_TRIALS = 5
# Evaluation episodes come from seeds of their own, apart from the training env's (as in
# benchmarks/learning.py).
EVAL_SEED_OFFSET = 10_000
# Exceptions of a trial that fail that trial only (a setting EMIX rejects, a diverged run);
# anything else (a bug, Ctrl-C) ends the study.
TRIAL_ERRORS: tuple[type[Exception], ...] = (ValueError, RuntimeError, FloatingPointError)


class TrialEvalCallback(TimedEvalCallback):
    """
    Greedy evaluations every ``eval_freq`` steps, each reported to the Optuna trial; stops
    training when the pruner says so (the RL Zoo's ``TrialEvalCallback``). The evaluation env is
    reseeded before each evaluation, so every evaluation of every trial plays the same episodes
    and the values differ by the policy only.

    :param eval_env: a team VecEnv used for evaluations only
    :param trial: the trial to report to
    :param n_eval_episodes: episodes per evaluation
    :param eval_freq: callback calls (env steps, with one env copy) between evaluations
    :param eval_seed: seed of the evaluation env before every evaluation
    :param log_path: folder for ``evaluations.npz`` (``None``: none written)
    """

    def __init__(
        self,
        eval_env: VecEnv,
        trial: optuna.Trial,
        n_eval_episodes: int,
        eval_freq: int,
        eval_seed: int,
        log_path: str | None = None,
    ) -> None:
        super().__init__(
            eval_env,
            n_eval_episodes=n_eval_episodes,
            eval_freq=eval_freq,
            log_path=log_path,
            deterministic=True,
            verbose=0,
        )
        self.trial = trial
        self.eval_seed = eval_seed
        self.is_pruned = False
        self.n_reports = 0

    def _on_step(self) -> bool:
        if self.eval_freq > 0 and self.n_calls % self.eval_freq == 0:
            self.eval_env.seed(self.eval_seed)
            continue_training = super()._on_step()
            # Reported by joint env step (not evaluation index), so the pruner compares trials at
            # the same training time and the intermediate-values plot reads in steps.
            self.trial.report(self.last_mean_reward, self.num_timesteps)
            self.n_reports += 1
            if self.trial.should_prune():
                self.is_pruned = True
                return False
            return continue_training
        return True


class _StudyFull(Exception):
    """A trial that started after the study had its trials: it is not run."""


def counted_trials(study: optuna.Study, below: int | None = None) -> int:
    """
    Trials that count towards the study's ``n_trials``: complete, pruned or running (a failed
    one is retried or does not count).

    :param study: the study
    :param below: count only trials numbered below this
    :return: the count
    """
    states = (TrialState.COMPLETE, TrialState.PRUNED, TrialState.RUNNING)
    trials = study.get_trials(deepcopy=False, states=states)
    return sum(1 for t in trials if below is None or t.number < below)


class TrialRun(NamedTuple):
    """
    How every trial of a study runs.

    :param n_trials: trials the study should have in total
    :param timesteps: joint env steps per trial
    :param n_evaluations: greedy evaluations per trial
    :param eval_episodes: episodes per evaluation
    :param seed: seed of every trial's model and env
    :param device: torch device
    :param overlap_learning: each trial's ``EMIX(overlap_learning=...)``
    :param output: the study's folder, where each complete trial writes ``trials/<number>/summary.json``
    :param preset: the preset's name, for those summaries (``None``: an env without a preset)
    """

    n_trials: int
    timesteps: int
    n_evaluations: int
    eval_episodes: int
    seed: int
    device: str
    overlap_learning: bool = False
    output: str | None = None
    preset: str | None = None


class _Objective:
    """Train one trial's model and return its last greedy evaluation."""

    def __init__(self, preset: dict[str, Any], method: str, space: SearchSpace, run: TrialRun) -> None:
        self.preset, self.method, self.space, self.run = preset, method, space, run

    def __call__(self, trial: optuna.Trial) -> float:
        run = self.run
        # The trial numbers decide who runs when several workers start trials at once: the
        # first n_trials run, a later one ends at once (a failed trial does not count).
        if counted_trials(trial.study, below=trial.number) >= run.n_trials:
            trial.set_user_attr("not_run", f"the study had its {run.n_trials} trials when this one started")
            raise _StudyFull(f"trial {trial.number} not run: the study has its {run.n_trials} trials")
        params = {name: suggest(trial, name, d) for name, d in self.space.distributions.items()}
        params.update(self.space.fixed)
        model_kwargs = trial_model_kwargs(self.preset["model_kwargs"], self.method, params, run.timesteps)
        trial.set_user_attr("method", method_name({**EMIX_DEFAULTS, **model_kwargs}))
        trial.set_user_attr("host", f"{socket.gethostname()}:{os.getpid()}")
        trial.set_user_attr("overlap_learning", run.overlap_learning)
        preset = self.preset
        start = time.perf_counter()
        model, train_env, eval_env = build_run(
            preset["env"],
            preset["env_kwargs"],
            preset["team_kwargs"],
            {**model_kwargs, "overlap_learning": run.overlap_learning},
            run.seed,
            run.device,
        )
        try:
            # eval_freq counts callback calls, one per step of all the copies.
            eval_freq = max(1, run.timesteps // run.n_evaluations // train_env.num_envs)
            folder = None if run.output is None else str(Path(run.output) / "trials" / str(trial.number))
            seed = run.seed + EVAL_SEED_OFFSET
            callback = TrialEvalCallback(eval_env, trial, run.eval_episodes, eval_freq, seed, log_path=folder)
            model.learn(run.timesteps, callback=callback)
        finally:
            train_env.close()
            eval_env.close()
        if callback.is_pruned:
            raise optuna.TrialPruned()
        if not callback.n_reports:
            raise RuntimeError(f"no evaluation in {run.timesteps} steps: raise timesteps or n_evaluations")
        if run.output is not None:
            self._write_summary(trial, model, callback, model_kwargs, time.perf_counter() - start)
        return float(callback.last_mean_reward)

    def _write_summary(
        self, trial: optuna.Trial, model: EMIX, callback: TrialEvalCallback, model_kwargs: dict, wall_time: float
    ) -> None:
        """The trial's run summary, in ``<output>/trials/<number>/`` (``sb3-emix compare`` reads it)."""
        preset, run = self.preset, self.run
        wins = callback.evaluations_successes
        summary = RunSummary(
            method=trial.user_attrs["method"],
            preset=run.preset,
            env=preset["env"],
            timesteps=run.timesteps,
            seed=run.seed,
            trained_return_mean=float(callback.last_mean_reward),
            trained_return_std=float(np.std(callback.evaluations_results[-1])),
            n_updates=model.n_updates,
            replay_ratio=round(model.replay_ratio, 3),
            trained_win_rate=float(np.mean(wins[-1])) if wins and wins[-1] else None,
            wall_time_s=round(wall_time, 2),
            settings_source=f"tune trial {trial.number} of study {trial.study.study_name}",
            env_module=env_module(preset["env"]),
            overlap_learning=run.overlap_learning,
            settings=jsonable(
                {"env_kwargs": preset["env_kwargs"], "model_kwargs": model_kwargs, "params": trial.params}
            ),
        )
        summary.write(Path(run.output) / "trials" / str(trial.number))


class _StopAtNTrials:
    """After each trial, stop this worker once the study has its ``n_trials``."""

    def __init__(self, n_trials: int) -> None:
        self.n_trials = n_trials

    def __call__(self, study: optuna.Study, trial: FrozenTrial) -> None:
        if counted_trials(study) >= self.n_trials:
            study.stop()


def retry_dead_trials(study: optuna.Study, n_trials: int, heartbeat_interval: int) -> bool:
    """
    While the study is short of ``n_trials`` finished trials, wait until a retry is queued (a
    trial went stale: its worker died, it is failed and the storage queues a copy with the same
    parameters) or no trial can give one: none running, or each running trial shows a live
    worker (still running after a whole grace period without going stale: its worker beats, and
    finishes it).

    :param study: the study
    :param n_trials: trials the study should have
    :param heartbeat_interval: the storage's seconds between heartbeats (stale after two)
    :return: whether a retry is queued for this worker (or another) to run
    """
    deadline = time.monotonic() + 3 * heartbeat_interval + 1
    quiet = False
    while True:
        with quiet_experimental():
            optuna.storages.fail_stale_trials(study)
        # One read, so that a trial moving on between two reads is not missed by both. A retry
        # queued by another worker counts even with nothing running: that worker has failed the
        # stale trial, and queues its copy just after (a moment with neither) or is about to run it.
        states = [t.state for t in study.get_trials(deepcopy=False)]
        if states.count(TrialState.COMPLETE) + states.count(TrialState.PRUNED) >= n_trials:
            return False
        if TrialState.WAITING in states:
            return True
        if TrialState.RUNNING not in states:
            # Between a stale trial's failure and its retry's queueing nothing runs or waits:
            # only a second look a poll later tells that moment from a study with nothing left.
            if quiet:
                return False
            quiet = True
        elif time.monotonic() > deadline:
            return False
        else:
            quiet = False
        time.sleep(min(1.0, heartbeat_interval / 2))


def _make_sampler(name: str, space: SearchSpace, seed: int) -> optuna.samplers.BaseSampler:
    # Workers that start together must not propose the same settings: each mixes its process and
    # host into the seed (a trial's training is seeded by the study's seed all the same).
    sampler_seed = int(np.random.SeedSequence([seed, os.getpid(), *socket.gethostname().encode()]).generate_state(1)[0])
    if name == "tpe":
        # constant_liar: running trials count as bad guesses, so parallel workers spread out.
        with quiet_experimental():
            return optuna.samplers.TPESampler(n_startup_trials=N_STARTUP_TRIALS, seed=sampler_seed, constant_liar=True)
    if name == "random":
        return optuna.samplers.RandomSampler(seed=sampler_seed)
    if name == "grid":
        ranges = [k for k, d in space.distributions.items() if not isinstance(d, CategoricalDistribution)]
        if ranges:
            raise TuneError(
                f"--sampler grid needs every searched parameter as a list of choices; ranges: {', '.join(ranges)}"
            )
        return optuna.samplers.GridSampler({k: d.choices for k, d in space.distributions.items()}, seed=sampler_seed)
    raise TuneError(f"unknown sampler {name!r}; samplers: {', '.join(SAMPLERS)}")


def _make_pruner(name: str, timesteps: int) -> optuna.pruners.BasePruner:
    if name == "median":
        # As the RL Zoo: judge only after the first third of training, when returns mean something.
        return optuna.pruners.MedianPruner(n_startup_trials=N_STARTUP_TRIALS, n_warmup_steps=timesteps // 3)
    if name == "none":
        return optuna.pruners.NopPruner()
    raise TuneError(f"unknown pruner {name!r}; pruners: {', '.join(PRUNERS)}")


def _check_study_settings(study: optuna.Study, settings: dict[str, Any]) -> None:
    # Workers of one study must train the same way, or their trials are not comparable (and
    # Optuna refuses a parameter whose distribution changed).
    stored = study.user_attrs.get("settings")
    if stored is None:
        study.set_user_attr("settings", settings)
        return
    differ = sorted(k for k in settings.keys() | stored.keys() if settings.get(k) != stored.get(k))
    if differ:
        details = "; ".join(f"{k}: study {stored.get(k)!r}, this run {settings.get(k)!r}" for k in differ)
        raise TuneError(
            f"study {study.study_name!r} was created with other settings ({details}); "
            "run it with its settings or choose another --study-name"
        )


def _resolve_preset(preset: str | Mapping[str, Any], preset_name: str | None) -> tuple[str, dict[str, Any], str | None]:
    """A study's preset (a name or a dict) as its task's name, the completed preset and the name trials record."""
    if isinstance(preset, str):
        try:
            return preset, get_preset(preset), preset_name or preset
        except KeyError as error:
            raise TuneError(error.args[0]) from error
    completed = complete_preset(dict(preset))
    return str(completed["env"]).rsplit(":", 1)[-1], completed, preset_name


def _study_settings(
    preset: dict[str, Any],
    method: str,
    space: SearchSpace,
    timesteps: int,
    n_evaluations: int,
    eval_episodes: int,
    seed: int,
) -> dict[str, Any]:
    """
    What every worker of a study must share, as the JSON stored with the study, once the
    preset's env has been built once (rather than fail every trial on it).
    """
    settings = {
        "env": preset["env"],
        "env_kwargs": preset["env_kwargs"],
        "team_kwargs": preset["team_kwargs"],
        "model_kwargs": preset["model_kwargs"],
        "method": method,
        "search_space": search_space_to_jsonable(space),
        "timesteps": timesteps,
        "n_evaluations": n_evaluations,
        "eval_episodes": eval_episodes,
        "seed": seed,
        "emix_defaults": EMIX_DEFAULTS,
    }
    try:
        settings = json.loads(json.dumps(jsonable(settings, strict=True)))
    except TypeError as error:
        raise TuneError(f"the preset's settings must be JSON values or classes to be stored: {error}") from error
    try:
        make_env(preset["env"], preset["env_kwargs"]).close()
    except (ImportError, AttributeError, TypeError, ValueError) as error:
        raise TuneError(f"cannot build env {preset['env']!r} with {preset['env_kwargs']}: {error}") from error
    return settings


def _run_trials(
    study: optuna.Study,
    objective: _Objective,
    n_jobs: int,
    timeout: float | None,
    heartbeat_interval: int,
    show_progress_bar: bool,
) -> None:
    """Run trials until the study has its ``n_trials`` (dead workers' trials retried) or ``timeout`` passes."""
    n_trials, start = objective.run.n_trials, time.perf_counter()
    # A trial of a worker that died before this one started is retried now, not after a trial.
    with quiet_experimental():
        optuna.storages.fail_stale_trials(study)
    while True:
        remaining = n_trials - counted_trials(study)
        left = None if timeout is None else timeout - (time.perf_counter() - start)
        if left is not None and left <= 0:
            return
        if remaining > 0:
            with quiet_experimental():
                study.optimize(
                    objective,
                    n_trials=remaining,
                    timeout=left,
                    n_jobs=n_jobs,
                    catch=(*TRIAL_ERRORS, _StudyFull),
                    callbacks=[_StopAtNTrials(n_trials)],
                    gc_after_trial=True,
                    show_progress_bar=show_progress_bar,
                )
        # A dead worker's trial counts as running until its heartbeat goes stale: wait for that,
        # then run the retry the storage queues (or leave it to a live worker that takes it first).
        if not retry_dead_trials(study, n_trials, heartbeat_interval):
            return


def optimize(
    preset: str | Mapping[str, Any] = "simple_spread",
    method: str = "EMIX",
    search_space: Mapping[str, Any] | str | os.PathLike | None = None,
    timesteps: int | None = None,
    n_trials: int = 16,
    n_jobs: int = 1,
    timeout: float | None = None,
    seed: int = 0,
    sampler: str = "tpe",
    pruner: str = "median",
    storage: str | None = None,
    study_name: str | None = None,
    output: str | os.PathLike | None = None,
    n_evaluations: int = 10,
    eval_episodes: int = 10,
    heartbeat_interval: int = DEFAULT_HEARTBEAT_INTERVAL,
    device: str = "cpu",
    overlap_learning: bool = False,
    show_progress_bar: bool = True,
    preset_name: str | None = None,
) -> optuna.Study:
    """
    Run (or resume, or join) an Optuna study of ``method`` on ``preset`` until it has
    ``n_trials`` trials, then write its reports (:func:`write_reports`) into ``output``.

    :param preset: a preset name or dict (at least ``{"env": "module:callable"}``): its settings not searched
    :param method: a method of :data:`~sb3_emix.zoo.presets.METHODS`: its settings and default search
        space (:data:`~sb3_emix.zoo.tune.space.SEARCH_SPACES`)
    :param search_space: entries laid over the default space, or a YAML/JSON file (:func:`make_search_space`)
    :param timesteps: joint env steps per trial (default: the preset's)
    :param n_trials: trials the study should have in all (complete, pruned or running), shared by its workers
    :param n_jobs: trials run at once in this process (threads, as ``Study.optimize``)
    :param timeout: stop starting trials after this many seconds (``None``: no limit)
    :param seed: seed of every trial's model and env (and of the sampler, mixed per worker)
    :param sampler: ``"tpe"`` (default), ``"random"`` or ``"grid"`` (only lists of choices)
    :param pruner: ``"median"`` (default) or ``"none"``
    :param storage: SQLAlchemy URL of the study's database (default: ``study.db`` in ``output``)
    :param study_name: the study's name in the storage (default ``<method>_<preset>``)
    :param output: folder for the reports (default ``runs/tune_<study_name>``)
    :param n_evaluations: greedy evaluations per trial, reported to the pruner; the last is its value
    :param eval_episodes: episodes per evaluation
    :param heartbeat_interval: seconds between heartbeats; a trial silent for twice this is retried
    :param device: torch device of the trials
    :param overlap_learning: trials learn in a learner process (the calling script must guard its entry point)
    :param show_progress_bar: show Optuna's progress bar of trials
    :param preset_name: the preset's name in the trials' ``summary.json`` (default: ``preset`` when a
        name), so that ``sb3-emix compare`` takes trials and trained runs of one preset for one task
    :return: the study
    """
    task, preset, preset_name = _resolve_preset(preset, preset_name)
    for name, value, least in (("n_trials", n_trials, 0), ("n_jobs", n_jobs, 1), ("n_evaluations", n_evaluations, 1)):
        if value < least:
            raise TuneError(f"{name} must be {'>= 0' if least == 0 else 'positive'}, got {value}")
    space = make_search_space(method, search_space)
    timesteps = timesteps or preset["timesteps"]
    study_name = study_name or f"{method}_{task}"
    out_dir = Path(output or f"runs/tune_{study_name}")
    if storage is None:
        out_dir.mkdir(parents=True, exist_ok=True)  # the default storage's file goes there
    url = storage or f"sqlite:///{(out_dir / 'study.db').resolve()}"
    settings = _study_settings(preset, method, space, timesteps, n_evaluations, eval_episodes, seed)
    start = time.perf_counter()
    study = optuna.create_study(
        storage=open_storage(url, heartbeat_interval),
        study_name=study_name,
        direction="maximize",
        sampler=_make_sampler(sampler, space, seed),
        pruner=_make_pruner(pruner, timesteps),
        load_if_exists=True,
    )
    _check_study_settings(study, settings)
    # Only now, as sb3-emix train does: a storage that cannot be reached leaves no empty folder.
    out_dir.mkdir(parents=True, exist_ok=True)
    run = TrialRun(
        n_trials, timesteps, n_evaluations, eval_episodes, seed, device, overlap_learning, str(out_dir), preset_name
    )
    _run_trials(study, _Objective(preset, method, space, run), n_jobs, timeout, heartbeat_interval, show_progress_bar)
    write_reports(study, out_dir, wall_time_s=time.perf_counter() - start, storage_url=shown_url(url))
    return study
