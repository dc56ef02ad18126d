"""The commands of ``sb3-emix``: what each does once :mod:`sb3_emix.zoo.cli` has parsed its arguments."""

from __future__ import annotations

import argparse
import contextlib
import csv
import dataclasses
import importlib.util
import io
import json
import os
import re
import shlex
import sys
import time
import warnings
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType
from typing import Any, NamedTuple

import numpy as np
import torch as th
from stable_baselines3.common.logger import Logger, configure, make_output_format
from stable_baselines3.common.utils import get_device, get_latest_run_id

from sb3_emix.arguments import NoGradientStepWarning, no_gradient_step_message
from sb3_emix.emix import EMIX
from sb3_emix.evaluation import TeamEvaluation, evaluate_team
from sb3_emix.utils import atomic_save
from sb3_emix.vec_env import team_env_settings
from sb3_emix.zoo.compare import (
    check_two_runs_per_method,
    compare,
    comparison_table,
    plot_comparison,
    read_run_folders,
    scores_from_run_folders,
)
from sb3_emix.zoo.marl_eval import RUN_FOLDER_VALUES, run_from_folder, write_marl_eval
from sb3_emix.zoo.plotting import plot_learning_curve
from sb3_emix.zoo.presets import (
    DEFAULT_TIMESTEPS,
    METHODS,
    PRESETS,
    build_team_env,
    builds_copies,
    get_preset,
    jsonable,
    load_preset_file,
    make_env,
    method_name,
)
from sb3_emix.zoo.record import RecordError, record
from sb3_emix.zoo.run import (
    FAILED_FILE,
    REPLAY_BUFFER_FILE,
    SUMMARY_FILE,
    UNTRAINED_FILE,
    ReplacedRun,
    Run,
    RunProgressBar,
    RunSummary,
    StopAtTimesteps,
    TimedEvalCallback,
    build_run,
    env_module,
    is_run_folder,
    merge_evaluations,
    merge_progress,
    model_settings,
    save_run,
)

DEFAULT_PRESET = "simple_spread"


class CLIError(Exception):
    """A mistake in the command line (unknown preset, bad env spec, bad JSON): exit status 2."""


def _json_object(text: str) -> dict[str, Any]:
    try:
        value = json.loads(text)
    except json.JSONDecodeError as error:
        raise CLIError(f"--env-kwargs is not valid JSON ({error.msg} at char {error.pos}): {text!r}") from error
    if not isinstance(value, dict):
        raise CLIError(f"--env-kwargs must be a JSON object like '{{\"N\": 3}}', got {text!r}")
    return value


def _preset_name(args: argparse.Namespace) -> str | None:
    """
    The preset a command runs: ``--preset``, the ``--preset-file``'s name without its
    extension, :data:`DEFAULT_PRESET`, or ``None`` for ``--env`` alone.
    """
    if args.preset_file:
        return Path(args.preset_file).stem
    return args.preset or (None if args.env else DEFAULT_PRESET)


def _resolve_env(args: argparse.Namespace) -> tuple[dict[str, Any] | None, str, dict[str, Any]]:
    """
    Return the preset used (``None`` for ``--env`` without ``--preset``), the env spec and its
    kwargs from ``--preset``/``--preset-file``/``--env``/``--env-kwargs``.
    """
    if args.preset and args.preset_file:
        raise CLIError("give --preset or --preset-file, not both")
    name = _preset_name(args)
    try:
        if args.preset_file:
            preset = load_preset_file(args.preset_file)
        else:
            # A custom env gets EMIX's defaults, not the default preset's settings, made for its task.
            preset = get_preset(name) if name else None
    except KeyError as error:
        raise CLIError(error.args[0]) from error
    except ValueError as error:
        raise CLIError(str(error)) from error
    env_kwargs = _json_object(args.env_kwargs) if args.env_kwargs else {}
    if args.env:
        # A custom env brings its own kwargs: the preset's belong to the preset's env.
        return preset, args.env, env_kwargs
    return preset, preset["env"], {**preset["env_kwargs"], **env_kwargs}


@contextlib.contextmanager
def _env_errors(spec: str, env_kwargs: dict[str, Any], doing: str = "build env") -> Iterator[None]:
    """
    Building the env of ``spec`` (and, to train, the model): the user's mistakes (an import, a
    keyword, a value) become a :class:`CLIError` that says what could not be done.
    """
    try:
        yield
    except (ImportError, AttributeError, TypeError, ValueError) as error:
        raise CLIError(f"cannot {doing} {spec!r} with {env_kwargs}: {error}") from error


