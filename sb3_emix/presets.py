"""Per-task settings for EMIX: the env to build and the hyperparameters to train it with.

Each preset is a plain dict, usable from Python without the CLI::

    from sb3_emix import EMIX
    from sb3_emix.presets import build_team_env, get_preset

    preset = get_preset("simple_spread")
    env = build_team_env("simple_spread")
    model = EMIX("MlpPolicy", env, **preset["model_kwargs"])
    model.learn(preset["timesteps"])

Keys: ``"env"`` (``"module:callable"`` returning a PettingZoo ParallelEnv), ``"env_kwargs"``
(its keyword arguments), ``"team_kwargs"`` (env settings: keyword arguments of
:func:`~sb3_emix.make_team_vec_env`, e.g. ``reward_aggregation``), ``"model_kwargs"`` (the model's
hyperparameters: keyword arguments of :class:`~sb3_emix.EMIX`), ``"timesteps"`` (joint env steps to
train for) and ``"description"``. Env settings and model settings are apart, as the RL Zoo keeps
``n_envs`` and wrappers apart from the hyperparameters.

A preset can also live in a JSON or YAML file of the same shape (:func:`load_preset_file`,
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

import torch as th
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


# SMAX maps with a preset: those of the paper's Table 1 that SMAX has, smallest first.
SMAX_MAPS = ("3m", "8m", "2s3z", "3s5z", "3s_vs_5z", "5m_vs_6m", "10m_vs_11m")
# JaxMARL's QMIX (baselines/QLearning/config/alg/qmix_rnn_smax.yaml) samples 16 real transitions
# per env step collected: the least the SMAX presets feed their learner.
SMAX_REPLAY_RATIO = 16
SMAX_N_ENVS = 16
# Rounds of 64 collected episodes, each followed by 36 gradient steps of 32 episodes: about 18 real
# sampled transitions per env step whatever the episode length. Chosen by a probe over bigger
# batches (benchmarks/results/smax_cadence/PLAN.md); epsilon over 100k steps is about 3,900
# gradient steps on 3m, JaxMARL's count (PyMARL's is about 2,000).
SMAX_CADENCE = {"train_freq": (64, "episode"), "gradient_steps": 36, "batch_size": 32, "exploration_steps": 100_000}


def smax_preset(map_name: str) -> dict[str, Any]:
    """
    The preset of an SMAX map: EMIX's defaults (the paper's hyperparameters) fed the anchors' data.

    :param map_name: an SMAX map (:data:`SMAX_MAPS`)
    :return: the preset dict
    """
    return {
        "env": "sb3_emix.envs:smax",
        "env_kwargs": {"map_name": map_name, "n_envs": SMAX_N_ENVS},
        "team_kwargs": {},
        "model_kwargs": dict(SMAX_CADENCE),
        "timesteps": 1_000_000,
        "description": (
            f"SMAX {map_name} (JaxMARL's SMAC in JAX) against the heuristic enemies, {SMAX_N_ENVS} copies; "
            "the paper's hyperparameters, 36 gradient steps of 32 episodes after every 64 collected episodes "
            "(about 18 real sampled transitions per env step); greedy win rate reported. Needs the smax extra."
        ),
    }


# mpe2's other cooperative tasks: every agent receives the same reward, so the team reward is
# that reward ("mean"). The env, its keyword arguments and what the task asks of the team.
MPE2_COOPERATIVE: dict[str, tuple[str, dict[str, Any], str]] = {
    "simple_reference": (
        "sb3_emix.envs:mpe2_env",
        {"task": "simple_reference", "local_ratio": 0.0},
        "2 agents, each knows the other's goal landmark and must tell it (10 words) while moving to its own",
    ),
    "simple_speaker_listener": (
        "sb3_emix.envs:simple_speaker_listener",
        {},
        "a speaker that sees the goal's colour and a listener that must reach it (spaces padded to one)",
    ),
    "simple_formation": (
        "sb3_emix.envs:mpe2_env",
        {"task": "simple_formation", "N": 4},
        "4 agents must stand on a circle of radius 0.5 around a landmark",
    ),
    "simple_line": (
        "sb3_emix.envs:mpe2_env",
        {"task": "simple_line", "N": 4},
        "4 agents must spread evenly along a line between two landmarks",
    ),
}


def mpe2_cooperative_preset(name: str, env: str, env_kwargs: dict[str, Any], task: str) -> dict[str, Any]:
    """
    The preset of one of mpe2's cooperative tasks (:data:`MPE2_COOPERATIVE`): EMIX's defaults,
    25-step episodes, the shared reward as the team reward, 100k steps.

    :param name: the preset's name, mpe2's task name
    :param env: the env's ``module:callable``
    :param env_kwargs: its keyword arguments besides the episode length and discrete actions
    :param task: what the task asks of the team, for the description
    :return: the preset
    """
    return {
        "env": env,
        "env_kwargs": {**env_kwargs, "max_cycles": 25, "continuous_actions": False},
        "team_kwargs": {"reward_aggregation": "mean"},
        "model_kwargs": {},
        "timesteps": 100_000,
        "description": f"MPE {name}: {task}; 25-step episodes, shared reward. The paper's defaults; untuned.",
    }


PRESETS: dict[str, dict[str, Any]] = {
    "simple_spread": {
        "env": "sb3_emix.envs:simple_spread",
        # local_ratio=0 makes every agent receive the shared (global) reward: a cooperative task.
        "env_kwargs": {"N": 3, "local_ratio": 0.0, "max_cycles": 25, "continuous_actions": False},
        "team_kwargs": {},
        # EMIX's defaults are the paper's hyperparameters.
        "model_kwargs": {},
        "timesteps": 100_000,
        "description": (
            "MPE simple_spread, 3 agents, 25-step episodes, shared reward (summed over agents). "
            "The paper's defaults; 100k steps (about 5 min on one CPU core) shows learning, "
            "not convergence."
        ),
    },
    **{name: mpe2_cooperative_preset(name, *spec) for name, spec in MPE2_COOPERATIVE.items()},
    "lbf-8x8-2p-2f-coop": {
        "env": "sb3_emix.envs:LBFParallelEnv",
        "env_kwargs": {"env_id": "Foraging-8x8-2p-2f-coop-v3"},
        "team_kwargs": {},
        # Of the settings tried (seed 0, 500k steps; docs/results.md) the best is Adam at lr 5e-4
        # with epsilon annealed over 250k steps: greedy team return 0.45 for QMIX, 0.40 for VDN,
        # but 0.0 for EMIX (beta=0.01), as with EPyMARL-like Adam at 3e-4 over 200k. Food is rare
        # under random play (1.3% of episodes), so the long exploration matters most.
        "model_kwargs": {
            "learning_rate": 5e-4,
            "exploration_steps": 250_000,
            "policy_kwargs": {"optimizer_class": th.optim.Adam},
        },
        "timesteps": 500_000,
        "description": (
            "Level-Based Foraging 8x8, 2 players, 2 foods, cooperative (all must load). Adam, lr 5e-4, "
            "epsilon over 250k steps: greedy return 0.45 (QMIX, --beta 0 --n-target-mixers 1) and 0.40 "
            "(VDN) of the maximum 1.0 in 500k steps on seed 0; EMIX's default beta=0.01 stays at 0.0."
        ),
    },
    "lbf-5x5-2p-1f-coop": {
        "env": "sb3_emix.envs:LBFParallelEnv",
        "env_kwargs": {"env_id": "Foraging-5x5-2p-1f-coop-v3"},
        "team_kwargs": {},
        # The 8x8 preset's settings with epsilon annealed over half the budget, as there: a sparse
        # task small enough for ten seeds on two cores (the surprise comparison's pre-screen).
        "model_kwargs": {
            "learning_rate": 5e-4,
            "exploration_steps": 50_000,
            "policy_kwargs": {"optimizer_class": th.optim.Adam},
        },
        "timesteps": 100_000,
        "description": (
            "Level-Based Foraging 5x5, 2 players, 1 food, cooperative (both must load): sparse reward, "
            "at most 1.0 per episode. Adam, lr 5e-4, epsilon over 50k steps; untuned."
        ),
    },
    "rware-tiny-2ag": {
        "env": "sb3_emix.envs:RwareParallelEnv",
        "env_kwargs": {"env_id": "rware-tiny-2ag-v2"},
        "team_kwargs": {},
        # RWARE's rewards are sparse (a delivery is many steps away), so explore for longer.
        "model_kwargs": {
            "exploration_steps": 200_000,
            "policy_kwargs": {"optimizer_class": th.optim.Adam},
        },
        "timesteps": 2_000_000,
        "description": (
            "Multi-Robot Warehouse tiny, 2 agents, 500-step episodes, sparse delivery rewards "
            "(summed). Adam at lr 5e-4, epsilon over 200k steps; untuned: nothing learned in 25k steps."
        ),
    },
    **{f"smax-{map_name}": smax_preset(map_name) for map_name in SMAX_MAPS},
    "climbing": {
        "env": "sb3_emix.envs:climbing_game",
        "env_kwargs": {"n_steps": 1},
        # Both agents receive the payoff: "mean" makes the team reward the payoff itself.
        "team_kwargs": {"reward_aggregation": "mean"},
        # One-step game: an env step is an episode, so anneal epsilon over episodes' worth of steps.
        "model_kwargs": {"exploration_steps": 2000, "target_update_interval": 50},
        "timesteps": 5000,
        "description": (
            "Climbing matrix game (Claus & Boutilier, 1998), one step; optimum 11 next to -30 "
            "penalties. Monotonic mixers often settle on 7 or 5."
        ),
    },
    "penalty": {
        "env": "sb3_emix.envs:penalty_game",
        "env_kwargs": {"k": -100.0, "n_steps": 1},
        "team_kwargs": {"reward_aggregation": "mean"},
        "model_kwargs": {"exploration_steps": 2000, "target_update_interval": 50},
        "timesteps": 5000,
        "description": "Penalty matrix game, k=-100, one step; two optima (10) that cost k when miscoordinated.",
    },
}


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


def _class_path(value: type) -> str:
    return f"{value.__module__}:{value.__qualname__}"


def preset_to_jsonable(value: Any) -> Any:
    """
    A preset (or any part of one) as plain JSON values: classes become ``"module:attribute"``
    strings, which :func:`load_preset_file` imports back; tuples become lists.

    :param value: the preset or a value inside it
    :return: the JSON-compatible copy
    """
    if isinstance(value, dict):
        return {str(k): preset_to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [preset_to_jsonable(v) for v in value]
    if isinstance(value, type):
        return _class_path(value)
    if isinstance(value, (str, int, float, bool)) or value is None:
        return value
    raise TypeError(f"{value!r} ({type(value).__name__}) cannot be written to a preset file")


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


def _check_kwargs(preset: dict[str, Any], key: str, allowed: list[str], path: Path, hint: str) -> None:
    kwargs = preset[key]
    if not isinstance(kwargs, dict):
        raise ValueError(f"preset file {path}: {key} must be a mapping, got {type(kwargs).__name__}")
    unknown = sorted(set(kwargs) - set(allowed))
    if unknown:
        raise ValueError(f"preset file {path}: {key} has unknown keys {unknown}; {hint}: {', '.join(allowed)}")


def read_data_file(path: Path, what: str) -> Any:
    """
    Parse a YAML (``.yaml``/``.yml``, needs PyYAML) or JSON (any other name) file, with errors
    of one line that name the file.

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
    if yaml_file:
        try:
            import yaml
        except ImportError as error:
            raise ValueError(f"{what} {path}: YAML needs PyYAML (pip install pyyaml); or use JSON") from error
    try:
        return yaml.safe_load(text) if yaml_file else json.loads(text)
    except Exception as error:  # yaml.YAMLError or json.JSONDecodeError, both with a position
        raise ValueError(f"{what} {path} cannot be parsed: {' '.join(str(error).split())}") from error


