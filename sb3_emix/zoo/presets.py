"""Per-task settings for EMIX: the env to build and the hyperparameters to train it with.

The presets are data: one YAML file per task family in ``sb3_emix/zoo/hyperparams/`` (RL Zoo's
convention), read and checked here into :data:`PRESETS`. Each is a plain dict, usable from Python
without the CLI::

    from sb3_emix import EMIX
    from sb3_emix.zoo.presets import build_team_env, get_preset

    preset = get_preset("simple_spread")
    env = build_team_env("simple_spread")
    model = EMIX("MlpPolicy", env, **preset["model_kwargs"])
    model.learn(preset["timesteps"])

Keys: ``"env"`` (``"module:callable"`` returning a PettingZoo ParallelEnv), ``"env_kwargs"``
(its keyword arguments), ``"team_kwargs"`` (env settings: keyword arguments of
:func:`~sb3_emix.make_team_vec_env`, e.g. ``reward_aggregation``), ``"model_kwargs"`` (the model's
hyperparameters: keyword arguments of :class:`~sb3_emix.EMIX`), ``"timesteps"`` (joint env steps to
train for) and ``"description"`` (what the task asks). Env settings and model settings are apart,
as the RL Zoo keeps ``n_envs`` and wrappers apart from the hyperparameters.

A preset can also live in a JSON or YAML file of its own, of the same shape (:func:`load_preset_file`,
:func:`save_preset_file`; ``sb3-emix train --preset-file``), e.g. the best trial that
``sb3-emix tune`` found. Classes (``policy_kwargs``' ``optimizer_class``) are written there as
``"module:attribute"`` strings.
"""

from __future__ import annotations

import copy
import importlib
import inspect
import json
import os
from pathlib import Path
from typing import Any

import yaml
from pettingzoo.utils.env import ParallelEnv
from stable_baselines3.common.vec_env import VecEnv

from sb3_emix.emix import EMIX
from sb3_emix.utils import atomic_save
from sb3_emix.vec_env import as_team_vec_env, make_team_vec_env

# Joint env steps of a run whose preset does not say (``--env`` without ``--preset``).
DEFAULT_TIMESTEPS = 100_000
# The keys of a preset, in the order a preset file lists them.
PRESET_KEYS = ("env", "env_kwargs", "team_kwargs", "model_kwargs", "timesteps", "description")
# EMIX arguments a preset's model_kwargs may not set: the run's own (seed, device, verbose) and
# the team env's settings, which belong in team_kwargs (one owner per setting).
NOT_MODEL_KWARGS = ("policy", "env", "seed", "device", "verbose", "_init_setup_model", "n_envs", "num_cpus")
# The keyword arguments of make_team_vec_env a preset's team_kwargs may set (the CLI sets the copies).
TEAM_KWARGS = ("black_death", "reward_aggregation")

# The paper's methods as settings of EMIX (docs/algorithm.md, "Ablations").
METHODS: dict[str, dict[str, Any]] = {
    "EMIX": {"beta": 0.01, "n_target_mixers": 2},
    "QMIX": {"beta": 0.0, "n_target_mixers": 1},
    "TwinQMIX": {"beta": 0.0, "n_target_mixers": 2},
    "VDN": {"mixer": "vdn", "beta": 0.0, "n_target_mixers": 1},
}


def method_name(settings: dict[str, Any]) -> str:
    """
    The paper's name for a set of EMIX settings (:data:`METHODS`), for titles and summaries.

    :param settings: EMIX settings with at least ``beta``, ``n_target_mixers`` and ``mixer``
    :return: ``"EMIX"``, ``"QMIX"``, ``"TwinQMIX"`` or ``"VDN"``; other combinations get the
        closest name and the settings that differ, e.g. ``"EMIX (beta=0.1)"``
    """
    if settings["beta"] > 0:
        name = "EMIX"
    elif settings["mixer"] == "vdn":
        name = "VDN"
    else:
        name = "QMIX" if settings["n_target_mixers"] == 1 else "TwinQMIX"
    differ = {k: settings[k] for k, v in METHODS[name].items() if settings[k] != v}
    return name + (f" ({', '.join(f'{k}={v}' for k, v in differ.items())})" if differ else "")


# The preset files, one per task family (RL Zoo's hyperparams/<algo>.yml), in the order
# `sb3-emix presets` lists them.
HYPERPARAMS_DIR = Path(__file__).resolve().parent / "hyperparams"
FAMILIES = ("mpe", "lbf", "rware", "smax", "matrix_games")
SMAX_ENV = "sb3_emix.envs:smax"
# JaxMARL's QMIX (baselines/QLearning/config/alg/qmix_rnn_smax.yaml) samples 16 real transitions
# per env step collected: the least the SMAX presets feed their learner.
SMAX_REPLAY_RATIO = 16


