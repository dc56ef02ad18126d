"""One training run: its env, model and evaluation env, and the ``summary.json`` that records it.

:func:`build_run` is what ``sb3-emix train``, ``sb3-emix tune``'s trials and the learning
benchmark all build a run with; :class:`RunSummary` is the one schema of ``summary.json``, written
by ``train`` and by each tune trial and read by ``sb3-emix compare``.
"""

from __future__ import annotations

import csv
import dataclasses
import inspect
import io
import json
import shutil
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback, EvalCallback, ProgressBarCallback, tqdm
from stable_baselines3.common.vec_env import VecEnv

from sb3_emix.emix import EMIX
from sb3_emix.envs.mpe import mpe2_module_name
from sb3_emix.utils import atomic_save
from sb3_emix.zoo.presets import build_team_env, jsonable

SUMMARY_FILE = "summary.json"
# EMIX arguments that only build the team env around a ParallelEnv: run settings, reported apart.
ENV_SETTINGS = ("n_envs", "num_cpus", "black_death", "reward_aggregation")


class Run(NamedTuple):
    """
    What :func:`build_run` builds.

    :param model: the model, on ``train_env``
    :param train_env: the team VecEnv it trains on
    :param eval_env: a separate team VecEnv for greedy evaluations, so that they neither disturb
        nor depend on the training episodes
    """

    model: EMIX
    train_env: VecEnv
    eval_env: VecEnv


def build_run(
    env: str,
    env_kwargs: dict[str, Any],
    team_kwargs: dict[str, Any],
    model_kwargs: dict[str, Any],
    seed: int,
    device: str = "cpu",
    n_envs: int | None = None,
    num_cpus: int = 0,
    verbose: int = 0,
) -> Run:
    """
    The model and both envs of a run.

    :param env: a preset name or ``"module:callable"`` env spec
    :param env_kwargs: the env's keyword arguments (merged over a preset's)
    :param team_kwargs: team settings (``make_team_vec_env``'s keyword arguments)
    :param model_kwargs: :class:`~sb3_emix.EMIX` keyword arguments (``overlap_learning`` among them)
    :param seed: seed of the model and the training env
    :param device: torch device
    :param n_envs: env copies of the training env (``None``: the preset's, else 1); the
        evaluation env has the preset's (1 for a ParallelEnv)
    :param num_cpus: worker processes for the training env's copies
    :param verbose: EMIX's verbosity
    :return: the run
    """
    train_env = build_team_env(env, env_kwargs, n_envs, num_cpus, team_kwargs)
    eval_env = build_team_env(env, env_kwargs, None, 0, team_kwargs)
    try:
        model = EMIX("MlpPolicy", train_env, seed=seed, device=device, verbose=verbose, **model_kwargs)
    except BaseException:
        train_env.close()
        eval_env.close()
        raise
    return Run(model, train_env, eval_env)


def model_settings(model_kwargs: dict[str, Any]) -> dict[str, Any]:
    """
    Every model setting of :class:`~sb3_emix.EMIX` a run uses: its defaults, overridden by
    ``model_kwargs``. The env settings (:data:`ENV_SETTINGS`) are the team env's, reported apart.

    :param model_kwargs: the keyword arguments given to ``EMIX``
    :return: one value per ``EMIX`` argument (not ``policy``/``env`` nor the env settings)
    """
    parameters = inspect.signature(EMIX.__init__).parameters
    settings = {
        name: parameter.default
        for name, parameter in parameters.items()
        if parameter.default is not inspect.Parameter.empty and not name.startswith("_") and name not in ENV_SETTINGS
    }
    return {**settings, **model_kwargs}


def env_module(spec: str) -> str:
    """
    The module that builds the env of ``spec``: for an mpe2 task named without its version, the
    versioned module the installed mpe2 has (e.g. ``"mpe2.simple_spread_v4"``).

    :param spec: the ``"module:callable"`` env spec
    :return: the module's name
    """
    if spec == "sb3_emix.envs:simple_spread":
        return mpe2_module_name("simple_spread")
    return spec.partition(":")[0]


