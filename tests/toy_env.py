"""A small configurable PettingZoo ParallelEnv for tests."""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo.utils.env import ParallelEnv


class ToyEnv(ParallelEnv):
    """
    Agents see noisy copies of a shared target; the team is rewarded for matching it.

    :param n_agents: number of agents
    :param obs_dim: observation size
    :param n_actions: actions per agent
    :param max_steps: time limit (reported as truncation)
    :param masks: put a random action mask (action 0 always valid) into infos
    :param dict_obs: give masks through a dict observation instead of infos
    :param with_state: implement ``state()``
    :param leave_at: step at which the last agent leaves the episode (``None``: never)
    :param terminate_at: step at which the episode truly terminates (``None``: never)
    :param fail_at: step at which ``step`` raises ``RuntimeError``, once (``None``: never)
    :param nan_at: step at which agent 0's observation is NaN (``None``: never)
    :param empty_mask_at: step at which agent 0's action mask is all zeros (``None``: never)
    :param bad_reward_at: step at which the reward is infinite (``None``: never)
    :param random_length: each episode's time limit is drawn from 2..max_steps at its reset
    """

    metadata = {"name": "toy_v0", "render_modes": []}

    def __init__(
        self,
        n_agents: int = 2,
        obs_dim: int = 4,
        n_actions: int = 3,
        max_steps: int = 6,
        masks: bool = False,
        dict_obs: bool = False,
        with_state: bool = True,
        leave_at: int | None = None,
        terminate_at: int | None = None,
        fail_at: int | None = None,
        nan_at: int | None = None,
        empty_mask_at: int | None = None,
        bad_reward_at: int | None = None,
        random_length: bool = False,
    ) -> None:
        self.possible_agents = [f"agent_{i}" for i in range(n_agents)]
        self.agents: list[str] = []
        self.obs_dim, self.n_actions, self.max_steps = obs_dim, n_actions, max_steps
        self.masks, self.dict_obs, self.with_state = masks, dict_obs, with_state
        self.leave_at, self.terminate_at, self.fail_at, self.nan_at = leave_at, terminate_at, fail_at, nan_at
        self.empty_mask_at, self.bad_reward_at = empty_mask_at, bad_reward_at
        self.random_length, self.length = random_length, max_steps
        self.render_mode = None
        box = spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32)
        if dict_obs:
            self._obs_space = spaces.Dict({"observation": box, "action_mask": spaces.MultiBinary(n_actions)})
        else:
            self._obs_space = box
        self.rng = np.random.default_rng()
        self.t = 0
        self.target = 0
        self.mask_log: list[dict[str, np.ndarray]] = []

    def observation_space(self, agent: str) -> spaces.Space:
        """:param agent: agent name"""
        return self._obs_space

    def action_space(self, agent: str) -> spaces.Discrete:
        """:param agent: agent name"""
        return spaces.Discrete(self.n_actions)

    def state(self) -> np.ndarray:
        """The target one-hot and the time."""
        if not self.with_state:
            raise NotImplementedError
        state = np.zeros(self.n_actions + 1, np.float32)
        state[self.target] = 1.0
        state[-1] = self.t / self.max_steps
        return state

    def _mask(self) -> np.ndarray:
        mask = (self.rng.random(self.n_actions) < 0.5).astype(np.int8)
        mask[0] = 1
        return mask

    def _observe(self) -> tuple[dict, dict]:
        obs, infos, masks = {}, {}, {}
        for n, agent in enumerate(self.agents):
            o = self.rng.normal(size=self.obs_dim).astype(np.float32)
            o[self.target % self.obs_dim] += 2.0
            if n == 0 and self.nan_at is not None and self.t == self.nan_at:
                o[0] = np.nan
            info: dict[str, Any] = {}
            if self.masks or self.dict_obs:
                masks[agent] = self._mask()
                if n == 0 and self.t == self.empty_mask_at:
                    masks[agent][:] = 0
            if self.dict_obs:
                obs[agent] = {"observation": o, "action_mask": masks[agent]}
            else:
                obs[agent] = o
                if self.masks:
                    info["action_mask"] = masks[agent]
            infos[agent] = info
        self.mask_log.append(masks)
        return obs, infos

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        """:param seed: seed :param options: unused"""
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self.t = 0
        self.target = int(self.rng.integers(self.n_actions))
        self.length = int(self.rng.integers(2, self.max_steps + 1)) if self.random_length else self.max_steps
        self.agents = list(self.possible_agents)
        self.mask_log = []
        return self._observe()

    def step(self, actions: dict) -> tuple[dict, dict, dict, dict, dict]:
        """:param actions: one action per live agent"""
        if self.fail_at is not None and self.t + 1 == self.fail_at:
            self.fail_at = None  # fail once, like a transient fault
            raise RuntimeError("toy env failure")
        for agent, action in actions.items():
            allowed = self.mask_log[-1].get(agent)
            if allowed is not None and not allowed[action]:
                raise AssertionError(f"{agent} took masked action {action}")
        reward = float(np.mean([a == self.target for a in actions.values()]))
        self.t += 1
        if self.t == self.bad_reward_at:
            reward = float("inf")
        acting = list(self.agents)
        term = self.terminate_at is not None and self.t >= self.terminate_at
        trunc = self.t >= self.length and not term
        terms = {a: term for a in acting}
        truncs = {a: trunc for a in acting}
        if self.leave_at is not None and self.t == self.leave_at and len(acting) > 1:
            terms[acting[-1]] = True
        self.agents = [a for a in acting if not (terms[a] or truncs[a])]
        obs, infos = self._observe()
        for agent in acting:
            if agent not in obs:
                obs[agent] = np.zeros(self.obs_dim, np.float32) if not self.dict_obs else None
                infos[agent] = {}
        obs = {a: o for a, o in obs.items() if o is not None}
        return obs, {a: reward for a in acting}, terms, truncs, infos
