"""Share a trained run on the Hugging Face Hub and load it back, as SB3 users do with huggingface_sb3.

:func:`stage_run` builds, from a run folder of ``sb3-emix train``, the folder that is uploaded: the
model, its preset and settings, ``results.json`` and a model card (``README.md``) whose metadata the
Hub reads (library, tags, ``model-index`` with the greedy evaluation), with the run's GIF and
learning curve. :func:`push_to_hub` uploads it with ``huggingface_hub``; :func:`load_from_hub`
downloads a model and loads it.

huggingface_sb3's ``package_to_hub`` does not fit: it needs a registered gymnasium env id, runs an
evaluation and records a video itself, while a run folder already holds its evaluation and GIF.
``huggingface_hub`` is the ``hub`` extra, imported only when a function here needs it.
"""

from __future__ import annotations

import inspect
import json
import shutil
import tempfile
from pathlib import Path
from types import ModuleType
from typing import Any, NamedTuple

from sb3_emix import __version__
from sb3_emix.emix import EMIX
from sb3_emix.utils import atomic_save
from sb3_emix.vec_env import make_team_vec_env
from sb3_emix.zoo.presets import SMAX_ENV, save_preset_file
from sb3_emix.zoo.run import SUMMARY_FILE, RunSummary

MODEL_FILE = "model.zip"
PRESET_FILE = "preset.json"
RESULTS_FILE = "results.json"
CARD_FILE = "README.md"
CURVE_FILE = "learning_curve.png"
# What train names its GIF (policy_episode0_return<R>.gif): a later push removes the earlier one.
GIF_PATTERN = "policy_episode*"
# The Hub files SB3 models under this library name; the sb3_emix tag tells them apart.
LIBRARY_NAME = "stable-baselines3"
BASE_TAGS = ("sb3_emix", "stable-baselines3", "reinforcement-learning", "deep-reinforcement-learning", "multi-agent")


class HubError(ValueError):
    """A run folder or repo id that cannot be pushed, or a push that failed: one line for people."""


class StagedRun(NamedTuple):
    """
    The folder :func:`stage_run` built.

    :param folder: the folder, as it would be uploaded
    :param files: the names of its files, the model card first
    :param summary: the run's summary
    """

    folder: Path
    files: list[str]
    summary: RunSummary


def _huggingface_hub() -> ModuleType:
    """``huggingface_hub``, or an ``ImportError`` of one line that names the extra."""
    try:
        import huggingface_hub
    except ImportError as error:
        # sb3-emix is on no registry yet: the extra installs from a clone (as the tune extra does).
        raise ImportError(
            'sharing on the Hugging Face Hub needs huggingface_hub: from a clone of sb3-emix, pip install -e ".[hub]" '
            "(or pip install huggingface_hub)"
        ) from error
    return huggingface_hub


def check_repo_id(repo_id: str) -> None:
    """
    Check that ``repo_id`` names a model repo as ``USER/NAME`` (or ``ORGANIZATION/NAME``).

    :param repo_id: the repo id
    :raises HubError: it does not
    """
    _huggingface_hub()
    from huggingface_hub.utils import HFValidationError, validate_repo_id

    try:
        validate_repo_id(repo_id)
    except HFValidationError as error:
        raise HubError(f"--repo-id {repo_id!r} is not a Hub repo id: {' '.join(str(error).split())}") from error
    if repo_id.count("/") != 1:
        raise HubError(f"--repo-id {repo_id!r}: give USER/NAME (or ORGANIZATION/NAME), so the model card can name it")