@dataclass
class RunSummary:
    """
    ``summary.json`` of a run folder: what ran, how, and its greedy evaluations before and after.

    :param method: the paper's name for the settings (:func:`~sb3_emix.zoo.presets.method_name`)
    :param preset: the preset's name (``None`` for ``--env`` alone)
    :param env: the env spec
    :param timesteps: joint env steps trained (the budget)
    :param seed: seed of the model and the training env
    :param trained_return_mean: greedy team return after training
    :param trained_return_std: its standard deviation
    :param n_updates: gradient steps taken
    :param replay_ratio: real transitions sampled for gradient steps per joint env step collected
        (:attr:`~sb3_emix.EMIX.replay_ratio`; ``None`` in summaries written before it was recorded)
    :param untrained_return_mean: greedy team return before training (``None`` where not
        evaluated, as in tune's trials)
    :param untrained_return_std: its standard deviation
    :param untrained_win_rate: fraction of greedy episodes won before training (``None`` where
        the env reports no wins)
    :param trained_win_rate: the same after training
    :param wall_time_s: seconds the run took
    :param settings_source: where the settings came from (``"preset NAME"``, ...)
    :param env_module: the module that builds the env
    :param overlap_learning: whether the gradient steps ran in a learner process
    :param gif: the recorded episode's file name, or ``None``
    :param command: the command line that trained it, for people who want to repeat it
    :param settings: every setting of the run (env, model, evaluation)
    """

    method: str
    preset: str | None
    env: str
    timesteps: int
    seed: int
    trained_return_mean: float
    trained_return_std: float
    n_updates: int
    replay_ratio: float | None = None
    untrained_return_mean: float | None = None
    untrained_return_std: float | None = None
    untrained_win_rate: float | None = None
    trained_win_rate: float | None = None
    wall_time_s: float | None = None
    settings_source: str = ""
    env_module: str = ""
    overlap_learning: bool = False
    gif: str | None = None
    command: str | None = None
    settings: dict[str, Any] = field(default_factory=dict)

    @property
    def task(self) -> str:
        """The preset's name, else the env spec: what ``compare`` groups by."""
        return self.preset or self.env

    def write(self, folder: str | Path) -> Path:
        """
        Write ``summary.json`` into ``folder``, atomically.

        :param folder: the run folder
        :return: the file written
        """
        text = json.dumps(jsonable(dataclasses.asdict(self)), indent=2) + "\n"
        return atomic_save(Path(folder) / SUMMARY_FILE, lambda file: file.write(text.encode()), "json")

    @classmethod
    def read(cls, folder: str | Path) -> RunSummary:
        """
        The summary of a run folder, with one-line errors for a folder that is not a run.

        :param folder: the run folder
        :return: the summary
        :raises ValueError: no ``summary.json``, or one of another shape
        """
        path = Path(folder) / SUMMARY_FILE
        try:
            data = json.loads(path.read_text())
        except FileNotFoundError:
            raise ValueError(f"{folder} is not a run folder of sb3-emix train: it has no {SUMMARY_FILE}") from None
        except (OSError, json.JSONDecodeError) as error:
            raise ValueError(f"{path} cannot be read ({error})") from None
        names = {f.name for f in dataclasses.fields(cls)}
        required = {
            f.name
            for f in dataclasses.fields(cls)
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
        }
        if not isinstance(data, dict) or required - set(data):
            missing = sorted(required - set(data)) if isinstance(data, dict) else sorted(required)
            raise ValueError(f"{path} is not a summary of sb3-emix train (missing {', '.join(missing)})")
        return cls(**{k: v for k, v in data.items() if k in names})


# The files a run folder holds besides summary.json, removed by --overwrite with the old GIFs.
REPLAY_BUFFER_FILE = "replay_buffer.pkl"
# Written into a run folder whose training failed (what failed), so it does not pass for a run.
FAILED_FILE = "FAILED.txt"
# The untrained evaluation, kept from the start so that a resumed run reports it.
UNTRAINED_FILE = "untrained.json"
RUN_FILES = (
    FAILED_FILE,
    UNTRAINED_FILE,
    "model.zip",
    REPLAY_BUFFER_FILE,
    "progress.csv",
    "evaluations.npz",
    "learning_curve.png",
)
# What --wandb-project writes into the run folder: W&B's run and the TensorBoard events it syncs.
RUN_LOG_FOLDERS = ("wandb", "tensorboard")