def _load_presets() -> dict[str, dict[str, Any]]:
    presets: dict[str, dict[str, Any]] = {}
    for family in FAMILIES:
        path = HYPERPARAMS_DIR / f"{family}.yml"
        table = read_data_file(path, "preset file")
        for name, preset in table.items():
            if name in presets:
                raise ValueError(f"preset file {path}: {name!r} is also in another family's file")
            # check_preset completes a copy: a YAML alias's shared mapping is not shared after it.
            presets[name] = check_preset(preset, f"{path}: {name}")
    return presets


def get_preset(name: str) -> dict[str, Any]:
    """
    A copy of the preset ``name`` (changing it does not change :data:`PRESETS`).

    :param name: preset name, one of :data:`PRESETS`
    :return: the preset dict
    """
    if name not in PRESETS:
        raise KeyError(f"Unknown preset {name!r}; available presets: {', '.join(PRESETS)}")
    # deepcopy keeps the optimizer class itself (classes are copied by reference).
    return copy.deepcopy(PRESETS[name])


def load_callable(spec: str) -> Any:
    """
    Import ``"package.module:attribute"`` and return the attribute.

    :param spec: ``"module:callable"``, e.g. ``"sb3_emix.envs:simple_spread"``
    :return: the attribute
    """
    module_name, sep, attr = spec.partition(":")
    if not sep or not module_name or not attr:
        raise ValueError(
            f"Env spec {spec!r} is not of the form 'module:callable' (nor a preset name: {', '.join(PRESETS)})"
        )
    try:
        module = importlib.import_module(module_name)
    except ImportError as error:
        raise ImportError(f"Cannot import module {module_name!r} of env spec {spec!r}: {error}") from error
    target: Any = module
    for part in attr.split("."):
        if not hasattr(target, part):
            raise AttributeError(f"Module {module_name!r} has no attribute {attr!r} (env spec {spec!r})")
        target = getattr(target, part)
    return target


def make_env(
    preset_or_spec: str, env_kwargs: dict[str, Any] | None = None, allow_vec_env: bool = False
) -> ParallelEnv | VecEnv:
    """
    Build a PettingZoo ParallelEnv from a preset name or a ``"module:callable"`` spec.

    :param preset_or_spec: a name in :data:`PRESETS` (its ``env_kwargs`` are the defaults) or a
        ``"module:callable"`` that returns a ParallelEnv
    :param env_kwargs: keyword arguments for the callable, merged over the preset's
    :param allow_vec_env: also accept a team VecEnv (SMAX's copies; :func:`build_team_env`)
    :return: the env
    """
    kwargs = dict(env_kwargs or {})
    if preset_or_spec in PRESETS:
        preset = PRESETS[preset_or_spec]
        spec, kwargs = preset["env"], {**preset["env_kwargs"], **kwargs}
    else:
        spec = preset_or_spec
    factory = load_callable(spec)
    if not callable(factory):
        raise TypeError(f"{spec!r} is a {type(factory).__name__}, not a callable returning a ParallelEnv")
    env = factory(**kwargs)
    if allow_vec_env and isinstance(env, VecEnv):
        return env
    if not isinstance(env, ParallelEnv):
        if isinstance(env, VecEnv):
            raise TypeError(
                f"{spec!r} builds a VecEnv of its own copies (n_envs), not a ParallelEnv: "
                "build it with build_team_env, or pass it to EMIX as it is"
            )
        raise TypeError(
            f"{spec!r} returned a {type(env).__name__}, not a PettingZoo ParallelEnv. For an AEC env, "
            "point at its parallel_env constructor instead."
        )
    return env


def builds_copies(preset_or_spec: str) -> bool:
    """
    Whether the env of a preset or spec is a team VecEnv that builds its copies itself (its
    callable takes ``n_envs``, as SMAX's does), rather than a ParallelEnv.

    :param preset_or_spec: a name in :data:`PRESETS` or a ``"module:callable"`` spec
    :return: the answer
    """
    spec = PRESETS[preset_or_spec]["env"] if preset_or_spec in PRESETS else preset_or_spec
    return "n_envs" in inspect.signature(load_callable(spec)).parameters