def read_run(run_dir: str | Path) -> RunSummary:
    """
    The summary of a finished run folder, refused in one line where the folder lacks the model or the summary.

    :param run_dir: a run folder of ``sb3-emix train``
    :return: its summary
    :raises HubError: the folder is not a finished run
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise HubError(f"{run_dir} is not a folder: give the run folder of sb3-emix train")
    if not (run_dir / MODEL_FILE).is_file():
        raise HubError(f"{run_dir} holds no {MODEL_FILE}: give the run folder of a finished sb3-emix train")
    try:
        return RunSummary.read(run_dir)
    except ValueError as error:
        raise HubError(str(error)) from error


def env_name(summary: RunSummary) -> str:
    """
    The env's name on the Hub (its tag, the model-index dataset, ``results.json``'s ``env_id``):
    the preset, else the callable of the env spec (``"mymodule:make_env"`` -> ``"make_env"``).

    :param summary: the run's summary
    :return: the name
    """
    return summary.preset or summary.env.rpartition(":")[2]


def results_of(summary: RunSummary) -> dict[str, Any]:
    """
    ``results.json``: the trained model's greedy evaluation, under huggingface_sb3's keys.

    :param summary: the run's summary
    :return: ``env_id`` (:func:`env_name`), ``env`` (the env spec), ``method``, ``mean_reward`` and
        ``std_reward`` (greedy team return), ``n_evaluation_episodes`` (where the summary says),
        ``deterministic`` and, where the env reports wins, ``win_rate``
    """
    results: dict[str, Any] = {
        "env_id": env_name(summary),
        "env": summary.env,
        "method": summary.method,
        "mean_reward": summary.trained_return_mean,
        "std_reward": summary.trained_return_std,
    }
    if summary.settings.get("eval_episodes") is not None:
        results["n_evaluation_episodes"] = summary.settings["eval_episodes"]
    results["deterministic"] = True
    if summary.trained_win_rate is not None:
        results["win_rate"] = summary.trained_win_rate
    return results


def preset_of(summary: RunSummary) -> dict[str, Any]:
    """
    The run's settings as a preset (:data:`~sb3_emix.zoo.presets.PRESETS`' shape), which
    ``sb3-emix train --preset-file`` trains again.

    :param summary: the run's summary
    :return: the preset
    """
    settings = summary.settings
    return {
        "env": summary.env,
        "env_kwargs": settings.get("env_kwargs", {}),
        "team_kwargs": settings.get("team_settings", {}),
        "model_kwargs": settings.get("model_kwargs", {}),
        "timesteps": summary.timesteps,
        "description": f"The settings of the {summary.method} run on {env_name(summary)}, seed {summary.seed}.",
    }


def _tags(summary: RunSummary) -> list[str]:
    # SMAX is JaxMARL's, not a PettingZoo env.
    framework = ["jaxmarl", "smax"] if summary.env == SMAX_ENV else ["pettingzoo"]
    return [*BASE_TAGS, *framework, summary.method, env_name(summary)]


def _evaluation_table(summary: RunSummary) -> str:
    rows = [
        ("before training", summary.untrained_return_mean, summary.untrained_return_std, summary.untrained_win_rate),
        ("after training", summary.trained_return_mean, summary.trained_return_std, summary.trained_win_rate),
    ]
    wins = summary.trained_win_rate is not None
    columns = ["greedy evaluation", "team return", *(["win rate"] if wins else [])]
    lines = ["| " + " | ".join(columns) + " |", "|" + " --- |" * len(columns)]
    for label, mean, std, win_rate in rows:
        if mean is None:  # tune's trials evaluate only the trained model
            continue
        cells = [label, f"{mean:.2f} +/- {std:.2f}"]
        if wins:
            cells.append("" if win_rate is None else f"{100 * win_rate:.1f}%")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _usage(summary: RunSummary, repo_id: str) -> str:
    settings = summary.settings
    defaults = {k: p.default for k, p in inspect.signature(make_team_vec_env).parameters.items()}
    team = {k: v for k, v in settings.get("team_settings", {}).items() if defaults.get(k, v) != v}
    env_args = f"{summary.env!r}, {settings.get('env_kwargs', {})!r}" + (f", team_kwargs={team!r}" if team else "")
    return (
        "from sb3_emix.evaluation import evaluate_team\n"
        "from sb3_emix.zoo.hub import load_from_hub\n"
        "from sb3_emix.zoo.presets import build_team_env\n\n"
        f'model = load_from_hub("{repo_id}")\n'
        f"env = build_team_env({env_args})\n"
        "print(evaluate_team(model, env, n_episodes=10, seed=0).describe())\n"
    )


def _is_network_error(error: BaseException) -> bool:
    """
    Whether ``error`` (or one it was raised from) is a failure to reach the Hub, not a refusal by it.

    :param error: what a Hub call raised
    :return: the answer
    """
    seen: BaseException | None = error
    while seen is not None:
        name = type(seen).__name__
        if isinstance(seen, ConnectionError | TimeoutError) or any(
            k in name for k in ("Connect", "Timeout", "Offline")
        ):
            return True
        seen = seen.__cause__ or seen.__context__
    return False


def _hyperparameters_table(summary: RunSummary) -> str:
    """Every model setting of the run as a Markdown table (RL Zoo's cards list their hyperparameters)."""
    settings = summary.settings.get("model_settings") or summary.settings.get("model_kwargs") or {}
    rows = [f"| `{key}` | `{value}` |" for key, value in settings.items()]
    return "\n".join(["| setting | value |", "| --- | --- |", *rows])


def model_card(summary: RunSummary, repo_id: str, files: list[str]) -> str:
    """
    The model card (``README.md``): YAML metadata the Hub reads, then the run for people.

    :param summary: the run's summary
    :param repo_id: the repo it is pushed to
    :param files: the files beside it (the GIF and learning curve are shown where present)
    :return: the card's text
    """
    hub = _huggingface_hub()
    task = env_name(summary)
    # The Hub's RL leaderboards read mean_reward as "mean +/- std" (huggingface_sb3's form).
    metrics = [("mean_reward", f"{summary.trained_return_mean:.2f} +/- {summary.trained_return_std:.2f}")]
    if summary.trained_win_rate is not None:
        metrics.append(("win_rate", summary.trained_win_rate))
    eval_results = [
        hub.EvalResult(
            task_type="reinforcement-learning",
            task_name="reinforcement-learning",
            dataset_type=task,
            dataset_name=task,
            metric_type=name,
            metric_name=name,
            metric_value=value,
            verified=False,
        )
        for name, value in metrics
    ]
    data = hub.ModelCardData(
        library_name=LIBRARY_NAME, tags=_tags(summary), model_name=summary.method, eval_results=eval_results
    )
    gif = next((name for name in files if name.endswith(".gif")), None)
    episodes = summary.settings.get("eval_episodes")
    body = [
        f"# {summary.method} on {task}",
        "",
        f"A team of **{summary.method}** agents for **{task}** (env `{summary.env}`), trained with sb3_emix "
        "(EMIX, QMIX, TwinQMIX and VDN for cooperative multi-agent RL with Stable-Baselines3's API) for "
        f"{summary.timesteps:,} joint env steps, {summary.n_updates:,} gradient steps, seed {summary.seed}.",
        "",
    ]
    if gif:
        body += [f"![A greedy episode]({gif})", ""]
    body += [
        "## Evaluation",
        "",
        f"Greedy (deterministic) team return{' and win rate' if summary.trained_win_rate is not None else ''}"
        + (f" over {episodes} episodes" if episodes else "")
        + f", the same seeded episodes before and after training (`{RESULTS_FILE}`):",
        "",
        _evaluation_table(summary),
        "",
    ]
    if CURVE_FILE in files:
        body += [f"![Learning curve]({CURVE_FILE})", ""]
    body += ["## Hyperparameters", "", _hyperparameters_table(summary), ""]
    body += [
        "## Usage",
        "",
        'With sb3_emix and its hub extra (in a clone of sb3-emix: `pip install -e ".[hub]"`):',
        "",
        "```python",
        _usage(summary, repo_id) + "```",
        "",
        "## Training",
        "",
        "```bash",
        (summary.command or f"sb3-emix train --preset-file {PRESET_FILE} --seed {summary.seed}"),
        "```",
        "",
        f"`{PRESET_FILE}` holds the env and the settings (`sb3-emix train --preset-file {PRESET_FILE} "
        f"--seed {summary.seed}` trains the same again); `{SUMMARY_FILE}` every setting of the run and both "
        "evaluations.",
        "",
    ]
    return f"---\n{data.to_yaml()}\n---\n\n" + "\n".join(body)


def _write_text(path: Path, text: str) -> Path:
    return atomic_save(path, lambda file: file.write(text.encode()), path.suffix.lstrip("."))


def stage_run(run_dir: str | Path, repo_id: str, folder: str | Path | None = None) -> StagedRun:
    """
    Build the folder that :func:`push_to_hub` uploads: ``model.zip``, ``summary.json`` (every
    setting and both evaluations), ``preset.json`` (:func:`preset_of`), ``results.json``
    (:func:`results_of`), the run's GIF and learning curve where it has them, and the model card
    ``README.md`` (:func:`model_card`).

    :param run_dir: a run folder of ``sb3-emix train`` (``model.zip`` and ``summary.json``)
    :param repo_id: the repo it is for, ``USER/NAME`` (the model card names it)
    :param folder: where to build it, created if absent (``None``: a new temporary folder, left for
        the caller)
    :return: the folder and its files
    :raises HubError: the run folder or the repo id cannot be pushed
    """
    run_dir = Path(run_dir)
    summary = read_run(run_dir)
    check_repo_id(repo_id)
    out = Path(tempfile.mkdtemp(prefix="sb3-emix-hub-")) if folder is None else Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    files = [MODEL_FILE, SUMMARY_FILE]
    for name in files:
        shutil.copyfile(run_dir / name, out / name)
    save_preset_file(preset_of(summary), out / PRESET_FILE)
    _write_text(out / RESULTS_FILE, json.dumps(results_of(summary), indent=2) + "\n")
    files += [PRESET_FILE, RESULTS_FILE]
    for name in (summary.gif, CURVE_FILE):
        if name and (run_dir / name).is_file():
            shutil.copyfile(run_dir / name, out / name)
            files.append(name)
    _write_text(out / CARD_FILE, model_card(summary, repo_id, files))
    return StagedRun(out, [CARD_FILE, *files], summary)


def push_to_hub(
    run_dir: str | Path,
    repo_id: str,
    private: bool = False,
    commit_message: str | None = None,
    token: str | None = None,
) -> str:
    """
    Upload a run folder to the Hub as a model repo (:func:`stage_run`'s folder), creating the
    repo where it does not exist.

    :param run_dir: a run folder of ``sb3-emix train``
    :param repo_id: ``USER/NAME`` (or ``ORGANIZATION/NAME``)
    :param private: create the repo private (an existing repo keeps its visibility)
    :param commit_message: the commit's message (default: says the method, the task and the return)
    :param token: a Hub token with write access (``None``: ``HF_TOKEN`` or the one ``hf auth login`` stored)
    :return: the repo's URL
    :raises HubError: the run cannot be pushed, or the Hub refused or could not be reached
    """
    hub = _huggingface_hub()
    with tempfile.TemporaryDirectory(prefix="sb3-emix-hub-") as folder:
        staged = stage_run(run_dir, repo_id, folder)
        summary = staged.summary
        message = commit_message or (
            f"{summary.method} on {env_name(summary)}: greedy team return {summary.trained_return_mean:.2f} (sb3-emix)"
        )
        api = hub.HfApi(token=token)
        try:
            url = api.create_repo(repo_id, private=private, exist_ok=True, repo_type="model")
            # A new run's GIF has another name (its return): the earlier one would stay beside it.
            api.upload_folder(
                repo_id=repo_id,
                folder_path=staged.folder,
                commit_message=message,
                repo_type="model",
                delete_patterns=[GIF_PATTERN],
            )
        except Exception as error:  # HTTP, auth and connection errors: requests' or httpx's, by version
            hint = (
                "the Hub could not be reached: check the network connection (or HF_HUB_OFFLINE)"
                if _is_network_error(error)
                else "a token with write access: hf auth login, or HF_TOKEN"
            )
            raise HubError(
                f"cannot push to {repo_id}: {type(error).__name__}: {' '.join(str(error).split())[:300]} ({hint})"
            ) from error
    return str(url)


def load_from_hub(
    repo_id: str,
    filename: str = MODEL_FILE,
    revision: str | None = None,
    env: Any = None,
    device: str = "auto",
    **kwargs: Any,
) -> EMIX:
    """
    Download a model pushed by :func:`push_to_hub` (or ``sb3-emix push``) and load it.

    :param repo_id: ``USER/NAME`` on the Hub
    :param filename: the model file in the repo
    :param revision: a branch, tag or commit (``None``: the default branch)
    :param env: the env to load it on, as for :meth:`EMIX.load` (``None``: none; ``predict`` and
        :func:`~sb3_emix.evaluation.evaluate_team` take a team VecEnv built from the repo's
        ``preset.json``)
    :param device: torch device
    :param kwargs: further keyword arguments of :meth:`EMIX.load` (it loads with ``safe=True``:
        nothing in the download is unpickled)
    :return: the model
    """
    hub = _huggingface_hub()
    path = hub.hf_hub_download(
        repo_id=repo_id, filename=filename, revision=revision, library_name="sb3_emix", library_version=__version__
    )
    # Never unpickle a download: its pickled entries could run code (sb3_emix.safe_load).
    return EMIX.load(path, env=env, device=device, safe=True, **kwargs)