def _run_name(args: argparse.Namespace) -> str:
    if args.env:
        return re.sub(r"[^A-Za-z0-9]+", "_", args.env.rsplit(".", 1)[-1]).strip("_")
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", _preset_name(args) or DEFAULT_PRESET)


def _train_settings(args: argparse.Namespace, preset: dict[str, Any] | None) -> tuple[dict[str, Any], str]:
    """The model's keyword arguments (preset, then --method, then the flags) and their source, said in a line."""
    model_kwargs = dict(preset["model_kwargs"]) if preset else {}
    if args.method:
        model_kwargs.update(METHODS[args.method])
    overrides = {
        "beta": args.beta,
        "surprise_update": args.surprise_update,
        "n_target_mixers": args.n_target_mixers,
        "mixer": args.mixer,
        "learning_starts": args.learning_starts,
        "batch_size": args.batch_size,
    }
    overrides = {k: v for k, v in overrides.items() if v is not None}
    model_kwargs.update(overrides)
    if args.preset_file:
        source = f"preset file {args.preset_file}"
    else:
        source = f"preset {_preset_name(args)}" if preset else "EMIX defaults (no --preset)"
    method = f"; method {args.method}" if args.method else ""
    print(f"Settings: {source}{method}" + (f"; overrides {overrides}" if overrides else ""))
    return model_kwargs, source


def _run_folder(args: argparse.Namespace, method: str) -> Path:
    """The run folder, refused in one line where it holds an earlier run and neither flag says what to do."""
    label = re.sub(r"[^a-z0-9.]+", "_", method.lower()).strip("_")
    out_dir = Path(args.output or f"runs/{label}_{_run_name(args)}_seed{args.seed}")
    if out_dir.exists() and not out_dir.is_dir():
        raise CLIError(f"--output {out_dir} is a file, not a folder: name a folder for the run")
    if args.resume and not (out_dir / "model.zip").exists():
        raise CLIError(f"--resume: {out_dir} holds no model.zip to continue (train it first, without --resume)")
    if is_run_folder(out_dir) and not (args.overwrite or args.resume):
        raise CLIError(
            f"{out_dir} holds an earlier run: pass --overwrite to replace it, --resume to continue it, "
            "or --output for another folder"
        )
    return out_dir


def _import_wandb() -> Any:
    """The ``wandb`` module, for ``--wandb-project``; its absence is said in one line, before anything runs."""
    try:
        import wandb
    except ImportError as error:
        raise CLIError(
            '--wandb-project needs Weights & Biases: pip install -e ".[wandb]" in a clone, or pip install wandb'
        ) from error
    return wandb


def _tensorboard_folder(tensorboard_log: str | None, out_dir: Path, resume: bool) -> str | None:
    """
    Where a run's TensorBoard events go: ``tensorboard_log/<run folder name>_<n>``, numbered as SB3
    numbers its runs (a resumed run goes on in the last one, as ``learn(reset_num_timesteps=False)`` does).

    :param tensorboard_log: the TensorBoard folder (``None``: no events)
    :param out_dir: the run folder
    :param resume: whether the run continues an earlier one
    :return: the events' folder, or ``None``
    """
    if tensorboard_log is None:
        return None
    run_id = get_latest_run_id(tensorboard_log, out_dir.name) + (0 if resume else 1)
    return os.path.join(tensorboard_log, f"{out_dir.name}_{max(run_id, 1)}")


def _train_logger(out_dir: Path, tensorboard_folder: str | None) -> Logger:
    """
    The run's SB3 logger: the table on stdout and in ``progress.csv``, and TensorBoard events.

    :param out_dir: the run folder
    :param tensorboard_folder: where the events go (:func:`_tensorboard_folder`), or ``None``
    :return: the logger
    """
    logger = configure(str(out_dir), ["stdout", "csv"])
    if tensorboard_folder is not None:
        logger.output_formats.append(make_output_format("tensorboard", tensorboard_folder))
    return logger


def _wandb_callback() -> Any:
    """W&B's SB3 callback (``wandb.integration.sb3``): the model's attributes join the run's config."""
    from wandb.integration.sb3 import WandbCallback

    return WandbCallback()


def train(args: argparse.Namespace) -> int:
    """
    ``sb3-emix train``: evaluate, train, evaluate again and write the run folder. With
    ``--overwrite`` the earlier run stays (set aside) until the new one has a checkpoint, and comes
    back if the new run fails or is interrupted before.

    :param args: parsed command line
    :return: exit status
    """
    replaced = ReplacedRun()
    try:
        status = _train(args, replaced)
    except BaseException:
        replaced.restore()
        raise
    if status == 0:
        replaced.discard()
    else:
        replaced.restore()
    return status


