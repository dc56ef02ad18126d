"""Level-Based Foraging (``lbforaging``) as a PettingZoo ParallelEnv."""

from __future__ import annotations

import dataclasses
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sb3_emix.envs._tuple_env import TupleEnvAdapter, import_optional


class LBFParallelEnv(TupleEnvAdapter):
    """
    Level-Based Foraging with agents ``agent_0`` to ``agent_{n-1}``.

    Each agent receives its own reward; in the ``-coop`` tasks the rewards of a whole episode sum
    to at most 1.0 over the team. An episode is *terminated* when all food has been collected and
    *truncated* when it reaches ``max_episode_steps`` first (LBF itself reports both as done).

    ``infos[agent]["action_mask"]`` (int8, one entry per action) marks the actions LBF considers
    valid for that agent; LBF replaces any other action by NONE.

    ``state()`` is a full-state encoding in absolute grid coordinates, independent of the agents'
    sight: ``(row, col, level)`` of each food slot (row-major order, ``(-1, -1, 0)`` once eaten or
    never spawned), then ``(row, col, level)`` of each agent in agent order.

    :param env_id: a registered lbforaging id, e.g. ``"Foraging-8x8-2p-2f-coop-v3"``
    :param gym_kwargs: keyword arguments for ``lbforaging.ForagingEnv`` that override the
        registered ones, e.g. ``max_episode_steps=25`` or ``sight=2``
    """

    def __init__(self, env_id: str = "Foraging-8x8-2p-2f-coop-v3", **gym_kwargs: Any) -> None:
        import_optional("lbforaging")
        # gymnasium.make would consume max_episode_steps for an outer TimeLimit wrapper, but LBF
        # ends episodes with its own constructor argument of that name: hand every kwarg to LBF.
        spec = gym.spec(env_id)
        spec = dataclasses.replace(spec, kwargs={**spec.kwargs, **gym_kwargs})
        # The passive checker expects single-agent envs and warns on the list of rewards.
        super().__init__(gym.make(spec, disable_env_checker=True), name=env_id)
        lbf = self._env.unwrapped
        rows, cols = lbf.field_size
        n_food, n_players = lbf.max_num_food, len(lbf.players)
        food_high = [rows - 1, cols - 1, lbf.observation_space[0].high[2]]  # LBF's own food-level bound
        player_high = [rows - 1, cols - 1, max(lbf.max_player_level)]
        low = [-1, -1, 0] * n_food + [0, 0, 0] * n_players
        high = food_high * n_food + player_high * n_players
        self.state_space = spaces.Box(np.array(low, np.float32), np.array(high, np.float32), dtype=np.float32)
        self._n_actions = int(self.action_spaces[self.possible_agents[0]].n)

    def state(self) -> np.ndarray:
        """Food and agent positions and levels (see the class docstring)."""
        lbf = self._env.unwrapped
        food = np.tile(np.array([-1, -1, 0], np.float32), (lbf.max_num_food, 1))
        rows, cols = np.nonzero(lbf.field)
        food[: len(rows)] = np.stack([rows, cols, lbf.field[rows, cols]], axis=1)
        players = np.array([[*p.position, p.level] for p in lbf.players], np.float32)
        return np.concatenate([food.ravel(), players.ravel()])

    def _is_terminal(self) -> bool:
        return bool(self._env.unwrapped.field.sum() == 0)

    def _infos(self) -> dict[str, dict[str, Any]]:
        # _valid_actions (rebuilt by LBF after every reset and step) is the per-agent form of the
        # public get_valid_actions(), which enumerates the product of joint actions instead.
        lbf = self._env.unwrapped
        infos = {}
        for agent, player in zip(self.possible_agents, lbf.players):
            mask = np.zeros(self._n_actions, dtype=np.int8)
            mask[[a.value for a in lbf._valid_actions[player]]] = 1
            infos[agent] = {"action_mask": mask}
        return infos
