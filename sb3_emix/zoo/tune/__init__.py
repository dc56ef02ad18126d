"""Hyperparameter search with Optuna, on one machine or many sharing one database.

:func:`optimize` (``sb3-emix tune`` on the command line) runs an Optuna study over a task preset
or a ``module:callable`` env. Each trial trains EMIX with sampled settings; an evaluation callback
(the RL Zoo's ``TrialEvalCallback``) reports the greedy team return during training, the pruner
stops trials that fall behind, and the objective is the return of the last evaluation. Trials live
in an Optuna RDB storage (a SQLite file by default, or any SQLAlchemy URL such as PostgreSQL), so
workers on several machines can share one study, a dead worker's trial is retried, and the same
command run again resumes the study. ``docs/tuning.md`` is the user guide.
"""

try:
    import optuna  # noqa: F401
except ImportError as error:  # an optional extra: say how to get it instead of a bare ImportError
    # sb3-emix is on no registry yet: the extra installs from a clone (as the envs extra does).
    raise ImportError(
        "sb3_emix.zoo.tune needs Optuna: from a clone of sb3-emix, "
        'pip install -e ".[tune]" (or pip install optuna pandas)'
    ) from error

from sb3_emix.zoo.tune.report import best_preset, write_reports
from sb3_emix.zoo.tune.space import (
    SEARCH_SPACES,
    TUNABLE_PARAMS,
    SearchSpace,
    TuneError,
    make_search_space,
    read_search_space_file,
    trial_model_kwargs,
)
from sb3_emix.zoo.tune.storage import open_storage
from sb3_emix.zoo.tune.study import PRUNERS, SAMPLERS, TrialEvalCallback, counted_trials, optimize

__all__ = [
    "PRUNERS",
    "SAMPLERS",
    "SEARCH_SPACES",
    "TUNABLE_PARAMS",
    "SearchSpace",
    "TrialEvalCallback",
    "TuneError",
    "best_preset",
    "counted_trials",
    "make_search_space",
    "open_storage",
    "optimize",
    "read_search_space_file",
    "trial_model_kwargs",
    "write_reports",
]
