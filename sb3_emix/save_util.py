"""Reading EMIX checkpoints: what a saved model holds, what a load may change, and clear errors.

SB3's ``save_util`` does the zip format; this module holds what EMIX adds on top (as SB3 keeps
its checks out of ``DQN``): the error for a corrupt or missing file, checkpoints of readings of
the surprise term that were retired, settings that shape the networks, and team settings saved
by older versions.
"""

from __future__ import annotations

import io
import pathlib
from typing import Any

from stable_baselines3.common.save_util import load_from_zip_file

from sb3_emix.policies import LOADABLE_AS, REMOVED_SURPRISE_UPDATES, removed_reading_message
from sb3_emix.vec_env import TEAM_SETTINGS, describe_team_space

CheckpointPath = str | pathlib.Path | io.BufferedIOBase
# Policy settings fixed when its networks are built: a load cannot change them.
STRUCTURE_SETTINGS = ("n_target_mixers", "mixer", "surprise_update")


def read_saved_data(path: CheckpointPath, custom_objects: dict[str, Any] | None) -> dict[str, Any]:
    """
    The saved attributes of a checkpoint, with an error that says what to do when it cannot be read.

    :param path: the saved zip file
    :param custom_objects: objects to replace on load (see SB3's ``load``)
    :return: the saved attributes
    """
    try:
        data, _, _ = load_from_zip_file(path, device="cpu", custom_objects=custom_objects)
        if data is None or "policy_class" not in data or "observation_space" not in data:
            raise KeyError("the saved model description is missing")
    except FileNotFoundError as error:
        if isinstance(path, io.BufferedIOBase):
            raise
        # SB3 retries with ".zip" appended and would report "model.zip.zip": name the path given.
        tried = "" if str(path).endswith(".zip") else f" (nor {path}.zip)"
        raise FileNotFoundError(error.errno, f"No model file{tried}", str(path)) from None
    except Exception as error:
        raise ValueError(
            f"Could not read the checkpoint {path}: the file is corrupted or truncated "
            f"({type(error).__name__}: {error}). Use another checkpoint; the file was not changed."
        ) from error
    return data


def load_retired_reading_as(
    data: dict[str, Any], kwargs: dict[str, Any], custom_objects: dict[str, Any] | None, path: CheckpointPath
) -> dict[str, Any] | None:
    """
    Refuse a checkpoint of a retired reading of the surprise term, unless ``kwargs`` names the
    reading it can be loaded as (which is then taken out of ``kwargs``).

    :param data: the checkpoint's saved attributes
    :param kwargs: the keyword arguments given to ``load`` (``surprise_update`` is removed when used)
    :param custom_objects: the ``custom_objects`` given to ``load``
    :param path: the checkpoint, for the message
    :return: the ``custom_objects`` to load with: the given ones, or with the policy built as the
        reading loaded as (``EMIX.set_parameters`` then drops the retired reading's extra state)
    """
    saved_reading = (data.get("policy_kwargs") or {}).get("surprise_update")
    if saved_reading not in REMOVED_SURPRISE_UPDATES:
        return custom_objects
    load_as = LOADABLE_AS.get(saved_reading)
    if load_as is None or kwargs.get("surprise_update") != load_as:
        message = removed_reading_message(saved_reading, loading=True)
        raise ValueError(f"{path}: {message} The file was not changed.")
    kwargs.pop("surprise_update")
    return {**(custom_objects or {}), "policy_kwargs": {**data["policy_kwargs"], "surprise_update": load_as}}


def without_retired_state(params: dict[str, Any]) -> dict[str, Any] | None:
    """
    The parameters of a checkpoint of the retired ``detached`` reading, loaded as ``frozen``
    (:func:`load_retired_reading_as`): its target surprise mixer goes, and so does its optimizer
    state, whose parameter groups held the surprise mixer too.

    :param params: the state dicts given to ``set_parameters``, by object name
    :return: what to load instead (not every object: load it with ``exact_match=False``), or
        ``None`` when ``params`` hold no retired state
    """
    policy_state = params.get("policy", {})
    retired = [key for key in policy_state if key.startswith("surprise_mixer_target.")]
    if not retired:
        return None
    return {"policy": {k: v for k, v in policy_state.items() if k not in retired}}


def check_structure_unchanged(data: dict[str, Any], kwargs: dict[str, Any], path: CheckpointPath) -> None:
    """
    Refuse ``load`` keyword arguments that would change the saved networks' structure.

    :param data: the checkpoint's saved attributes
    :param kwargs: the keyword arguments given to ``load``
    :param path: the checkpoint, for the message
    """
    saved = data.get("policy_kwargs") or {}
    for key in STRUCTURE_SETTINGS:
        if key in kwargs and key in saved and kwargs[key] != saved[key]:
            raise ValueError(
                f"{key}={kwargs[key]!r} cannot be set when loading {path}: the checkpoint's networks were built "
                f"with {key}={saved[key]!r}. Load it without {key}, or train a new model with the setting you want."
            )
    if kwargs.get("beta", 0) > 0 and not saved.get("use_surprise", True):
        raise ValueError(
            f"beta={kwargs['beta']} cannot be set when loading {path}: the checkpoint was trained with beta=0 "
            "and has no surprise mixer. Load it without beta, or train a new model with beta > 0."
        )


def saved_team_settings(data: dict[str, Any], kwargs: dict[str, Any]) -> dict[str, Any]:
    """
    The team settings to rebuild a checkpoint's team env with: those saved (sb3_emix 0.1 kept them
    as model attributes, later versions in ``_team_env_settings``), overridden by ``kwargs``.

    :param data: the checkpoint's saved attributes
    :param kwargs: the keyword arguments given to ``load`` (the team settings are taken out)
    :return: keyword arguments of :func:`~sb3_emix.make_team_vec_env`
    """
    team = {k: data[k] for k in TEAM_SETTINGS if k in data}
    team.update(data.get("_team_env_settings", {}))
    team.update({k: kwargs.pop(k) for k in TEAM_SETTINGS if k in kwargs})
    return team


def other_env_error(path: CheckpointPath, data: dict[str, Any], env: Any) -> ValueError:
    """
    The error for a checkpoint loaded with an env of other sizes than it was trained on.

    :param path: the checkpoint
    :param data: its saved attributes
    :param env: the team VecEnv given
    :return: the error to raise
    """
    return ValueError(
        f"The checkpoint {path} was trained on a different env than the one given. Saved: "
        f"{describe_team_space(data['observation_space'], data['action_space'])}; given: "
        f"{describe_team_space(env.observation_space, env.action_space)}. Load it with the env it "
        "was trained on (same agents, observation and action sizes), or without an env to predict."
    )
