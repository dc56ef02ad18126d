"""Reading EMIX checkpoints: what a saved model holds, what a load may change, and clear errors.

SB3's ``save_util`` does the zip format; this module holds what EMIX adds on top (as SB3 keeps
its checks out of ``DQN``): the error for a corrupt or missing file, for a reading of the
surprise term that is no longer supported, for settings that shape the networks, and the saved
team settings.
"""

from __future__ import annotations

import io
import pathlib
from typing import Any

from stable_baselines3.common.save_util import load_from_zip_file

from sb3_emix.surprise import REMOVED_SURPRISE_UPDATES, removed_reading_message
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


def check_reading_supported(data: dict[str, Any], path: CheckpointPath) -> None:
    """
    Refuse a checkpoint saved with a reading of the surprise term that is no longer supported.

    :param data: the checkpoint's saved attributes
    :param path: the checkpoint, for the message
    """
    reading = (data.get("policy_kwargs") or {}).get("surprise_update")
    if reading in REMOVED_SURPRISE_UPDATES:
        raise ValueError(f"Cannot load {path}: {removed_reading_message(reading)}.")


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
    The team settings to rebuild a checkpoint's team env with: those saved, overridden by ``kwargs``.

    :param data: the checkpoint's saved attributes
    :param kwargs: the keyword arguments given to ``load`` (the team settings are taken out)
    :return: keyword arguments of :func:`~sb3_emix.make_team_vec_env`
    """
    team = dict(data.get("_team_env_settings", {}))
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