def build_team_env(
    preset_or_spec: str,
    env_kwargs: dict[str, Any] | None = None,
    n_envs: int | None = None,
    num_cpus: int = 0,
    team_kwargs: dict[str, Any] | None = None,
) -> VecEnv:
    """
    The team VecEnv of a preset or env spec, for the CLI, tuning and the benchmarks alike: a
    ParallelEnv is wrapped by :func:`~sb3_emix.make_team_vec_env` with the preset's
    ``team_kwargs``; a callable that builds a team VecEnv itself (SMAX's batched copies) gets
    the copies as its ``n_envs`` argument.

    :param preset_or_spec: a name in :data:`PRESETS` or a ``"module:callable"`` spec
    :param env_kwargs: keyword arguments for the callable, merged over the preset's
    :param n_envs: env copies (``None``: the preset's, else 1)
    :param num_cpus: worker processes for the copies of a ParallelEnv
    :param team_kwargs: team settings (``None``: the preset's, else the defaults)
    :return: the team VecEnv
    """
    kwargs = dict(env_kwargs or {})
    if team_kwargs is None:
        team_kwargs = PRESETS[preset_or_spec]["team_kwargs"] if preset_or_spec in PRESETS else {}
    if builds_copies(preset_or_spec):
        if n_envs is not None:
            kwargs["n_envs"] = n_envs
        env = make_env(preset_or_spec, kwargs, allow_vec_env=True)
        return as_team_vec_env(env, **team_kwargs)
    return make_team_vec_env(make_env(preset_or_spec, kwargs), n_envs or 1, num_cpus, **team_kwargs)


def complete_preset(preset: dict[str, Any]) -> dict[str, Any]:
    """
    A copy of ``preset`` with every key of :data:`PRESET_KEYS`: the missing ones get empty
    kwargs, :data:`DEFAULT_TIMESTEPS` and an empty description.

    :param preset: a dict with at least ``"env"``
    :return: the completed copy
    """
    defaults: dict[str, Any] = {
        "env_kwargs": {},
        "team_kwargs": {},
        "model_kwargs": {},
        "timesteps": DEFAULT_TIMESTEPS,
        "description": "",
    }
    return {**defaults, **copy.deepcopy(preset)}


def jsonable(value: Any, strict: bool = False) -> Any:
    """
    Settings (a preset, a run's settings, a trial's) as plain JSON values: classes become
    ``"module:attribute"`` strings, which :func:`load_preset_file` imports back; tuples become lists.

    :param value: the settings or a value inside them
    :param strict: refuse any other value (a preset file must load back), rather than write its ``repr``
    :return: the JSON-compatible copy
    :raises TypeError: with ``strict``, a value that cannot be written
    """
    if isinstance(value, dict):
        return {str(k): jsonable(v, strict) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v, strict) for v in value]
    if isinstance(value, type):
        return f"{value.__module__}:{value.__qualname__}"
    if isinstance(value, (str, int, float, bool)) or value is None:
        return value
    if strict:
        raise TypeError(f"{value!r} ({type(value).__name__}) cannot be written to a preset file")
    return repr(value)


def _import_classes(value: Any, where: str) -> Any:
    # Only keys named *_class hold classes (SB3's convention: optimizer_class, replay_buffer_class),
    # so a string elsewhere (an env id, a mixer name) is never mistaken for an import path.
    if isinstance(value, dict):
        out = {}
        for key, item in value.items():
            if key.endswith("_class") and isinstance(item, str):
                spec = item if ":" in item else ":".join(item.rsplit(".", 1))
                try:
                    out[key] = load_callable(spec)
                except (ImportError, AttributeError, ValueError) as error:
                    raise ValueError(f"{where}.{key}: cannot import {item!r}: {error}") from error
            else:
                out[key] = _import_classes(item, f"{where}.{key}")
        return out
    return value


def _check_kwargs(preset: dict[str, Any], key: str, allowed: list[str], where: str, hint: str) -> None:
    kwargs = preset[key]
    if not isinstance(kwargs, dict):
        raise ValueError(f"preset file {where}: {key} must be a mapping, got {type(kwargs).__name__}")
    unknown = sorted(set(kwargs) - set(allowed))
    if unknown:
        raise ValueError(f"preset file {where}: {key} has unknown keys {unknown}; {hint}: {', '.join(allowed)}")


