"""A study's reports: the best trial as a preset file, the trials as CSV, and Optuna's plots."""

from __future__ import annotations

import json
import os
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import optuna
from optuna.trial import TrialState

from sb3_emix.zoo.presets import method_name, save_preset_file
from sb3_emix.zoo.tune.space import trial_model_kwargs
from sb3_emix.zoo.tune.storage import quiet_experimental


def best_preset(study: optuna.Study) -> dict[str, Any]:
    """
    The best trial's settings as a preset (the shape of :data:`~sb3_emix.zoo.presets.PRESETS`, with
    classes as ``"module:attribute"`` strings), built from what the storage holds, so any
    machine with access to the study can write it.

    :param study: a study run by :func:`~sb3_emix.zoo.tune.optimize`, with at least one complete trial
    :return: the preset; ``timesteps`` is the per-trial budget the settings were found with
    """
    settings = study.user_attrs["settings"]
    trial = study.best_trial
    params = {**trial.params, **settings["search_space"]["fixed"]}
    model_kwargs = trial_model_kwargs(settings["model_kwargs"], settings["method"], params, settings["timesteps"])
    defaults = settings["emix_defaults"]
    if model_kwargs.get("beta", defaults["beta"]) > 0:
        # The tuned beta weighs the energy of one reading of the surprise term: keep that reading
        # should EMIX's default change.
        model_kwargs.setdefault("surprise_update", defaults["surprise_update"])
    method = method_name({**defaults, **model_kwargs})
    return {
        "env": settings["env"],
        "env_kwargs": settings["env_kwargs"],
        "team_kwargs": settings["team_kwargs"],
        "model_kwargs": model_kwargs,
        "timesteps": settings["timesteps"],
        "description": (
            f"Trial {trial.number} of Optuna study {study.study_name!r}, the best of "
            f"{len(study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)))} complete: {method}, greedy "
            f"team return {trial.value:.4g} after {settings['timesteps']:,} steps (seed {settings['seed']})."
        ),
    }


def trial_colours(n: int) -> list[tuple[float, float, float, float]]:
    """
    Colours for ``n`` trials' lines, the most distinct first: the ten hues of matplotlib's
    qualitative ``tab10``, then their paler halves from ``tab20``, then again from the first.

    :param n: the number of lines
    :return: one RGBA colour per line
    """
    from matplotlib import colormaps

    tab20 = colormaps["tab20"]
    # tab20 pairs each tab10 hue (even index) with a paler one (odd index): Optuna colours trial i
    # with tab20(i), so trials 0 and 1 were two blues.
    order = [*range(0, 20, 2), *range(1, 20, 2)]
    return [tab20(order[i % 20]) for i in range(n)]


def plot_intermediate_values(study: optuna.Study) -> Any:
    """
    Optuna's plot of every trial's intermediate values, each trial in a colour of its own
    (:func:`trial_colours`).

    :param study: the study
    :return: the matplotlib ``Axes``
    """
    from optuna.visualization import matplotlib as optuna_plots

    with quiet_experimental():
        ax = optuna_plots.plot_intermediate_values(study)
    for line, colour in zip(ax.lines, trial_colours(len(ax.lines))):
        line.set_color(colour)
    if ax.get_legend() is not None:  # a legend copies the colours it was drawn with: draw it again
        ax.legend(bbox_to_anchor=(1.05, 1), loc="upper left", borderaxespad=0.0)
    return ax


def write_reports(
    study: optuna.Study, out_dir: str | os.PathLike, wall_time_s: float | None = None, storage_url: str | None = None
) -> dict[str, Path]:
    """
    Write a study's reports: ``trials.csv`` (``Study.trials_dataframe``), ``best_preset.json``,
    ``optimization_history.png``, ``param_importances.png`` (needs two complete trials),
    ``intermediate_values.png`` (each trial's evaluations) and ``study.json``.

    :param study: the study
    :param out_dir: the folder
    :param wall_time_s: seconds the calling command ran, for ``study.json``
    :param storage_url: the storage, password hidden, for ``study.json``
    :return: file name -> path of what was written
    """
    import matplotlib

    matplotlib.use("Agg")  # no display on servers and CI
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator
    from optuna.visualization import matplotlib as optuna_plots

    out_dir = Path(out_dir)
    written: dict[str, Path] = {}
    trials = study.get_trials(deepcopy=False)
    complete = [t for t in trials if t.state == TrialState.COMPLETE]
    if trials:
        study.trials_dataframe().to_csv(out_dir / "trials.csv", index=False)
        written["trials.csv"] = out_dir / "trials.csv"
    if complete:
        written["best_preset.json"] = save_preset_file(best_preset(study), out_dir / "best_preset.json")

    plots: dict[str, Any] = {
        "optimization_history.png": optuna_plots.plot_optimization_history,
        "intermediate_values.png": plot_intermediate_values,
    }
    if len(complete) >= 2 and study.user_attrs["settings"]["search_space"]["distributions"]:
        # PED-ANOVA needs neither scikit-learn (fANOVA does) nor many trials.
        with quiet_experimental():
            evaluator = optuna.importance.PedAnovaImportanceEvaluator()
        plots["param_importances.png"] = lambda s: optuna_plots.plot_param_importances(s, evaluator=evaluator)
    with quiet_experimental():
        for name, plot in plots.items():
            if not complete:
                break
            try:
                with warnings.catch_warnings(record=True) as caught:
                    warnings.simplefilter("always", UserWarning)
                    ax = plot(study)
            except (ValueError, RuntimeError, ZeroDivisionError) as error:
                # Importances of parameters that never varied, and the like: the other reports stand.
                print(f"sb3-emix tune: {name} not written: {error}")
                plt.close("all")
                continue
            for warning in caught:
                # Said once, beside the plot it concerns (PED-ANOVA on few trials: "importances will be equal").
                print(f"sb3-emix tune: {name}: {warning.message}")
            if name in ("optimization_history.png", "intermediate_values.png"):
                # Trial numbers and joint env steps are whole numbers: no 1.5 on the axis.
                ax.xaxis.set_major_locator(MaxNLocator(integer=True))
            ax.figure.tight_layout()
            ax.figure.savefig(out_dir / name, dpi=100)
            plt.close(ax.figure)
            written[name] = out_dir / name

    states = {state.name.lower(): sum(1 for t in trials if t.state == state) for state in TrialState}
    summary: dict[str, Any] = {
        "study_name": study.study_name,
        "storage": storage_url,
        "trials": states,
        "wall_time_s": None if wall_time_s is None else round(wall_time_s, 1),
        "settings": study.user_attrs.get("settings"),
    }
    if complete:
        best = study.best_trial
        summary.update(best_trial=best.number, best_value=best.value, best_params=best.params)
        durations = [t.duration.total_seconds() for t in complete if t.duration is not None]
        summary["trial_time_s"] = {"mean": round(float(np.mean(durations)), 1), "total": round(sum(durations), 1)}
    (out_dir / "study.json").write_text(json.dumps(summary, indent=2, default=str) + "\n")
    written["study.json"] = out_dir / "study.json"
    return written
