"""Multi-Robot Warehouse (``rware``) as a PettingZoo ParallelEnv."""

from __future__ import annotations

from typing import Any

import gymnasium as gym

from sb3_emix.envs._tuple_env import TupleEnvAdapter, import_optional


class RwareParallelEnv(TupleEnvAdapter):
    """
    The Multi-Robot Warehouse with agents ``agent_0`` to ``agent_{n-1}``.

    Each agent receives its own reward (1 per requested shelf it delivers with the default
    ``RewardType.INDIVIDUAL``). The warehouse has no terminal state: every episode end, whether at
    ``max_steps`` or after ``max_inactivity_steps`` without a delivery, is reported as truncation.
    There is no action mask. ``state()`` is the concatenation of all agents' observations.

    :param env_id: a registered rware id, e.g. ``"rware-tiny-2ag-v2"``
    :param gym_kwargs: keyword arguments for ``rware.Warehouse`` that override the registered ones,
        e.g. ``max_steps=100``
    """

    def __init__(self, env_id: str = "rware-tiny-2ag-v2", **gym_kwargs: Any) -> None:
        import_optional("rware")
        # The passive checker expects single-agent envs and warns on the list of rewards.
        super().__init__(gym.make(env_id, disable_env_checker=True, **gym_kwargs), name=env_id)
