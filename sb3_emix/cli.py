"""``sb3-emix``: train and evaluate EMIX from the command line, and list the task presets.

``sb3-emix train`` with no options trains on the ``simple_spread`` preset and writes, in
``runs/emix_<preset>_seed<seed>/``: ``model.zip``, ``progress.csv`` (SB3's logger),
``evaluations.npz`` (SB3's ``EvalCallback``), ``learning_curve.png`` and ``summary.json``.
"""

from __future__ import annotations

import argparse
import csv
import inspect
import json
import os
import re
import sys
import time
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import EvalCallback
from stable_baselines3.common.logger import configure
from stable_baselines3.common.utils import get_device
from stable_baselines3.common.vec_env import VecEnv

from sb3_emix.compare import compare, comparison_table, plot_comparison, scores_from_run_folders
from sb3_emix.emix import DEFAULT_LOG_INTERVAL, EMIX
from sb3_emix.envs.mpe import mpe2_module_name
from sb3_emix.evaluation import evaluate_team
from sb3_emix.policies import MIXERS, REMOVED_SURPRISE_UPDATES, SURPRISE_UPDATES, removed_reading_message
from sb3_emix.presets import (
    DEFAULT_TIMESTEPS,
    METHODS,
    PRESETS,
    build_team_env,
    builds_copies,
    get_preset,
    load_preset_file,
    make_env,
    method_name,
)
from sb3_emix.record import RecordError, record
from sb3_emix.vec_env import team_env_settings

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


# EMIX arguments that only build the team env around a ParallelEnv; the CLI builds that env itself.
ENV_SETTINGS = ("n_envs", "num_cpus", "black_death", "reward_aggregation")


def _model_settings(model_kwargs: dict[str, Any]) -> dict[str, Any]:
    """
    Every model setting of :class:`~sb3_emix.EMIX` the run uses: its defaults, overridden by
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


def _build_env(spec: str, env_kwargs: dict[str, Any]) -> Any:
    """:func:`make_env` (a team VecEnv too), with the user's mistakes turned into :class:`CLIError`."""
    try:
        return make_env(spec, env_kwargs, allow_vec_env=True)
    except (ImportError, AttributeError, TypeError, ValueError) as error:
        raise CLIError(f"cannot build env {spec!r} with {env_kwargs}: {error}") from error


def _build_team_env(
    spec: str, env_kwargs: dict[str, Any], team_kwargs: dict[str, Any], n_envs: int | None = None, num_cpus: int = 0
) -> VecEnv:
    """:func:`build_team_env`, with the user's mistakes turned into :class:`CLIError`."""
    try:
        return build_team_env(spec, env_kwargs, n_envs, num_cpus, team_kwargs)
    except (ImportError, AttributeError, TypeError, ValueError) as error:
        raise CLIError(f"cannot build env {spec!r} with {env_kwargs}: {error}") from error


def _jsonable(value: Any) -> Any:
    """Settings as JSON: classes by their import path, anything else unknown by ``repr``."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, type):
        return f"{value.__module__}.{value.__qualname__}"
    if isinstance(value, (str, int, float, bool)) or value is None:
        return value
    return repr(value)


def _read_progress(path: Path, x_key: str, y_key: str) -> tuple[np.ndarray, np.ndarray]:
    """Rows of SB3's progress.csv where both columns are set (other rows log other keys)."""
    xs, ys = [], []
    if path.exists():
        with path.open(newline="") as file:
            for row in csv.DictReader(file):
                if row.get(x_key) and row.get(y_key):
                    xs.append(float(row[x_key]))
                    ys.append(float(row[y_key]))
    return np.array(xs), np.array(ys)


