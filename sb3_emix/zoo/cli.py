"""``sb3-emix``: the command line, parsed here and run by :mod:`sb3_emix.zoo.commands`.

``sb3-emix train`` with no options trains on the ``simple_spread`` preset and writes, in
``runs/emix_simple_spread_seed0/``: ``model.zip``, ``replay_buffer.pkl``, ``progress.csv`` (SB3's
logger), ``evaluations.npz`` (SB3's ``EvalCallback``), ``learning_curve.png`` and ``summary.json``.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence

import torch as th

from sb3_emix.emix import DEFAULT_LOG_INTERVAL
from sb3_emix.mixers import MIXERS
from sb3_emix.surprise import SURPRISE_UPDATES
from sb3_emix.zoo.commands import (
    DEFAULT_PRESET,
    CLIError,
    compare_command,
    evaluate,
    list_presets,
    push_command,
    record_command,
    train,
    tune,
)
from sb3_emix.zoo.presets import METHODS
from sb3_emix.zoo.run import model_settings

__all__ = ["CLIError", "build_parser", "main"]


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
        help="a preset in a JSON or YAML file, shaped as sb3_emix.zoo.presets.PRESETS (e.g. sb3-emix tune's "
        "best_preset.json); instead of --preset",
    )
    parser.add_argument(
        "--env", help="'module:callable' returning a PettingZoo ParallelEnv (replaces the preset's env and env kwargs)"
    )
    parser.add_argument("--env-kwargs", help="JSON object of env keyword arguments, merged over the preset's")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument(
        "--device", type=_device, default="cpu", help="torch device: cpu, cuda, cuda:N or auto (default cpu)"
    )
    parser.add_argument(
        "--threads", type=_positive_int, default=1, help="torch threads (default 1: small networks run fastest on one)"
    )


def _integer_at_least(text: str, low: int, what: str) -> int:
    # argparse would name the converter ("invalid _positive_int value"): say what is expected instead.
    try:
        value = int(text)
    except ValueError:
        value = low - 1
    if value < low:
        raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}")
    return value


def _positive_int(text: str) -> int:
    return _integer_at_least(text, 1, "a positive integer")


def _device(text: str) -> str:
    # A device torch cannot parse, or CUDA where there is none, would otherwise surface mid-run
    # (or, for "cuda" here, train on the CPU while the summary records "cuda").
    if text == "auto":
        return text
    try:
        device = th.device(text)
    except RuntimeError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a torch device (cpu, cuda, cuda:N or auto)") from None
    if device.type == "cuda" and not th.cuda.is_available():
        raise argparse.ArgumentTypeError(f"{text!r}: no CUDA device is available here; use --device cpu")
    return text


def _non_negative_int(text: str) -> int:
    return _integer_at_least(text, 0, "0 or more")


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
    train_parser.add_argument(
        "--method",
        choices=list(METHODS),
        help="the paper's method, as settings over the preset's (the flags below override it; default EMIX)",
    )
    train_parser.add_argument(
        "--beta", type=float, help="energy (surprise) weight; 0 disables it (default: the method's, EMIX 0.01)"
    )
    # The readings compared in docs/algorithm.md, "Readings of the surprise term".
    train_parser.add_argument(
        "--surprise-update",
        choices=SURPRISE_UPDATES,
        help=f"reading of the surprise term (default: the preset's, else {model_settings({})['surprise_update']}); "
        "see docs/algorithm.md",
    )
    train_parser.add_argument(
        "--n-target-mixers",
        type=_positive_int,
        help="target mixers of the Maxmin target (default: the method's, EMIX 2)",
    )
    # From the registry, so a mixer added there is selectable here without touching the CLI.
    train_parser.add_argument("--mixer", choices=list(MIXERS), help="mixing network (default: the method's, qmix)")
    train_parser.add_argument(
        "--n-envs", type=_positive_int, help="env copies stepped together (default: the preset's, else 1)"
    )
    train_parser.add_argument(
        "--num-cpus", type=_non_negative_int, default=0, help="worker processes for the copies (default 0)"
    )
    _add_overlap_option(train_parser, "on for --device cpu with 2 or more cores, off otherwise")
    train_parser.add_argument(
        "--no-gif", action="store_true", help="do not record a greedy episode as policy_*.gif in the run folder"
    )
    train_parser.add_argument(
        "--output", help="run folder (default runs/<method>_<preset>_seed<seed>, e.g. runs/qmix_simple_spread_seed0)"
    )
    train_parser.add_argument("--overwrite", action="store_true", help="replace the run already in the run folder")
    train_parser.add_argument(
        "--no-replay-buffer",
        action="store_true",
        help="do not keep replay_buffer.pkl in the run folder (it holds every stored episode: tens to hundreds of "
        "MB); --resume then continues from the model alone, not exactly",
    )
    train_parser.add_argument(
        "--resume",
        action="store_true",
        help="continue the run in the run folder from its model and replay buffer (saved at every evaluation) "
        "up to --timesteps",
    )
    train_parser.add_argument(
        "--eval-episodes", type=_positive_int, default=20, help="greedy episodes per evaluation (default 20)"
    )
    train_parser.add_argument(
        "--log-interval",
        type=_positive_int,
        default=DEFAULT_LOG_INTERVAL,
        help=f"log every this many episodes (default {DEFAULT_LOG_INTERVAL}: 80 tables in the default 100k steps)",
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
    train_parser.add_argument(
        "--tensorboard-log",
        metavar="DIR",
        help="also log to TensorBoard (SB3's tensorboard_log), in DIR/<run folder name>_<n>",
    )
    train_parser.add_argument(
        "--wandb-project",
        metavar="NAME",
        help="also log to Weights & Biases project NAME (its run kept in the run folder's wandb/; offline with "
        "WANDB_MODE=offline); needs the wandb extra",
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
    compare_parser.add_argument(
        "--marl-eval",
        metavar="FILE",
        help="also write the runs' greedy evaluations as marl-eval's JSON (environment -> task -> method -> "
        "seed_N -> step_k), for InstaDeep's marl-eval tools; docs/usage.md",
    )
    compare_parser.set_defaults(func=compare_command)

    push_parser = commands.add_parser(
        "push",
        help="share a run folder on the Hugging Face Hub (model, preset, results, model card, GIF)",
        description="Upload a run folder of sb3-emix train to a Hugging Face Hub model repo, created if absent: "
        "model.zip, preset.json, summary.json, results.json, a model card (README.md) and the GIF. Signs in "
        'with HF_TOKEN or hf auth login. Needs the hub extra (from a clone: pip install -e ".[hub]").',
    )
    push_parser.add_argument("run_dir", metavar="RUN_DIR", help="run folder of sb3-emix train")
    push_parser.add_argument("--repo-id", required=True, help="USER/NAME (or ORGANIZATION/NAME) of the model repo")
    push_parser.add_argument(
        "--private", action="store_true", help="create the repo private (an existing repo keeps its visibility)"
    )
    push_parser.add_argument(
        "--commit-message", help="message of the commit (default: the method, the task and the greedy return)"
    )
    push_parser.add_argument(
        "--dry-run", action="store_true", help="build the folder, print its path and files, upload nothing"
    )
    push_parser.set_defaults(func=push_command)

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
    args.argv = None if argv is None else list(argv)
    _import_from_working_directory()
    try:
        return args.func(args)
    except CLIError as error:
        # One line, so scripts can grep it; env errors can carry multi-line space reprs.
        print("sb3-emix: error: " + " ".join(str(error).split()), file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