def read_data_file(path: Path, what: str) -> Any:
    """
    Parse a YAML (``.yaml``/``.yml``) or JSON (any other name) file, with errors of one line
    that name the file.

    :param path: the file
    :param what: what the file is, for the messages (``"preset file"``)
    :return: the parsed data, not yet checked
    :raises ValueError: the file cannot be read or parsed
    """
    try:
        text = path.read_text()
    except OSError as error:
        raise ValueError(f"cannot read {what} {path}: {error.strerror}") from error
    yaml_file = path.suffix.lower() in (".yaml", ".yml")
    try:
        return yaml.safe_load(text) if yaml_file else json.loads(text)
    except Exception as error:  # yaml.YAMLError or json.JSONDecodeError, both with a position
        raise ValueError(f"{what} {path} cannot be parsed: {' '.join(str(error).split())}") from error


def check_preset(preset: Any, where: str) -> dict[str, Any]:
    """
    Check a preset read from a file and complete it: only :data:`PRESET_KEYS`, ``"env"`` given,
    ``model_kwargs`` only ``EMIX``'s arguments, ``team_kwargs`` only ``make_team_vec_env``'s.

    :param preset: the parsed data
    :param where: the file (and the preset's name in it), for the messages
    :return: the preset, completed by :func:`complete_preset`, with classes imported and
        ``train_freq`` as the tuple SB3 takes
    :raises ValueError: what is wrong, in one line that names ``where``
    """
    if not isinstance(preset, dict):
        raise ValueError(f"preset file {where} must hold a mapping with keys {', '.join(PRESET_KEYS)}")
    unknown = sorted(set(preset) - set(PRESET_KEYS))
    if unknown:
        raise ValueError(f"preset file {where}: unknown keys {unknown}; a preset has {', '.join(PRESET_KEYS)}")
    if not isinstance(preset.get("env"), str):
        raise ValueError(f"preset file {where}: 'env' must be a 'module:callable' string, got {preset.get('env')!r}")
    preset = complete_preset(preset)
    if not isinstance(preset["env_kwargs"], dict):
        raise ValueError(f"preset file {where}: env_kwargs must be a mapping")
    model_args = [n for n in inspect.signature(EMIX.__init__).parameters if n != "self" and n not in NOT_MODEL_KWARGS]
    _check_kwargs(preset, "model_kwargs", model_args, where, "EMIX's arguments are")
    _check_kwargs(preset, "team_kwargs", list(TEAM_KWARGS), where, "team settings are")
    timesteps = preset["timesteps"]
    if not isinstance(timesteps, int) or isinstance(timesteps, bool) or timesteps < 1:
        raise ValueError(f"preset file {where}: timesteps must be a positive integer, got {timesteps!r}")
    preset["model_kwargs"] = _import_classes(preset["model_kwargs"], "model_kwargs")
    if isinstance(preset["model_kwargs"].get("train_freq"), list):  # YAML and JSON have no tuples
        preset["model_kwargs"]["train_freq"] = tuple(preset["model_kwargs"]["train_freq"])
    return preset


def load_preset_file(path: str | os.PathLike) -> dict[str, Any]:
    """
    Read a preset from a JSON (``.json``) or YAML (``.yaml``/``.yml``) file of the shape of one
    entry of :data:`PRESETS`, and check it (:func:`check_preset`).

    :param path: the file
    :return: the preset, completed by :func:`complete_preset`, with classes imported
    """
    path = Path(path)
    return check_preset(read_data_file(path, "preset file"), str(path))


def save_preset_file(preset: dict[str, Any], path: str | os.PathLike) -> Path:
    """
    Write ``preset`` to a JSON file (YAML for a ``.yaml``/``.yml`` path) that
    :func:`load_preset_file` and ``sb3-emix train --preset-file`` read; atomically, so a
    reader never sees half a file.

    :param preset: a preset dict (classes are written as ``"module:attribute"``)
    :param path: the file
    :return: the path written
    """
    path = Path(path)
    data = jsonable({key: preset[key] for key in PRESET_KEYS if key in preset}, strict=True)
    if path.suffix.lower() in (".yaml", ".yml"):
        text = yaml.safe_dump(data, sort_keys=False)
    else:
        text = json.dumps(data, indent=2) + "\n"
    return atomic_save(path, lambda file: file.write(text.encode()), path.suffix.lstrip(".") or "json")


# Every preset, by name: the files of HYPERPARAMS_DIR, checked as a preset file is.
PRESETS: dict[str, dict[str, Any]] = _load_presets()
# The SMAX maps with a preset: the paper's Table 1 maps that SMAX has, then SMACv2-style scenarios.
SMAX_MAPS = tuple(p["env_kwargs"]["map_name"] for p in PRESETS.values() if p["env"] == SMAX_ENV)