def is_run_folder(folder: Path) -> bool:
    """
    Whether ``folder`` holds a run of ``sb3-emix train`` (finished, or checkpointed).

    :param folder: the folder
    :return: the answer
    """
    return (folder / SUMMARY_FILE).exists() or (folder / "model.zip").exists()


def run_paths(folder: Path) -> list[Path]:
    """
    The files and folders of the run in ``folder``: its files, the GIFs of its episodes and its
    W&B and TensorBoard logs.

    :param folder: a run folder
    :return: those that exist
    """
    names = (*RUN_FILES, SUMMARY_FILE, *RUN_LOG_FOLDERS)
    return [folder / name for name in names if (folder / name).exists()] + sorted(folder.glob("policy_episode*"))


def clear_run_folder(folder: Path) -> None:
    """
    Remove a run's files from ``folder`` (:func:`run_paths`).

    :param folder: a run folder
    """
    for path in run_paths(folder):
        if path.is_dir():
            shutil.rmtree(path, ignore_errors=True)
        else:
            path.unlink(missing_ok=True)


class ReplacedRun:
    """
    ``--overwrite``'s promise: the earlier run is set aside beside its folder (``.<name>.replaced``)
    until the new run has written its first checkpoint, and put back if the new run ends before.
    """

    def __init__(self) -> None:
        self.folder: Path | None = None
        self.aside: Path | None = None

    def set_aside(self, folder: Path) -> None:
        """
        Move the run in ``folder`` aside.

        :param folder: the run folder
        """
        self.folder, self.aside = folder, folder.with_name(f".{folder.name}.replaced")
        shutil.rmtree(self.aside, ignore_errors=True)
        self.aside.mkdir()
        for path in run_paths(folder):
            path.rename(self.aside / path.name)

    def discard(self) -> None:
        """Remove the earlier run: the new one has a checkpoint."""
        if self.aside is not None:
            shutil.rmtree(self.aside, ignore_errors=True)
            self.aside = None

    def restore(self) -> None:
        """Put the earlier run back in place of what the new one wrote (nothing set aside: nothing to do)."""
        if self.aside is None or self.folder is None:
            return
        clear_run_folder(self.folder)
        for path in self.aside.iterdir():
            path.rename(self.folder / path.name)
        self.aside.rmdir()
        self.aside = None


def save_run(model: EMIX, folder: Path, keep_replay_buffer: bool = True, replaced: ReplacedRun | None = None) -> None:
    """
    Save the model and its replay buffer into the run folder (atomically), so that
    ``sb3-emix train --resume`` continues a run that was stopped or killed; then the run
    ``--overwrite`` set aside goes, as this one now has a checkpoint.

    :param model: the model, between two ``learn`` calls and restarted (:meth:`EMIX.restart_episodes`)
    :param folder: the run folder
    :param keep_replay_buffer: also save the replay buffer (``--resume`` is then exact)
    :param replaced: the run ``--overwrite`` set aside
    """
    model.save(folder / "model.zip")
    if keep_replay_buffer:
        model.save_replay_buffer(folder / REPLAY_BUFFER_FILE)
    if replaced is not None:
        replaced.discard()


class StopAtTimesteps(BaseCallback):
    """
    Stop ``learn`` at the step that reaches ``timesteps`` joint steps: a rollout counted in
    episodes would otherwise run past the end of a run's segment.

    :param timesteps: the step count to stop at
    """

    def __init__(self, timesteps: int) -> None:
        super().__init__()
        self.timesteps = timesteps

    def _on_step(self) -> bool:
        return self.num_timesteps < self.timesteps