def plot_learning_curve(
    out_dir: Path, untrained_mean: float | None = None, title: str = "EMIX", untrained_win_rate: float | None = None
) -> Path:
    """
    Plot ``rollout/ep_rew_mean`` (epsilon-greedy training episodes) from ``progress.csv`` and the
    greedy evaluations of ``evaluations.npz`` against joint env steps; where the env reports wins
    (SMAX), the greedy win rate in a second panel.

    :param out_dir: the run folder holding ``progress.csv`` and ``evaluations.npz``
    :param untrained_mean: greedy return before training, drawn at step 0
    :param title: plot title
    :param untrained_win_rate: greedy win rate before training, drawn at step 0
    :return: path of the written ``learning_curve.png``
    """
    import matplotlib

    matplotlib.use("Agg")  # no display on servers and CI
    import matplotlib.pyplot as plt

    eval_path = out_dir / "evaluations.npz"
    data = dict(np.load(eval_path)) if eval_path.exists() else {}
    wins = data.get("successes")
    has_wins = wins is not None and wins.size > 0
    fig, axes = plt.subplots(2 if has_wins else 1, 1, figsize=(7, 7 if has_wins else 4.5), sharex=True, squeeze=False)
    ax = axes[0, 0]
    steps, returns = _read_progress(out_dir / "progress.csv", "time/total_timesteps", "rollout/ep_rew_mean")
    if len(steps):
        ax.plot(steps, returns, label="training episodes (epsilon-greedy, rollout/ep_rew_mean)")
    eval_steps = data.get("timesteps", np.zeros(0))
    eval_mean = data["results"].mean(1) if "results" in data else np.zeros(0)
    eval_std = data["results"].std(1) if "results" in data else np.zeros(0)
    if untrained_mean is not None:
        eval_steps = np.concatenate([[0], eval_steps])
        eval_mean = np.concatenate([[untrained_mean], eval_mean])
        eval_std = np.concatenate([[0.0], eval_std])
    if len(eval_steps):
        ax.errorbar(eval_steps, eval_mean, yerr=eval_std, marker="o", capsize=3, label="greedy evaluation (mean, std)")
    ax.set_ylabel("team episode return")
    ax.set_title(title)
    ax.legend(loc="lower right")
    if has_wins:
        rates, win_steps = 100 * wins.mean(1), data["timesteps"]
        if untrained_win_rate is not None:
            rates, win_steps = np.concatenate([[100 * untrained_win_rate], rates]), np.concatenate([[0], win_steps])
        axes[1, 0].plot(win_steps, rates, marker="o", color="tab:green", label="greedy win rate")
        axes[1, 0].set_ylabel("win rate (%)")
        axes[1, 0].set_ylim(-2, 102)
        axes[1, 0].legend(loc="lower right")
    for panel in axes[:, 0]:
        panel.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("joint env steps (time/total_timesteps)")
    fig.tight_layout()
    path = out_dir / "learning_curve.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _run_name(args: argparse.Namespace) -> str:
    if args.env:
        return re.sub(r"[^A-Za-z0-9]+", "_", args.env.rsplit(".", 1)[-1]).strip("_")
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", _preset_name(args) or DEFAULT_PRESET)


def _env_module(spec: str) -> str:
    """
    The module that builds the env of ``spec``: for an mpe2 task named without its version, the
    versioned module the installed mpe2 has (e.g. ``"mpe2.simple_spread_v4"``).

    :param spec: the ``"module:callable"`` env spec
    :return: the module's name
    """
    if spec == "sb3_emix.envs:simple_spread":
        return mpe2_module_name("simple_spread")
    return spec.partition(":")[0]