def load_preset_file(path: str | os.PathLike) -> dict[str, Any]:
    """
    Read a preset from a JSON (``.json``) or YAML (``.yaml``/``.yml``, needs PyYAML) file of
    the same shape as :data:`PRESETS`, and check it: only :data:`PRESET_KEYS`, ``"env"`` given,
    ``model_kwargs`` only ``EMIX``'s arguments, ``team_kwargs`` only ``make_team_vec_env``'s.

    :param path: the file
    :return: the preset, completed by :func:`complete_preset`, with classes imported
    """
    path = Path(path)
    preset = read_data_file(path, "preset file")
    if not isinstance(preset, dict):
        raise ValueError(f"preset file {path} must hold a mapping with keys {', '.join(PRESET_KEYS)}")
    unknown = sorted(set(preset) - set(PRESET_KEYS))
    if unknown:
        raise ValueError(f"preset file {path}: unknown keys {unknown}; a preset has {', '.join(PRESET_KEYS)}")
    if not isinstance(preset.get("env"), str):
        raise ValueError(f"preset file {path}: 'env' must be a 'module:callable' string, got {preset.get('env')!r}")
    preset = complete_preset(preset)
    if not isinstance(preset["env_kwargs"], dict):
        raise ValueError(f"preset file {path}: env_kwargs must be a mapping")
    model_args = [n for n in inspect.signature(EMIX.__init__).parameters if n != "self" and n not in NOT_MODEL_KWARGS]
    _check_kwargs(preset, "model_kwargs", model_args, path, "EMIX's arguments are")
    _check_kwargs(preset, "team_kwargs", list(TEAM_KWARGS), path, "team settings are")
    timesteps = preset["timesteps"]
    if not isinstance(timesteps, int) or isinstance(timesteps, bool) or timesteps < 1:
        raise ValueError(f"preset file {path}: timesteps must be a positive integer, got {timesteps!r}")
    preset["model_kwargs"] = _import_classes(preset["model_kwargs"], "model_kwargs")
    return preset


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
    data = preset_to_jsonable({key: preset[key] for key in PRESET_KEYS if key in preset})
    if path.suffix.lower() in (".yaml", ".yml"):
        import yaml

        text = yaml.safe_dump(data, sort_keys=False)
    else:
        text = json.dumps(data, indent=2) + "\n"
    return atomic_save(path, lambda file: file.write(text.encode()), path.suffix.lstrip(".") or "json")