class RunProgressBar(ProgressBarCallback):
    """
    SB3's progress bar, over a run of several ``learn`` calls: one bar from the step the run
    starts at to its budget, closed by :meth:`~RunProgressBar.close`.

    :param start: the step the run starts at (a resumed run's checkpoint)
    :param total: the run's budget in joint steps
    """

    def __init__(self, start: int, total: int) -> None:
        super().__init__()
        self.start, self.total = start, total
        self.pbar = None

    def _on_training_start(self) -> None:
        if self.pbar is None:
            with warnings.catch_warnings():
                # SB3's progress bar is tqdm.rich, which warns on every run that it is experimental.
                warnings.filterwarnings("ignore", message="rich is experimental")
                self.pbar = tqdm(total=self.total, initial=self.start)

    def _on_training_end(self) -> None:
        self.pbar.refresh()

    def close(self) -> None:
        """Close the bar: SB3 closes it only at a normal end, and an open one prints a traceback at exit."""
        if self.pbar is not None:
            self.pbar.close()
            self.pbar = None


class TimedEvalCallback(EvalCallback):
    """
    SB3's ``EvalCallback`` that also keeps, as ``elapsed_s`` in ``evaluations.npz``, the seconds
    of training (since it first saw ``learn`` begin, earlier evaluations included) at which each
    evaluation started: marl-eval's ``elapsed_time`` (:mod:`sb3_emix.zoo.marl_eval`). With ``seed``,
    every evaluation plays the same episodes, whatever the evaluations before it played.

    :param args: ``EvalCallback``'s arguments
    :param seed: the eval env's seed before each evaluation (``None``: it goes on unseeded)
    :param kwargs: its keyword arguments
    """

    def __init__(self, *args: Any, seed: int | None = None, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.seed = seed
        self.evaluations_elapsed: list[float] = []
        self._clock_start: int | None = None

    def _on_training_start(self) -> None:
        if self._clock_start is None:
            self._clock_start = time.time_ns()

    def _on_step(self) -> bool:
        n_evaluations = len(self.evaluations_timesteps)
        started = time.time_ns()
        if self.seed is not None and self.eval_freq > 0 and self.n_calls % self.eval_freq == 0:
            self.eval_env.seed(self.seed)
        keep_going = super()._on_step()
        if self.log_path is not None and len(self.evaluations_timesteps) > n_evaluations:
            self.evaluations_elapsed.append((started - self._clock_start) / 1e9)
            path = f"{self.log_path}.npz"  # np.savez's name for EvalCallback's log_path
            with np.load(path) as written:
                arrays = dict(written)
            np.savez(path, **arrays, elapsed_s=np.array(self.evaluations_elapsed))
        return keep_going


def merge_progress(old_csv: str | None, path: Path) -> None:
    """
    Put the rows of a resumed run's earlier ``progress.csv`` before the new ones (SB3's logger
    starts the file afresh), with the columns of both.

    :param old_csv: the earlier file's text (``None``: nothing to merge)
    :param path: the new ``progress.csv``
    """
    if not old_csv:
        return
    old = list(csv.DictReader(io.StringIO(old_csv)))
    with path.open(newline="") as file:
        new = list(csv.DictReader(file))
    columns = list(dict.fromkeys([k for row in old + new for k in row]))
    with path.open("w", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=columns)
        writer.writeheader()
        writer.writerows(old + new)


def merge_evaluations(old: dict[str, np.ndarray] | None, path: Path) -> None:
    """
    Put a resumed run's earlier evaluations before the new ones in ``evaluations.npz``.

    :param old: the earlier file's arrays (``None``: nothing to merge)
    :param path: the new ``evaluations.npz``
    """
    if not old:
        return
    if not path.exists():  # no evaluation since the resume
        np.savez(path, **old)
        return
    new = dict(np.load(path))
    if "elapsed_s" in new:
        if "elapsed_s" in old and old["elapsed_s"].size:
            # The resumed run goes on from the checkpoint of the earlier one's last evaluation.
            new["elapsed_s"] = new["elapsed_s"] + old["elapsed_s"][-1]
        else:
            del new["elapsed_s"]  # the earlier evaluations' times are unknown
    merged = {k: np.concatenate([old[k], new[k]]) for k in new if k in old and old[k].size and new[k].size}
    np.savez(path, **{**new, **merged})
