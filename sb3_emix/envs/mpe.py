"""MPE tasks from ``mpe2`` under whichever version suffix the installed release has.

mpe2 1.2.0 renamed ``simple_spread_v3``, ``simple_tag_v3``, ``simple_formation_v1`` and
``simple_line_v1`` (to v4, v4, v2, v2) and dropped the old names, which broke every caller that
imported them. Naming a task without its suffix, as here, works with mpe2 1.1 and 1.2+::

    from sb3_emix.envs import mpe2_env

    env = mpe2_env("simple_spread", N=3, local_ratio=0.0, max_cycles=25, continuous_actions=False)
"""

from __future__ import annotations

import importlib
import pkgutil
import re
from types import ModuleType
from typing import Any

import numpy as np
import supersuit
from pettingzoo.utils import BaseParallelWrapper
from pettingzoo.utils.env import ParallelEnv


def mpe2_module_name(task: str) -> str:
    """
    The newest versioned module of ``task`` in the installed mpe2, e.g. ``"mpe2.simple_spread_v4"``.

    :param task: the task without its version suffix, e.g. ``"simple_spread"``
    :return: the module's full name
    """
    import mpe2

    pattern = re.compile(rf"{re.escape(task)}_v(\d+)")
    versions = {
        int(match.group(1)): name
        for _, name, _ in pkgutil.iter_modules(mpe2.__path__)
        if (match := pattern.fullmatch(name))
    }
    if not versions:
        tasks = sorted({re.sub(r"_v\d+$", "", name) for _, name, _ in pkgutil.iter_modules(mpe2.__path__)})
        known = [name for name in tasks if not name.startswith("_") and name != "all_modules"]
        raise ValueError(f"mpe2 has no task {task!r}; its tasks: {', '.join(known)}")
    return f"mpe2.{versions[max(versions)]}"


def mpe2_module(task: str) -> ModuleType:
    """
    The newest versioned module of ``task`` in the installed mpe2 (see :func:`mpe2_module_name`).

    :param task: the task without its version suffix, e.g. ``"simple_spread"``
    :return: the module (it has ``env``, ``parallel_env`` and ``raw_env``)
    """
    return importlib.import_module(mpe2_module_name(task))


def mpe2_env(task: str, **kwargs: Any) -> ParallelEnv:
    """
    The ParallelEnv of an mpe2 task under its newest installed version.

    :param task: the task without its version suffix, e.g. ``"simple_spread"``
    :param kwargs: keyword arguments of the task's ``parallel_env``
    :return: the env
    """
    return mpe2_module(task).parallel_env(**kwargs)


def simple_spread(**kwargs: Any) -> ParallelEnv:
    """
    MPE simple_spread as a ParallelEnv (``simple_spread_v4`` on mpe2 >= 1.2, ``v3`` before).

    :param kwargs: keyword arguments of ``parallel_env`` (``N``, ``local_ratio``, ``max_cycles``, ...)
    :return: the env
    """
    return mpe2_env("simple_spread", **kwargs)


class _RealActionMask(BaseParallelWrapper):
    """
    Marks in ``infos[agent]["action_mask"]`` the actions an agent had before SuperSuit padded its
    action space, so that the padding (which SuperSuit maps to action 0) is never chosen.

    :param env: the padded env
    :param n_actions: each agent's number of actions before padding
    """

    def __init__(self, env: ParallelEnv, n_actions: dict[str, int]) -> None:
        super().__init__(env)
        padded = max(n_actions.values())
        self._masks = {agent: (np.arange(padded) < n).astype(np.int8) for agent, n in n_actions.items()}

    def _with_masks(self, infos: dict[str, dict]) -> dict[str, dict]:
        return {agent: {**info, "action_mask": self._masks[agent]} for agent, info in infos.items()}

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        """Reset and mask the padded actions (see the class docstring).

        :param seed: the env's seed
        :param options: the env's reset options
        :return: observations and infos
        """
        obs, infos = self.env.reset(seed=seed, options=options)
        return obs, self._with_masks(infos)

    def step(self, actions: dict) -> tuple[dict, dict, dict, dict, dict]:
        """Step and mask the padded actions (see the class docstring).

        :param actions: one action per live agent
        :return: observations, rewards, terminations, truncations and infos
        """
        obs, rewards, terminations, truncations, infos = self.env.step(actions)
        return obs, rewards, terminations, truncations, self._with_masks(infos)


def simple_speaker_listener(**kwargs: Any) -> ParallelEnv:
    """
    MPE simple_speaker_listener with one observation size and one action space for both agents.

    The speaker (3 observations, 3 actions) and the listener (11 observations, 5 actions) share the
    agent network, so SuperSuit pads the speaker's observation with zeros and its action space to
    5; its two padded actions are masked (``infos[agent]["action_mask"]``).

    :param kwargs: keyword arguments of ``parallel_env`` (``max_cycles``, ``continuous_actions``, ...)
    :return: the env
    """
    env = mpe2_env("simple_speaker_listener", **kwargs)
    n_actions = {agent: int(env.action_space(agent).n) for agent in env.possible_agents}
    env = supersuit.pad_action_space_v0(supersuit.pad_observations_v0(env))
    return _RealActionMask(env, n_actions)
