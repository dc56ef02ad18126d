"""Search spaces: the hyperparameters a study samples, per method, and their YAML/JSON files."""

from __future__ import annotations

import inspect
import json
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any, NamedTuple

import optuna
from optuna.distributions import BaseDistribution, CategoricalDistribution, FloatDistribution, IntDistribution

from sb3_emix.emix import EMIX
from sb3_emix.mixers import MIXERS
from sb3_emix.surprise import SURPRISE_UPDATES
from sb3_emix.zoo.presets import METHODS, read_data_file

# Hyperparameters a search space may hold. Model ones are EMIX arguments, policy ones go into
# policy_kwargs; exploration_fraction is SB3 DQN's: exploration_steps = fraction x trial budget,
# so a space stays meaningful when the budget changes.
MODEL_PARAMS = (
    "learning_rate",
    "buffer_size",
    "learning_starts",
    "batch_size",
    "gamma",
    "beta",
    "surprise_update",
    "n_target_mixers",
    "mixer",
    "target_update_interval",
    "exploration_initial_eps",
    "exploration_final_eps",
    "exploration_steps",
    "gradient_steps",
    "max_grad_norm",
)
POLICY_PARAMS = ("agent_hidden_dim", "mixer_embed_dim", "hypernet_dim", "surprise_hidden_dim")
TUNABLE_PARAMS = (*MODEL_PARAMS, *POLICY_PARAMS, "exploration_fraction")
# Values a categorical or fixed parameter may take, where the package has a registry of them.
CHOICES: dict[str, tuple[Any, ...]] = {"mixer": tuple(MIXERS), "surprise_update": SURPRISE_UPDATES}

_COMMON_SPACE: dict[str, BaseDistribution] = {
    "learning_rate": FloatDistribution(1e-4, 3e-3, log=True),
    "exploration_fraction": FloatDistribution(0.05, 0.8),
    "batch_size": CategoricalDistribution([16, 32, 64]),
    "target_update_interval": CategoricalDistribution([50, 100, 200, 400]),
    "mixer_embed_dim": CategoricalDistribution([16, 32, 64]),
}
# The default search space of each method (docs/tuning.md lists it). Only EMIX searches its own
# two settings; the others keep theirs (METHODS) so that a study of QMIX tunes QMIX. VDN's mixer
# is a sum, without the embedding to size.
SEARCH_SPACES: dict[str, dict[str, BaseDistribution]] = {
    "EMIX": {
        **_COMMON_SPACE,
        "beta": FloatDistribution(1e-3, 0.1, log=True),
        "n_target_mixers": IntDistribution(2, 4),
    },
    "QMIX": dict(_COMMON_SPACE),
    "TwinQMIX": dict(_COMMON_SPACE),
    "VDN": {k: v for k, v in _COMMON_SPACE.items() if k != "mixer_embed_dim"},
}
# EMIX's own values of its hyperparameters (read from EMIX, their owner), stored with a study:
# workers whose EMIX has other defaults train differently and are refused, and the best preset
# pins the surprise reading its beta was tuned under.
EMIX_DEFAULTS = {
    name: parameter.default
    for name, parameter in inspect.signature(EMIX.__init__).parameters.items()
    if name in (*MODEL_PARAMS, "train_freq")
}


class TuneError(Exception):
    """A mistake in what a study was asked to do (a bad search-space file, an unreachable storage)."""


class SearchSpace(NamedTuple):
    """
    What a study searches and what it keeps fixed.

    :param distributions: parameter name -> Optuna distribution to sample it from
    :param fixed: parameter name -> value every trial uses
    """

    distributions: dict[str, BaseDistribution]
    fixed: dict[str, Any]


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _number(value: Any, where: str, integer: bool) -> float | int:
    # PyYAML reads 1e-4 (no dot) as a string (YAML 1.1); take it as the number it was meant to be.
    if isinstance(value, str):
        try:
            value = float(value)
        except ValueError:
            pass
    if not _is_number(value) or not math.isfinite(value):
        raise TuneError(f"{where} must be a {'whole ' if integer else ''}number, got {value!r}")
    if integer:
        if value != int(value):
            raise TuneError(f"{where} must be a whole number, got {value!r}")
        return int(value)
    return float(value)