def _train(args: argparse.Namespace, replaced: ReplacedRun) -> int:
    """:func:`train`, the earlier run of ``--overwrite`` set aside into ``replaced``."""
    training = _prepare_training(args, replaced)
    evaluations = _learn_and_evaluate(training, replaced)
    if isinstance(evaluations, int):  # interrupted: the exit status
        return evaluations
    _write_run_folder(training, *evaluations)
    return 0


@dataclasses.dataclass
class _Training:
    """What ``train`` prepared: the run's settings, folder, model, loggers and earlier records."""

    args: argparse.Namespace
    start: float
    spec: str
    env_kwargs: dict[str, Any]
    timesteps: int
    method: str
    model_kwargs: dict[str, Any]
    settings: dict[str, Any]
    settings_source: str
    overlap: bool
    out_dir: Path
    run: Run
    earlier: _EarlierRun
    logger: Logger
    wandb: ModuleType | None
    wandb_run: Any

    @property
    def model(self) -> EMIX:
        """The model being trained (the resumed one with ``--resume``)."""
        return self.run.model

    @property
    def eval_every(self) -> int:
        """Joint steps between the evaluations (and checkpoints): a tenth of the run, at least 1,000."""
        return min(max(self.timesteps // 10, 1000), self.timesteps)


def _prepare_training(args: argparse.Namespace, replaced: ReplacedRun) -> _Training:
    """The first step of ``train``: settings, env and model, the run folder, loggers, a resumed run's records."""
    start = time.perf_counter()
    th.set_num_threads(args.threads)
    if args.overwrite and args.resume:
        raise CLIError("give --overwrite or --resume, not both")
    preset, spec, env_kwargs = _resolve_env(args)
    timesteps = args.timesteps or (preset["timesteps"] if preset else DEFAULT_TIMESTEPS)
    model_kwargs, settings_source = _train_settings(args, preset)
    overlap = _overlap_learning(args, runs_at_once=1)
    settings = model_settings({**model_kwargs, "seed": args.seed, "device": args.device, "overlap_learning": overlap})
    method = method_name(settings)
    out_dir = _run_folder(args, method)
    wandb = _import_wandb() if args.wandb_project else None
    # W&B syncs SB3's TensorBoard events (as in SB3's W&B guide): without --tensorboard-log, they go in the run folder.
    tensorboard_log = args.tensorboard_log or (str(out_dir / "tensorboard") if wandb else None)
    if tensorboard_log and importlib.util.find_spec("tensorboard") is None:
        raise CLIError("logging to TensorBoard needs it installed: pip install tensorboard")
    settings["tensorboard_log"] = tensorboard_log
    kwargs = {**model_kwargs, "overlap_learning": overlap, "tensorboard_log": tensorboard_log}
    team_kwargs = dict(preset["team_kwargs"]) if preset else {}
    with _env_errors(spec, env_kwargs, doing="train on"):
        run = build_run(spec, env_kwargs, team_kwargs, kwargs, args.seed, args.device, args.n_envs, args.num_cpus, 1)
    earlier = _EarlierRun()
    if args.resume:
        model, earlier = _resume(args, out_dir, run)
        model.tensorboard_log = tensorboard_log
        run = run._replace(model=model)
        print(f"Resumed {out_dir} at {model.num_timesteps:,} of {timesteps:,} steps")
    elif args.overwrite and is_run_folder(out_dir):
        replaced.set_aside(out_dir)
    # Created only now: a run that fails on its env or settings leaves no empty folder behind.
    out_dir.mkdir(parents=True, exist_ok=True)
    tensorboard_folder = _tensorboard_folder(tensorboard_log, out_dir, args.resume)
    wandb_run = None
    if wandb is not None:
        config = jsonable({**settings, "method": method, "preset": _preset_name(args), "timesteps": timesteps})
        wandb_run = _start_wandb(wandb, args.wandb_project, out_dir, tensorboard_folder, config)
    logger = _train_logger(out_dir, tensorboard_folder)
    run.model.set_logger(logger)
    if tensorboard_folder is not None:
        print(f"TensorBoard events in {tensorboard_folder} (tensorboard --logdir {tensorboard_log})")
    return _Training(
        args, start, spec, env_kwargs, timesteps, method, model_kwargs, settings, settings_source, overlap,
        out_dir, run, earlier, logger, wandb, wandb_run,
    )  # fmt: skip


def _learn_and_evaluate(training: _Training, replaced: ReplacedRun) -> tuple[TeamEvaluation, TeamEvaluation] | int:
    """
    The second step of ``train``: the untrained evaluation (a resumed run's own), learning with
    its evaluations and checkpoints, the trained evaluation.

    :return: the untrained and trained evaluations, or the exit status of an interrupted run
    """
    args, model, out_dir = training.args, training.model, training.out_dir
    try:
        # Seeding the resets makes the untrained and trained evaluations play the same episodes.
        untrained = training.earlier.untrained
        if untrained is None:
            untrained = evaluate_team(model, training.run.eval_env, args.eval_episodes, args.seed)
            _write_untrained(out_dir, untrained)
        print(f"Untrained greedy {untrained.describe()}")
        _learn_with_evaluations(training, replaced)
        trained = evaluate_team(model, training.run.eval_env, args.eval_episodes, args.seed)
    except KeyboardInterrupt:
        if replaced.aside is not None:  # no checkpoint of the new run: the earlier one comes back
            replaced.restore()
            print(f"Interrupted before the first checkpoint: the earlier run is back in {out_dir}", file=sys.stderr)
            model.env.close()
            return 130
        # The earlier segments' records go back in, so that a second --resume still has them.
        training.logger.close()
        merge_progress(training.earlier.progress, out_dir / "progress.csv")
        merge_evaluations(training.earlier.evaluations, out_dir / "evaluations.npz")
        return _interrupted(args, model, out_dir, training.timesteps, _last_checkpoint(out_dir))
    except (ValueError, FloatingPointError) as error:  # the env's non-finite values, a non-finite loss
        (out_dir / FAILED_FILE).write_text(f"Training stopped at step {model.num_timesteps}: {error}\n")
        model.env.close()
        raise CLIError(
            f"training stopped at step {model.num_timesteps:,}: {error} ({out_dir} is marked failed: {FAILED_FILE})"
        ) from error
    if model.n_updates == 0:
        message = no_gradient_step_message(model, who=f"A run of {training.timesteps:,} steps")
        print(f"{message} (--timesteps, --learning-starts, --batch-size); the trained model is the untrained one.")
    return untrained, trained


def _write_run_folder(training: _Training, untrained: TeamEvaluation, trained: TeamEvaluation) -> None:
    """The third step of ``train``: the model, its buffer, the merged records, the plot, the GIF and the summary."""
    args, model, out_dir, earlier = training.args, training.model, training.out_dir, training.earlier
    model.save(out_dir / "model.zip")
    if not args.no_replay_buffer:
        model.save_replay_buffer(out_dir / REPLAY_BUFFER_FILE)
    training.logger.close()
    merge_progress(earlier.progress, out_dir / "progress.csv")
    merge_evaluations(earlier.evaluations, out_dir / "evaluations.npz")
    model.env.close()
    training.run.eval_env.close()
    title = f"{training.method} on {_run_name(args)} (seed {args.seed})"
    plot_learning_curve(
        out_dir,
        untrained.return_mean,
        title=title,
        untrained_win_rate=untrained.win_rate,
        final=trained,
        final_step=model.num_timesteps,
    )
    gif = None if args.no_gif else _record_run(model, training.spec, training.env_kwargs, out_dir, args.seed)
    summary = _run_summary(training, untrained, trained, gif)
    summary.write(out_dir)
    if training.wandb_run is not None:
        scalars = {k: v for k, v in dataclasses.asdict(summary).items() if isinstance(v, int | float)}
        training.wandb_run.summary.update(scalars)
        training.wandb_run.finish()
        # finish() only asks W&B's service to close the run's files; teardown waits until it has, so
        # the run folder is complete (for `wandb sync`) when train returns, not some time later.
        training.wandb.teardown()
        training.wandb.tensorboard.unpatch()  # the patch outlives the run: leave later writers in this process alone
    print(
        f"Greedy evaluation: untrained {untrained.describe()} -> trained {trained.describe()} after "
        f"{model.n_updates} gradient steps; wall time {summary.wall_time_s:.1f} s; run folder {out_dir}"
    )


def _run_summary(
    training: _Training, untrained: TeamEvaluation, trained: TeamEvaluation, gif: Path | None
) -> RunSummary:
    """``summary.json`` of a finished run (its wall time counts the earlier segments of a resumed one)."""
    args, model, earlier = training.args, training.model, training.earlier
    earlier_wall_time = earlier.summary.wall_time_s if earlier.summary and earlier.summary.wall_time_s else 0
    return RunSummary(
        method=training.method,
        preset=_preset_name(args),
        env=training.spec,
        timesteps=training.timesteps,
        seed=args.seed,
        untrained_return_mean=untrained.return_mean,
        untrained_return_std=untrained.return_std,
        trained_return_mean=trained.return_mean,
        trained_return_std=trained.return_std,
        n_updates=model.n_updates,
        replay_ratio=round(model.replay_ratio, 3),
        untrained_win_rate=untrained.win_rate,
        trained_win_rate=trained.win_rate,
        wall_time_s=round(time.perf_counter() - training.start + earlier_wall_time, 2),
        settings_source=training.settings_source,
        env_module=env_module(training.spec),
        overlap_learning=training.overlap,
        gif=None if gif is None else gif.name,
        command=shlex.join(["sb3-emix", *(sys.argv[1:] if args.argv is None else args.argv)]),
        settings=jsonable(
            {
                "env_kwargs": training.env_kwargs,
                "model_kwargs": training.model_kwargs,
                "model_settings": training.settings,
                "team_settings": team_env_settings(model.env),
                "n_envs": training.run.train_env.num_envs,
                "num_cpus": args.num_cpus,
                "eval_episodes": args.eval_episodes,
                "eval_every": training.eval_every,
                "log_interval": args.log_interval,
                "device": args.device,
                "threads": args.threads,
            }
        ),
    )


class _EarlierRun(NamedTuple):
    """
    What ``--resume`` keeps of the run it continues, cut back to its checkpoint: its summary (a
    finished run's), its untrained evaluation, progress and evaluations.
    """

    summary: RunSummary | None = None
    progress: str | None = None
    evaluations: dict[str, np.ndarray] | None = None
    untrained: TeamEvaluation | None = None


def _write_untrained(out_dir: Path, untrained: TeamEvaluation) -> None:
    """Keep the untrained evaluation in the run folder: a resumed run reports it, not a re-evaluation."""
    text = json.dumps(dataclasses.asdict(untrained)) + "\n"
    atomic_save(out_dir / UNTRAINED_FILE, lambda file: file.write(text.encode()), "json")


def _progress_up_to(text: str, step: int) -> str:
    """``progress.csv``'s rows up to joint step ``step`` (the checkpoint's): later ones were discarded."""
    rows = list(csv.DictReader(io.StringIO(text)))
    kept = [
        row for row in rows if not row.get("time/total_timesteps") or int(float(row["time/total_timesteps"])) <= step
    ]
    out = io.StringIO()
    writer = csv.DictWriter(out, fieldnames=list(rows[0]) if rows else [])
    writer.writeheader()
    writer.writerows(kept)
    return out.getvalue()


def _resume(args: argparse.Namespace, out_dir: Path, run: Any) -> tuple[EMIX, _EarlierRun]:
    """The run folder's model on the run's training env, with its replay buffer, and its records."""
    try:
        model = EMIX.load(out_dir / "model.zip", env=run.train_env, device=args.device)
    except ValueError as error:
        raise CLIError(f"--resume: {error}") from error
    if (out_dir / REPLAY_BUFFER_FILE).exists():
        model.load_replay_buffer(out_dir / REPLAY_BUFFER_FILE)
    else:
        print(
            f"--resume: {out_dir} has no {REPLAY_BUFFER_FILE} (trained with --no-replay-buffer?): continuing from "
            "the model alone with an empty replay buffer, so the run will not be the one an uninterrupted run gives"
        )
    summary = RunSummary.read(out_dir) if (out_dir / SUMMARY_FILE).exists() else None
    # What the run recorded up to its checkpoint, not what it did after it (an interrupted run
    # went on past its last checkpoint; those steps are taken again).
    step = model.num_timesteps
    progress = None
    if (out_dir / "progress.csv").exists():
        progress = _progress_up_to((out_dir / "progress.csv").read_text(), step)
    evaluations = None
    if (out_dir / "evaluations.npz").exists():
        evaluations = dict(np.load(out_dir / "evaluations.npz"))
        kept = evaluations["timesteps"] <= step
        evaluations = {key: value[kept] if len(value) == len(kept) else value for key, value in evaluations.items()}
        (out_dir / "evaluations.npz").unlink()  # EvalCallback writes the new ones afresh
    untrained = None
    if (out_dir / UNTRAINED_FILE).exists():
        untrained = TeamEvaluation(**json.loads((out_dir / UNTRAINED_FILE).read_text()))
    elif summary is not None:
        untrained = TeamEvaluation(
            summary.untrained_return_mean, summary.untrained_return_std, summary.untrained_win_rate, args.eval_episodes
        )
    return model, _EarlierRun(summary, progress, evaluations, untrained)


def _start_wandb(wandb: ModuleType, project: str, out_dir: Path, tensorboard_folder: str, config: dict) -> Any:
    """A W&B run in the run folder that syncs the TensorBoard events of ``tensorboard_folder``."""
    # Before the logger: sync_tensorboard follows the writers made after it. Named as the root,
    # the folder's keys stay SB3's (train/loss, not <folder>/train/loss), read from the start.
    wandb.tensorboard.unpatch()
    wandb.tensorboard.patch(root_logdir=tensorboard_folder)
    return wandb.init(project=project, name=out_dir.name, dir=str(out_dir), config=config, sync_tensorboard=True)


def _last_checkpoint(out_dir: Path) -> int | None:
    """The step of the run folder's checkpoint (its ``model.zip``), or ``None`` without one."""
    if not (out_dir / "model.zip").exists():
        return None
    try:
        return EMIX.load(out_dir / "model.zip", device="cpu").num_timesteps
    except (OSError, ValueError):
        return None


def _interrupted(args: argparse.Namespace, model: EMIX, out_dir: Path, timesteps: int, checkpoint: int | None) -> int:
    """
    The one line of a Ctrl-C during ``train``: where the run stopped, its last checkpoint, and
    how to go on.

    :param args: the parsed command line
    :param model: the model being trained
    :param out_dir: the run folder
    :param timesteps: the run's budget
    :param checkpoint: the step of the folder's checkpoint (``None``: none yet)
    :return: 130, the shell's status for an interrupt (128 + SIGINT)
    """
    model.env.close()
    argv = [a for a in (sys.argv[1:] if args.argv is None else args.argv) if a not in ("--overwrite", "--resume")]
    if checkpoint is None:
        where = "no checkpoint yet (the first comes with the first evaluation); start again with: sb3-emix "
        where += shlex.join(argv)
    else:
        where = f"its checkpoint of step {checkpoint:,} is in {out_dir}; continue with: sb3-emix "
        where += shlex.join([*argv, "--resume"])
    print(f"Interrupted at {model.num_timesteps:,} of {timesteps:,} steps: {where}", file=sys.stderr)
    return 130


def _learn_with_evaluations(training: _Training, replaced: ReplacedRun) -> None:
    """
    ``learn`` up to the run's budget in segments of about ``eval_every`` steps, each ending with a
    greedy evaluation, the training episodes restarted (:meth:`EMIX.restart_episodes`) and the run
    saved: ``--resume`` from any checkpoint computes what the uninterrupted run computes.
    """
    args, model, run, out_dir = training.args, training.model, training.run, training.out_dir
    n_envs = run.train_env.num_envs
    eval_freq = max(1, training.eval_every // n_envs)  # EvalCallback counts its calls, one per step of all copies
    eval_callback = TimedEvalCallback(
        run.eval_env,
        n_eval_episodes=args.eval_episodes,
        eval_freq=eval_freq,
        log_path=str(out_dir),
        deterministic=True,
        verbose=0,
        seed=args.seed,
    )
    eval_callback.n_calls = model.num_timesteps // n_envs
    progress = RunProgressBar(model.num_timesteps, training.timesteps)
    logging = [_wandb_callback()] if training.wandb is not None else []
    if args.resume:
        model.restart_episodes()  # the env reset as the uninterrupted run's was at this step
    ends = [*range(eval_freq * n_envs, training.timesteps, eval_freq * n_envs), training.timesteps]
    try:
        with warnings.catch_warnings():
            # A segment before the first gradient step is no news: train says it once, at the end.
            warnings.simplefilter("ignore", NoGradientStepWarning)
            for end in (end for end in ends if end > model.num_timesteps):
                model.learn(
                    end - model.num_timesteps,
                    callback=[eval_callback, StopAtTimesteps(end), progress, *logging],
                    log_interval=args.log_interval,
                    tb_log_name=out_dir.name,
                    reset_num_timesteps=False,
                )
                model.restart_episodes()
                save_run(model, out_dir, keep_replay_buffer=not args.no_replay_buffer, replaced=replaced)
    finally:
        progress.close()


def _recording_env(spec: str, env_kwargs: dict[str, Any]) -> Any:
    """
    The env a recording plays: one copy of a team VecEnv that draws itself (SMAX's), or the
    ParallelEnv built with ``render_mode="rgb_array"``.
    """
    if builds_copies(spec):
        with _env_errors(spec, env_kwargs):
            return build_team_env(spec, env_kwargs, n_envs=1, team_kwargs={})
    with _env_errors(spec, env_kwargs):
        probe = make_env(spec, env_kwargs, allow_vec_env=True)
    modes = probe.metadata.get("render_modes", [])
    probe.close()
    if "rgb_array" not in modes:
        raise CLIError(f"the env has no rgb_array render mode (render_modes {modes})")
    try:
        return make_env(spec, {**env_kwargs, "render_mode": "rgb_array"})
    except TypeError as error:
        raise CLIError(f"{spec!r} takes no render_mode, so it cannot be recorded ({error})") from error


def _record_run(model: EMIX, spec: str, env_kwargs: dict[str, Any], out_dir: Path, seed: int) -> Path | None:
    """
    One greedy episode of the trained model as ``policy_episode0_return<R>.gif`` in the run
    folder, when the env can draw frames; otherwise a line that says why not.

    :return: the GIF's path, or ``None``
    """
    try:
        recordings = record(model, _recording_env(spec, env_kwargs), out_dir / "policy", seed=seed)
    except (CLIError, RecordError) as error:
        print(f"No GIF of the policy: {error}.")
        return None
    print(f"Recorded a greedy episode: {recordings[0].paths[0]}")
    return recordings[0].paths[0]


def _recording_name(model_path: str | Path) -> str:
    """
    What the recordings of a model are named after: its run folder, and the file where it is not
    train's ``model.zip`` (``runs/emix_seed0/model.zip`` -> ``emix_seed0``, ``.../best.zip`` ->
    ``emix_seed0_best``), so that two runs recorded into one folder never overwrite each other.

    :param model_path: the model file, with or without ``.zip``
    :return: the first part of the recordings' names
    """
    path = Path(model_path).resolve()
    stem = path.stem if path.suffix == ".zip" else path.name
    folder = path.parent.name
    if not folder:
        return stem
    return folder if stem == "model" else f"{folder}_{stem}"


def record_command(args: argparse.Namespace) -> int:
    """
    ``sb3-emix record``: greedy episodes of a saved model as GIF (and MP4 with imageio-ffmpeg).

    :param args: parsed command line
    :return: exit status
    """
    th.set_num_threads(args.threads)
    model = _load_model(args, env=None)
    _, spec, env_kwargs = _resolve_env(args)
    env = _recording_env(spec, env_kwargs)
    stem = Path(args.output) / _recording_name(args.model)
    try:
        recordings = record(model, env, stem, n_episodes=args.episodes, seed=args.seed, fps=args.fps)
    except RecordError as error:
        raise CLIError(f"cannot record {spec!r}: {error}") from error
    for recording in recordings:
        files = ", ".join(str(p) for p in recording.paths)
        print(f"Team return {recording.team_return:.3f} over {recording.n_frames} steps: {files}")
    return 0


def compare_command(args: argparse.Namespace) -> int:
    """
    ``sb3-emix compare``: IQM, probability of improvement and performance profiles of run folders.

    :param args: parsed command line
    :return: exit status
    """
    try:
        scores, task, metric = scores_from_run_folders(args.runs)
        if args.marl_eval:
            # Before the comparison, which needs two runs per method: the file does not.
            path = write_marl_eval([run_from_folder(folder) for folder in args.runs], args.marl_eval)
            print(f"marl-eval JSON: {path} ({len(args.runs)} runs; {RUN_FOLDER_VALUES})")
        check_two_runs_per_method(read_run_folders(args.runs))
        baseline = args.baseline or next(iter(scores))
        result = compare(scores, baseline, task=task)
    except (ImportError, ValueError, OSError) as error:
        raise CLIError(str(error)) from error
    print(f"Final greedy {metric} of each run, {task}:")
    print(comparison_table(result))
    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    print(f"Figure: {plot_comparison(scores, result, out / 'comparison.png')}")
    return 0


def push_command(args: argparse.Namespace) -> int:
    """
    ``sb3-emix push``: a run folder to a Hugging Face Hub model repo (:mod:`sb3_emix.zoo.hub`).

    :param args: parsed command line
    :return: exit status
    """
    from sb3_emix.zoo import hub

    try:
        if args.dry_run:
            staged = hub.stage_run(args.run_dir, args.repo_id)
            print(f"Staged for {args.repo_id} in {staged.folder} (nothing uploaded): {', '.join(staged.files)}")
            return 0
        url = hub.push_to_hub(args.run_dir, args.repo_id, private=args.private, commit_message=args.commit_message)
    except (ImportError, hub.HubError) as error:
        raise CLIError(str(error)) from error
    print(f"Pushed {args.run_dir} to {url}")
    return 0


def _load_model(args: argparse.Namespace, env: Any) -> EMIX:
    """The model of ``args.model``, with a message for a missing or unreadable file."""
    path = Path(args.model)
    if not path.exists() and not path.with_suffix(".zip").exists():
        raise CLIError(f"no model file {args.model!r}")
    try:
        return EMIX.load(path, env=env, device=args.device)
    except ValueError as error:
        # A corrupt file is the file's fault; only a mismatch with the env is helped by naming it.
        hint = " (pass the model's --preset or --env)" if "different env" in str(error) else ""
        raise CLIError(f"{error}{hint}") from error


def evaluate(args: argparse.Namespace) -> int:
    """
    ``sb3-emix evaluate``: greedy team return of a saved model.

    :param args: parsed command line
    :return: exit status
    """
    th.set_num_threads(args.threads)
    _, spec, env_kwargs = _resolve_env(args)
    # load() rebuilds the team env as it was for training (reward aggregation, black death) and
    # says which sizes differ when the env is not the one the model was trained on.
    with _env_errors(spec, env_kwargs):
        env = make_env(spec, env_kwargs, allow_vec_env=True)
    model = _load_model(args, env=env)
    env = model.get_env()
    result = evaluate_team(model, env, args.episodes, args.seed)
    env.close()
    print(f"Greedy {result.describe()}")
    return 0


def _overlap_learning(args: argparse.Namespace, runs_at_once: int) -> bool:
    """
    Whether the runs take their gradient steps in a learner process: ``--overlap-learning`` /
    ``--no-overlap-learning`` where given, otherwise on for the CPU when every run can have two
    cores (one acting, one learning). The commands' ``main`` is guarded, so the process may start.

    :param args: parsed command line (``overlap_learning``, ``device``)
    :param runs_at_once: runs training at the same time in this process (tune's ``--n-jobs``)
    :return: the setting
    """
    on_cpu = get_device(args.device).type == "cpu"
    if args.overlap_learning and not on_cpu:
        raise CLIError(
            f"--overlap-learning needs --device cpu (got {args.device!r}): its learner process shares CPU memory"
        )
    if args.overlap_learning is not None:
        return args.overlap_learning
    return on_cpu and (os.cpu_count() or 1) >= 2 * runs_at_once


def tune(args: argparse.Namespace) -> int:
    """
    ``sb3-emix tune``: run, resume or join an Optuna study (:func:`sb3_emix.zoo.tune.optimize`).

    :param args: parsed command line
    :return: exit status
    """
    try:
        from sb3_emix.zoo import tune as tuning
    except ImportError as error:
        raise CLIError(str(error)) from error
    from optuna.trial import TrialState

    th.set_num_threads(args.threads)
    preset, spec, env_kwargs = _resolve_env(args)
    name = _run_name(args)
    base = {**(preset or {}), "env": spec, "env_kwargs": env_kwargs}
    if not preset:
        base["description"] = f"{spec} with EMIX's defaults"
    study_name = args.study_name or f"{args.method}_{name}"
    output = args.output or f"runs/tune_{study_name}"
    try:
        study = tuning.optimize(
            base,
            method=args.method,
            search_space=args.search_space,
            timesteps=args.timesteps,
            n_trials=args.n_trials,
            n_jobs=args.n_jobs,
            timeout=args.timeout,
            seed=args.seed,
            sampler=args.sampler,
            pruner=args.pruner,
            storage=args.storage,
            study_name=study_name,
            output=output,
            n_evaluations=args.n_evaluations,
            eval_episodes=args.eval_episodes,
            heartbeat_interval=args.heartbeat_interval,
            device=args.device,
            overlap_learning=_overlap_learning(args, runs_at_once=args.n_jobs),
            preset_name=_preset_name(args),
        )
    except tuning.TuneError as error:
        raise CLIError(str(error)) from error
    counts = {state: len(study.get_trials(deepcopy=False, states=(state,))) for state in TrialState}
    print(
        f"Study {study.study_name!r}: "
        + ", ".join(f"{n} {state.name.lower()}" for state, n in counts.items() if n)
        + f"; reports in {output}"
    )
    finished = counts[TrialState.COMPLETE] + counts[TrialState.PRUNED]
    if finished < args.n_trials:
        running = counts[TrialState.RUNNING]
        why = f"{running} still running in other workers" if running else "its timeout or failed trials ended it"
        print(f"The study has {finished} of its {args.n_trials} trials ({why}): run the same command again.")
    if counts[TrialState.COMPLETE]:
        best = study.best_trial
        print(f"Best trial {best.number}: greedy team return {best.value:.4g} with {best.params}")
        print(f"Train with it: sb3-emix train --preset-file {Path(output) / 'best_preset.json'}")
    return 0


def list_presets(args: argparse.Namespace) -> int:
    """
    ``sb3-emix presets``: name, env, timesteps and description of each preset.

    :param args: parsed command line (unused)
    :return: exit status
    """
    width = max(len(name) for name in PRESETS)
    for name, preset in PRESETS.items():
        print(f"{name:<{width}}  {preset['env']}  {preset['timesteps']:,} steps")
        print(f"{'':<{width}}  {preset['description']}")
    return 0
