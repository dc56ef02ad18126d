"""EMIX checkpoints: what a saved model holds, what a load may change, and clear errors.

SB3's ``save_util`` does the zip format; this module holds what EMIX adds on top (as SB3 keeps
its checks out of ``DQN``): the error for a corrupt or missing file, for a reading of the
surprise term that is no longer supported, for settings that shape the networks, the saved
team settings, and :class:`CheckpointMixin`, EMIX's ``load`` and replay-buffer saving.
"""

from __future__ import annotations

import io
import pathlib
from typing import Any, TypeVar

import torch as th
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.save_util import load_from_zip_file
from stable_baselines3.common.vec_env import VecEnv

from sb3_emix.arguments import check_surprise_update
from sb3_emix.safe_load import safe_custom_objects
from sb3_emix.utils import atomic_save
from sb3_emix.vec_env import TEAM_SETTINGS, as_team_vec_env, describe_team_space

CheckpointPath = str | pathlib.Path | io.BufferedIOBase
SelfAlgorithm = TypeVar("SelfAlgorithm", bound=BaseAlgorithm)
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
    Refuse a checkpoint whose reading of the surprise term this version does not have, naming it
    (before any network is built from it).

    :param data: the checkpoint's saved attributes
    :param path: the checkpoint, for the message
    """
    reading = (data.get("policy_kwargs") or {}).get("surprise_update")
    if reading is not None:
        try:
            check_surprise_update(reading)
        except ValueError as error:
            raise ValueError(f"Cannot load {path}: {error}.") from error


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
    The settings to rebuild a checkpoint's team env with: the saved team settings and number of
    env copies, overridden by ``kwargs``. They are env settings, not the model's, so they are
    taken out of ``kwargs`` whether or not an env is rebuilt.

    :param data: the checkpoint's saved attributes
    :param kwargs: the keyword arguments given to ``load`` (the env settings are taken out)
    :return: keyword arguments of :func:`~sb3_emix.make_team_vec_env`
    """
    team = {"n_envs": kwargs.pop("n_envs", data.get("n_envs", 1)), "num_cpus": kwargs.pop("num_cpus", 0)}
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


class CheckpointMixin:
    """
    EMIX's ``load``, ``save_replay_buffer`` and ``load_replay_buffer`` on top of SB3's (the
    class comes before SB3's algorithm class in the bases): clear errors on load, the team env
    rebuilt around a ParallelEnv, atomic replay-buffer files, and a loaded buffer that takes over
    the episodes in progress.
    """

    def save_replay_buffer(self, path: CheckpointPath) -> None:
        """
        Save the replay buffer as a pickle file, atomically: it is written beside ``path`` and
        renamed over it when complete, so an interrupted save never destroys the previous file.

        :param path: file path (``.pkl`` is appended when it has no suffix) or a file object
        """
        if isinstance(path, io.BufferedIOBase):
            super().save_replay_buffer(path)
        else:
            atomic_save(path, lambda file: super(CheckpointMixin, self).save_replay_buffer(file), "pkl")

    def load_replay_buffer(self, path: CheckpointPath, truncate_last_traj: bool = True) -> None:
        """
        Load a replay buffer saved with :meth:`save_replay_buffer` (SB3's); the env's episodes in
        progress, which a saved buffer does not hold, go on into the loaded one.

        :param path: the pickle file
        :param truncate_last_traj: unused (SB3's HER option)
        """
        current = self.replay_buffer
        super().load_replay_buffer(path, truncate_last_traj)
        if current is not None:
            self.replay_buffer.continue_unfinished(current)

    @classmethod
    def load(
        cls: type[SelfAlgorithm],
        path: CheckpointPath,
        env: Any | None = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        safe: bool = False,
        **kwargs: Any,
    ) -> SelfAlgorithm:
        """
        Load a model saved with ``save``; the env may be a ParallelEnv, which is wrapped with
        the saved team settings and number of env copies (``n_envs=``, ``num_cpus=``,
        ``black_death=``, ``reward_aggregation=`` in ``kwargs`` override them).

        Settings that shape the networks (``n_target_mixers``, ``mixer``, ``surprise_update``, and
        ``beta > 0`` on a model built without a surprise mixer) cannot change on load: they raise
        ``ValueError``.

        :param path: the saved zip file
        :param env: the env to continue training or evaluating on (``None``: predict only)
        :param device: where to load the networks
        :param custom_objects: objects to replace on load (see SB3's ``load``)
        :param print_system_info: print the saving and loading systems' info
        :param force_reset: reset the env before the next ``learn``
        :param safe: unpickle nothing: rebuild SB3's pickled entries from the plain record EMIX's
            ``save`` writes beside them, and refuse a file with any other (use it for a model
            from someone you do not know; :mod:`sb3_emix.safe_load`)
        :param kwargs: attributes to set on the loaded model
        :return: the model
        """
        if safe:
            # Before anything reads the file: read_saved_data would unpickle what is not replaced.
            custom_objects = {**safe_custom_objects(path), **(custom_objects or {})}
        data = read_saved_data(path, custom_objects)
        check_reading_supported(data, path)
        check_structure_unchanged(data, kwargs, path)
        team = saved_team_settings(data, kwargs)
        if env is not None and not isinstance(env, VecEnv):
            env = as_team_vec_env(env, **team)
        if isinstance(path, io.BufferedIOBase):
            path.seek(0)
        try:
            return super().load(path, env, device, custom_objects, print_system_info, force_reset, **kwargs)
        except ValueError as error:
            if "spaces do not match" not in str(error):
                raise
            raise other_env_error(path, data, env) from error