def _check_value(name: str, value: Any, where: str) -> None:
    if name in CHOICES and value not in CHOICES[name]:
        raise TuneError(f"{where}: {value!r} is not allowed for {name}; allowed: {', '.join(map(str, CHOICES[name]))}")


def _distribution(name: str, spec: Mapping[str, Any], where: str) -> BaseDistribution:
    """One parameter's distribution from its file entry, every field checked."""
    kind = spec.get("type")
    fields = {
        "float": {"low", "high", "log", "step"},
        "int": {"low", "high", "log", "step"},
        "categorical": {"choices"},
    }
    if kind not in fields:
        raise TuneError(f"{where}: type must be one of float, int, categorical, got {kind!r}")
    unknown = sorted(set(spec) - fields[kind] - {"type"})
    if unknown:
        raise TuneError(
            f"{where}: unknown fields {unknown} for type {kind}; allowed: {', '.join(sorted(fields[kind]))}"
        )
    if kind == "categorical":
        choices = spec.get("choices")
        if not isinstance(choices, list) or not choices:
            raise TuneError(f"{where}: choices must be a non-empty list, got {choices!r}")
        for choice in choices:
            if not (isinstance(choice, (str, bool)) or _is_number(choice) or choice is None):
                raise TuneError(f"{where}: choices must be numbers, strings, booleans or null, got {choice!r}")
            _check_value(name, choice, where)
        return CategoricalDistribution(choices)
    for key in ("low", "high"):
        if key not in spec:
            raise TuneError(f"{where}: type {kind} needs low and high")
    integer = kind == "int"
    low = _number(spec["low"], f"{where}: low", integer)
    high = _number(spec["high"], f"{where}: high", integer)
    log = spec.get("log", False)
    if not isinstance(log, bool):
        raise TuneError(f"{where}: log must be true or false, got {log!r}")
    step = None if spec.get("step") is None else _number(spec["step"], f"{where}: step", integer)
    if low > high:
        raise TuneError(f"{where}: low ({low}) must not exceed high ({high})")
    if log and low <= 0:
        raise TuneError(f"{where}: log needs low > 0, got {low}")
    if log and step is not None:
        raise TuneError(f"{where}: log and step cannot be used together")
    if step is not None and step <= 0:
        raise TuneError(f"{where}: step must be positive, got {step}")
    if name == "exploration_fraction" and not (0 < low and high <= 1):
        raise TuneError(f"{where}: exploration_fraction must lie in (0, 1], got {low}..{high}")
    if integer:
        return IntDistribution(int(low), int(high), log=log, step=int(step or 1))
    return FloatDistribution(low, high, log=log, step=step)


def read_search_space_file(path: str | os.PathLike) -> dict[str, Any]:
    """
    Parse a search-space file (YAML for ``.yaml``/``.yml``, else JSON) into a mapping; its
    entries are checked by :func:`make_search_space`.

    :param path: the file
    :return: parameter name -> entry
    """
    path = Path(path)
    try:
        data = read_data_file(path, "search-space file")
    except ValueError as error:
        raise TuneError(str(error)) from error
    if not isinstance(data, dict):
        raise TuneError(f"search-space file {path} must hold a mapping of parameter names to entries")
    return data