def train(args: argparse.Namespace) -> int:
    """
    ``sb3-emix train``: evaluate, train, evaluate again and write the run folder.

    :param args: parsed command line
    :return: exit status
    """
    start = time.perf_counter()
    th.set_num_threads(args.threads)
    preset, spec, env_kwargs = _resolve_env(args)
    preset_name = _preset_name(args)
    if args.timesteps is not None:
        timesteps = args.timesteps
    else:
        timesteps = preset["timesteps"] if preset else DEFAULT_TIMESTEPS
    model_kwargs = dict(preset["model_kwargs"]) if preset else {}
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
        settings_source = f"preset file {args.preset_file}"
    else:
        settings_source = f"preset {preset_name}" if preset else "EMIX defaults (no --preset)"
    print(f"Settings: {settings_source}" + (f"; overrides {overrides}" if overrides else ""))
    team_kwargs = dict(preset["team_kwargs"]) if preset else {}
    overlap = _overlap_learning(args, runs_at_once=1)
    run_kwargs = {"seed": args.seed, "device": args.device, "overlap_learning": overlap}
    model_settings = _model_settings({**model_kwargs, **run_kwargs, "verbose": 1})
    method = method_name(model_settings)
    out_dir = Path(args.output or f"runs/emix_{_run_name(args)}_seed{args.seed}")

    try:
        train_env = _build_team_env(spec, env_kwargs, team_kwargs, args.n_envs, args.num_cpus)
        # A separate env for evaluations, so they neither disturb nor depend on the training episodes.
        eval_env = _build_team_env(spec, env_kwargs, team_kwargs)
        model = EMIX("MlpPolicy", train_env, verbose=1, **run_kwargs, **model_kwargs)
    except (TypeError, ValueError) as error:
        raise CLIError(f"cannot train on {spec!r}: {error}") from error
    # Created only now: a run that fails on its env or settings leaves no empty folder behind.
    out_dir.mkdir(parents=True, exist_ok=True)
    logger = configure(str(out_dir), ["stdout", "csv"])
    model.set_logger(logger)

    # Seeding the resets makes the untrained and trained evaluations play the same episodes.
    untrained = evaluate_team(model, eval_env, args.eval_episodes, args.seed)
    print(f"Untrained greedy {untrained.describe()}")
    # eval_freq counts callback calls, one per step of all n_envs copies.
    eval_every = min(max(timesteps // 10, 1000), timesteps)
    eval_callback = EvalCallback(
        eval_env,
        n_eval_episodes=args.eval_episodes,
        eval_freq=max(1, eval_every // train_env.num_envs),
        log_path=str(out_dir),
        deterministic=True,
        verbose=0,
    )
    with warnings.catch_warnings():
        # SB3's progress bar is tqdm.rich, which warns on every run that it is experimental.
        warnings.filterwarnings("ignore", message="rich is experimental")
        model.learn(timesteps, callback=eval_callback, log_interval=args.log_interval, progress_bar=True)
    trained = evaluate_team(model, eval_env, args.eval_episodes, args.seed)
    if model._n_updates == 0:
        first = max(model.batch_size, model.learning_starts)
        print(
            f"No gradient step was taken: the first needs {first} episodes in the replay buffer "
            f"(max(batch_size, learning_starts), counted in episodes) and {timesteps} steps collected "
            f"{model._episode_num}, so the trained model is the untrained one. Raise --timesteps or lower "
            "--learning-starts / --batch-size."
        )
    model.save(out_dir / "model.zip")
    logger.close()
    model.env.close()
    eval_env.close()

    title = f"{method} on {_run_name(args)} (seed {args.seed})"
    plot_learning_curve(out_dir, untrained.return_mean, title=title, untrained_win_rate=untrained.win_rate)
    gif = None if args.no_gif else _record_run(model, spec, env_kwargs, out_dir, args.seed)
    wall_time = time.perf_counter() - start
    summary = {
        "preset": preset_name,
        "settings_source": settings_source,
        "method": method,
        "env": spec,
        "env_module": _env_module(spec),
        "timesteps": timesteps,
        "seed": args.seed,
        "wall_time_s": round(wall_time, 2),
        "untrained_return_mean": untrained.return_mean,
        "untrained_return_std": untrained.return_std,
        "trained_return_mean": trained.return_mean,
        "trained_return_std": trained.return_std,
        "untrained_win_rate": untrained.win_rate,
        "trained_win_rate": trained.win_rate,
        "n_updates": model._n_updates,
        "overlap_learning": overlap,
        "gif": None if gif is None else gif.name,
        "settings": _jsonable(
            {
                "env_kwargs": env_kwargs,
                "model_kwargs": model_kwargs,
                "model_settings": model_settings,
                "team_settings": team_env_settings(model.env),
                "n_envs": train_env.num_envs,
                "num_cpus": args.num_cpus,
                "eval_episodes": args.eval_episodes,
                "eval_every": eval_every,
                "log_interval": args.log_interval,
                "device": args.device,
                "threads": args.threads,
            }
        ),
    }
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(
        f"Greedy evaluation: untrained {untrained.describe()} -> trained {trained.describe()} after "
        f"{model._n_updates} gradient steps; wall time {wall_time:.1f} s; run folder {out_dir}"
    )
    return 0


def _recording_env(spec: str, env_kwargs: dict[str, Any]) -> Any:
    """
    The env a recording plays: one copy of a team VecEnv that draws itself (SMAX's), or the
    ParallelEnv built with ``render_mode="rgb_array"``.
    """
    if builds_copies(spec):
        return _build_team_env(spec, env_kwargs, {}, n_envs=1)
    probe = _build_env(spec, env_kwargs)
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
    stem = Path(args.output) / Path(args.model).stem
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
        baseline = args.baseline or next(iter(scores))
        result = compare(scores, baseline, task=task)
    except (ImportError, ValueError) as error:
        raise CLIError(str(error)) from error
    print(f"Final greedy {metric} of each run, {task}:")
    print(comparison_table(result))
    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    print(f"Figure: {plot_comparison(scores, result, out / 'comparison.png')}")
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
    model = _load_model(args, env=_build_env(spec, env_kwargs))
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
    ``sb3-emix tune``: run, resume or join an Optuna study (:func:`sb3_emix.tune.optimize`).

    :param args: parsed command line
    :return: exit status
    """
    try:
        from sb3_emix import tune as tuning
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


def _add_overlap_option(parser: argparse.ArgumentParser, default: str) -> None:
    """
    ``--overlap-learning`` / ``--no-overlap-learning`` (see :func:`_overlap_learning`).

    :param parser: the command's parser
    :param default: what happens without the flag, for the help text
    """
    parser.add_argument(
        "--overlap-learning",
        action=argparse.BooleanOptionalAction,
        help="take the gradient steps in a second process while the env runs, acting one round behind "
        f"(CPU only; docs/algorithm.md, 'Overlapped learning'); default: {default}",
    )


def _add_env_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--preset", help=f"task preset (see `sb3-emix presets`; default {DEFAULT_PRESET}): env and settings"
    )
    parser.add_argument(
        "--preset-file",
        metavar="FILE",
        help="a preset in a JSON or YAML file, shaped as sb3_emix.presets.PRESETS (e.g. sb3-emix tune's "
        "best_preset.json); instead of --preset",
    )
    parser.add_argument(
        "--env", help="'module:callable' returning a PettingZoo ParallelEnv (replaces the preset's env and env kwargs)"
    )
    parser.add_argument("--env-kwargs", help="JSON object of env keyword arguments, merged over the preset's")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--device", default="cpu", help="torch device (default cpu)")
    parser.add_argument(
        "--threads", type=int, default=1, help="torch threads (default 1: small networks run fastest on one)"
    )


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text}")
    return value


def _surprise_reading(text: str) -> str:
    # A retired reading gets its reason, not argparse's bare "invalid choice".
    if text in REMOVED_SURPRISE_UPDATES:
        raise argparse.ArgumentTypeError(removed_reading_message(text))
    return text


def _non_negative_int(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be 0 or more, got {text}")
    return value


def build_parser() -> argparse.ArgumentParser:
    """
    The ``sb3-emix`` argument parser.

    :return: the parser
    """
    parser = argparse.ArgumentParser(
        prog="sb3-emix",
        description="Train and evaluate EMIX (and QMIX, TwinQMIX, VDN) on PettingZoo parallel envs.",
        epilog=(
            "examples:\n"
            "  sb3-emix train                                  # simple_spread, paper settings\n"
            "  sb3-emix train --preset climbing --beta 0 --n-target-mixers 1   # QMIX: often ends at 7 or 5, not the\n"
            "                                                  # optimum 11: a monotonic mixer cannot represent it\n"
            '  sb3-emix train --env sb3_emix.envs:simple_spread --env-kwargs \'{"N": 3, "local_ratio": 0}\'\n'
            "  sb3-emix evaluate runs/emix_simple_spread_seed0/model.zip --episodes 50"
        ),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    commands = parser.add_subparsers(dest="command", required=True)

    train_parser = commands.add_parser(
        "train", help="train a model and write a run folder", description="Train EMIX; every option has a default."
    )
    _add_env_options(train_parser)
    train_parser.add_argument("--timesteps", type=_positive_int, help="joint env steps (default: the preset's)")
    train_parser.add_argument("--beta", type=float, help="energy (surprise) weight; 0 disables it")
    # The readings compared in docs/algorithm.md, "Readings of the surprise term".
    train_parser.add_argument(
        "--surprise-update",
        type=_surprise_reading,
        choices=SURPRISE_UPDATES,
        help=f"reading of the surprise term (default: the preset's, else {_model_settings({})['surprise_update']}); "
        "see docs/algorithm.md",
    )
    train_parser.add_argument("--n-target-mixers", type=_positive_int, help="target mixers of the Maxmin target")
    # From the registry, so a mixer added there is selectable here without touching the CLI.
    train_parser.add_argument("--mixer", choices=list(MIXERS), help="mixing network")
    train_parser.add_argument(
        "--n-envs", type=_positive_int, help="env copies stepped together (default: the preset's, else 1)"
    )
    train_parser.add_argument("--num-cpus", type=int, default=0, help="worker processes for the copies (default 0)")
    _add_overlap_option(train_parser, "on for --device cpu with 2 or more cores, off otherwise")
    train_parser.add_argument(
        "--no-gif", action="store_true", help="do not record a greedy episode as policy_*.gif in the run folder"
    )
    train_parser.add_argument("--output", help="run folder (default runs/emix_<preset>_seed<seed>)")
    train_parser.add_argument(
        "--eval-episodes", type=_positive_int, default=20, help="greedy episodes per evaluation (default 20)"
    )
    train_parser.add_argument(
        "--log-interval",
        type=_positive_int,
        default=DEFAULT_LOG_INTERVAL,
        help=f"log every this many episodes (default {DEFAULT_LOG_INTERVAL}: 16 tables in the default 100k steps)",
    )
    # Shown: both count episodes, not steps (unlike DQN), and a short run must fill them first.
    train_parser.add_argument(
        "--learning-starts",
        type=_positive_int,
        help="episodes in the replay buffer before the first gradient step (default: the preset's, else 32)",
    )
    train_parser.add_argument(
        "--batch-size", type=_positive_int, help="episodes per gradient step (default: the preset's, else 32)"
    )
    train_parser.set_defaults(func=train)

    eval_parser = commands.add_parser(
        "evaluate", help="greedy team return of a saved model", description="Evaluate a saved model greedily."
    )
    eval_parser.add_argument("model", help="path of the saved model (.zip)")
    _add_env_options(eval_parser)
    eval_parser.add_argument("--episodes", type=_positive_int, default=20, help="episodes (default 20)")
    eval_parser.set_defaults(func=evaluate)

    tune_parser = commands.add_parser(
        "tune",
        help="search hyperparameters with Optuna (one machine or many sharing a database)",
        description="Run, resume or join an Optuna study; docs/tuning.md explains it. Needs the tune extra "
        '(from a clone: pip install -e ".[tune]").',
        epilog=(
            "examples:\n"
            "  sb3-emix tune --preset simple_spread --timesteps 20000 --n-trials 16\n"
            "  sb3-emix tune --preset climbing --method QMIX --search-space space.yaml\n"
            "  sb3-emix tune --storage postgresql://user:pw@db-host/optuna --study-name spread   # on every machine"
        ),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    _add_env_options(tune_parser)
    tune_parser.add_argument(
        "--method", choices=list(METHODS), default="EMIX", help="method and its default search space (default EMIX)"
    )
    tune_parser.add_argument("--search-space", metavar="FILE", help="YAML or JSON entries laid over the default space")
    tune_parser.add_argument(
        "--timesteps", type=_positive_int, help="joint env steps per trial (default: the preset's)"
    )
    tune_parser.add_argument(
        "--n-trials",
        type=_non_negative_int,
        default=16,
        help="trials the study should have in total (default 16); a resumed or shared study runs only the rest",
    )
    tune_parser.add_argument(
        "--n-jobs", type=_positive_int, default=1, help="trials at once in this process (default 1)"
    )
    tune_parser.add_argument("--timeout", type=float, help="seconds after which no new trial starts (default: none)")
    tune_parser.add_argument("--sampler", choices=["tpe", "random", "grid"], default="tpe", help="(default tpe)")
    tune_parser.add_argument("--pruner", choices=["median", "none"], default="median", help="(default median)")
    tune_parser.add_argument(
        "--storage", help="SQLAlchemy URL of the study's database (default: sqlite file study.db in the output folder)"
    )
    tune_parser.add_argument("--study-name", help="the study's name in the storage (default <method>_<preset>)")
    tune_parser.add_argument("--output", help="folder for the reports (default runs/tune_<study name>)")
    tune_parser.add_argument(
        "--n-evaluations", type=_positive_int, default=10, help="greedy evaluations per trial (default 10)"
    )
    tune_parser.add_argument(
        "--eval-episodes", type=_positive_int, default=10, help="greedy episodes per evaluation (default 10)"
    )
    tune_parser.add_argument(
        "--heartbeat-interval",
        type=_positive_int,
        default=60,
        help="seconds between a trial's heartbeats; one silent for twice this is retried (default 60)",
    )
    _add_overlap_option(tune_parser, "on for --device cpu with at least 2 cores per trial of --n-jobs, off otherwise")
    tune_parser.set_defaults(func=tune)

    record_parser = commands.add_parser(
        "record",
        help="greedy episodes of a saved model as GIF (and MP4)",
        description="Render greedy episodes of a saved model (the env's rgb_array frames) to GIF, and to MP4 "
        "where imageio-ffmpeg is installed; each file's name holds the episode's team return.",
    )
    record_parser.add_argument("model", help="path of the saved model (.zip)")
    _add_env_options(record_parser)
    record_parser.add_argument("--episodes", type=_positive_int, default=3, help="episodes (default 3)")
    record_parser.add_argument("--fps", type=_positive_int, default=10, help="frames per second (default 10)")
    record_parser.add_argument("--output", default="videos", help="folder for the files (default videos)")
    record_parser.set_defaults(func=record_command)

    compare_parser = commands.add_parser(
        "compare",
        help="compare run folders with rliable (IQM, probability of improvement, profiles)",
        description="Group sb3-emix train run folders by method and compare their final greedy returns: "
        "interquartile mean with stratified-bootstrap 95% intervals, probability of improvement over a "
        'baseline, performance profiles (rliable; pip install -e ".[compare]"). One task at a time.',
    )
    compare_parser.add_argument("runs", nargs="+", help="run folders of sb3-emix train (one task)")
    compare_parser.add_argument("--baseline", help="method to compare against (default: the first run's)")
    compare_parser.add_argument("--output", default=".", help="folder for comparison.png (default .)")
    compare_parser.set_defaults(func=compare_command)

    presets_parser = commands.add_parser("presets", help="list the task presets")
    presets_parser.set_defaults(func=list_presets)
    return parser


def _import_from_working_directory() -> None:
    """
    Put the working directory on the import path, so that ``--env mymodule:make_env`` finds
    ``./mymodule.py`` (the ``sb3-emix`` script puts its own ``bin`` folder there instead of it).
    Last, not first as ``python -m`` does: the learner process of ``overlap_learning`` inherits
    the path, and a folder holding another checkout of ``sb3_emix`` (or a module named like one
    of its dependencies) must not replace the installed code there.
    """
    cwd = os.getcwd()
    if not {"", ".", cwd} & set(sys.path):
        sys.path.append(cwd)


def main(argv: Sequence[str] | None = None) -> int:
    """
    Run ``sb3-emix``.

    :param argv: command-line arguments without the program name (default ``sys.argv[1:]``)
    :return: exit status: 0, or 2 for a mistake in the command line
    """
    args = build_parser().parse_args(argv)
    _import_from_working_directory()
    try:
        return args.func(args)
    except CLIError as error:
        # One line, so scripts can grep it; env errors can carry multi-line space reprs.
        print("sb3-emix: error: " + " ".join(str(error).split()), file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