def make_search_space(
    method: str = "EMIX", overrides: Mapping[str, Any] | str | os.PathLike | None = None
) -> SearchSpace:
    """
    The search space of ``method``: :data:`SEARCH_SPACES`, with ``overrides`` laid over it.

    An override entry is one of: ``{"type": "float", "low": a, "high": b}`` (optional ``log``,
    ``step``); ``{"type": "int", ...}`` likewise; ``{"type": "categorical", "choices": [...]}``
    or just the list of choices; a plain value, which every trial uses (not searched); or
    ``null``, which drops the parameter (the preset's or EMIX's value is used). Names are those
    of :data:`TUNABLE_PARAMS`.

    :param method: a key of :data:`sb3_emix.zoo.presets.METHODS`
    :param overrides: the entries, or the path of a YAML/JSON file holding them
    :return: the checked space
    """
    if method not in SEARCH_SPACES:
        raise TuneError(f"unknown method {method!r}; methods: {', '.join(SEARCH_SPACES)}")
    source = "search space"
    if overrides is not None and not isinstance(overrides, Mapping):
        source = f"search-space file {overrides}"
        overrides = read_search_space_file(overrides)
    distributions = dict(SEARCH_SPACES[method])
    fixed: dict[str, Any] = {}
    for name, entry in (overrides or {}).items():
        where = f"{source}: {name}"
        if name not in TUNABLE_PARAMS:
            raise TuneError(f"{source}: unknown parameter {name!r}; allowed: {', '.join(TUNABLE_PARAMS)}")
        distributions.pop(name, None)
        if entry is None:
            continue
        if isinstance(entry, list):
            entry = {"type": "categorical", "choices": entry}
        if isinstance(entry, dict):
            distributions[name] = _distribution(name, entry, where)
        elif isinstance(entry, (str, bool)) or _is_number(entry):
            _check_value(name, entry, where)
            fixed[name] = entry
        else:
            raise TuneError(f"{where}: an entry is a mapping with a type, a list of choices, a value or null")
    names = set(distributions) | set(fixed)
    if {"exploration_fraction", "exploration_steps"} <= names:
        raise TuneError(f"{source}: give exploration_fraction or exploration_steps, not both")
    return SearchSpace(distributions, fixed)


def search_space_to_jsonable(space: SearchSpace) -> dict[str, Any]:
    """
    ``space`` as JSON values, as stored with the study (workers compare it) and in docs.

    :param space: the search space
    :return: ``{"distributions": {name: Optuna's JSON of it}, "fixed": {...}}``
    """
    return {
        "distributions": {
            k: json.loads(optuna.distributions.distribution_to_json(v)) for k, v in space.distributions.items()
        },
        "fixed": dict(space.fixed),
    }


def suggest(trial: optuna.Trial, name: str, distribution: BaseDistribution) -> Any:
    if isinstance(distribution, FloatDistribution):
        return trial.suggest_float(
            name, distribution.low, distribution.high, log=distribution.log, step=distribution.step
        )
    if isinstance(distribution, IntDistribution):
        return trial.suggest_int(
            name, distribution.low, distribution.high, log=distribution.log, step=distribution.step
        )
    return trial.suggest_categorical(name, distribution.choices)


def trial_model_kwargs(
    base_model_kwargs: Mapping[str, Any], method: str, params: Mapping[str, Any], timesteps: int
) -> dict[str, Any]:
    """
    The ``EMIX`` keyword arguments of a trial: the preset's, then the method's settings
    (:data:`~sb3_emix.zoo.presets.METHODS`), then the trial's values (policy ones into
    ``policy_kwargs``, ``exploration_fraction`` into ``exploration_steps``).

    :param base_model_kwargs: the preset's ``model_kwargs``
    :param method: a key of :data:`~sb3_emix.zoo.presets.METHODS`
    :param params: the trial's sampled and fixed values
    :param timesteps: the trial's budget in joint env steps
    :return: keyword arguments for :class:`~sb3_emix.EMIX`
    """
    kwargs = {**base_model_kwargs, **METHODS[method]}
    policy_kwargs = dict(kwargs.get("policy_kwargs") or {})
    for name, value in params.items():
        if name in POLICY_PARAMS:
            policy_kwargs[name] = value
        elif name == "exploration_fraction":
            kwargs["exploration_steps"] = max(1, round(value * timesteps))
        else:
            kwargs[name] = value
    if policy_kwargs:
        kwargs["policy_kwargs"] = policy_kwargs
    return kwargs
