"""Shared ParallelEnv adapter for gymnasium envs that hold all agents in ``Tuple`` spaces."""

from __future__ import annotations

import importlib
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from pettingzoo.utils.env import ParallelEnv


def import_optional(module: str) -> None:
    """
    Import an optional env package (which registers its gymnasium ids) or say how to install it.

    :param module: name of the package to import
    """
    try:
        importlib.import_module(module)
    except ImportError as e:
        # sb3-emix is not on a package registry yet: the extras install from a clone.
        raise ImportError(
            f"{module} is not installed; install the env extras from a clone of the repository: "
            'pip install -e ".[envs]" (or the packages themselves: pip install lbforaging rware)'
        ) from e


def _float_box(space: spaces.Space) -> spaces.Box:
    flat = spaces.flatten_space(space)
    return spaces.Box(flat.low.astype(np.float32), flat.high.astype(np.float32), dtype=np.float32)


class TupleEnvAdapter(ParallelEnv[str, np.ndarray, int]):
    """
    Presents a multi-agent gymnasium env (Tuple spaces, list rewards, one done flag) as a
    ParallelEnv with agents ``agent_0 ... agent_{n-1}``.

    Observations are flattened to float32 vectors. The global state is the concatenation of all
    agents' observations unless a subclass overrides :meth:`state`. All agents leave together when
    the episode ends: subclasses decide, through :meth:`_is_terminal`, whether the wrapped env's
    done flag is a real end (terminated) or a time limit (truncated).

    :param env: the multi-agent gymnasium env
    :param name: name stored in ``metadata["name"]``
    """

    def __init__(self, env: gym.Env, name: str) -> None:
        self._env = env
        n_agents = len(env.action_space)
        self.possible_agents = [f"agent_{i}" for i in range(n_agents)]
        self.agents: list[str] = []
        self.metadata = {"name": name, "render_modes": list(env.metadata.get("render_modes", []))}
        self.render_mode = env.unwrapped.render_mode
        self._inner_obs_spaces = list(env.observation_space)
        self.observation_spaces = {a: _float_box(s) for a, s in zip(self.possible_agents, self._inner_obs_spaces)}
        self.action_spaces = dict(zip(self.possible_agents, env.action_space))
        boxes = list(self.observation_spaces.values())
        self.state_space = spaces.Box(
            np.concatenate([b.low for b in boxes]), np.concatenate([b.high for b in boxes]), dtype=np.float32
        )
        self._obs: dict[str, np.ndarray] = {}

    def observation_space(self, agent: str) -> spaces.Box:
        """
        The flat float32 observation space of ``agent``.

        :param agent: agent name
        """
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        """
        The action space of ``agent``.

        :param agent: agent name
        """
        return self.action_spaces[agent]

    def state(self) -> np.ndarray:
        """All agents' current observations, concatenated in agent order."""
        return np.concatenate([self._obs[a] for a in self.possible_agents])

    def _is_terminal(self) -> bool:
        """Whether the wrapped env, which just reported done, reached a real terminal state."""
        return False

    def _infos(self) -> dict[str, dict[str, Any]]:
        return {a: {} for a in self.possible_agents}

    def _set_obs(self, obs: tuple) -> dict[str, np.ndarray]:
        self._obs = {
            a: spaces.flatten(s, o).astype(np.float32, copy=False)
            for a, s, o in zip(self.possible_agents, self._inner_obs_spaces, obs)
        }
        return {a: o.copy() for a, o in self._obs.items()}

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict[str, Any]]]:
        """
        Start a new episode.

        :param seed: seed for the wrapped env's random generator
        :param options: reset options for the wrapped env
        """
        obs, _ = self._env.reset(seed=seed, options=options)
        self.agents = list(self.possible_agents)
        return self._set_obs(obs), self._infos()

    def step(
        self, actions: dict[str, Any]
    ) -> tuple[dict[str, np.ndarray], dict[str, float], dict[str, bool], dict[str, bool], dict[str, dict]]:
        """
        Step all agents at once.

        :param actions: the action of every agent
        """
        obs, rewards, done, truncated, _ = self._env.step(tuple(actions[a] for a in self.possible_agents))
        terminated = bool(done) and self._is_terminal()
        # The wrapped envs end time-limited episodes with done=True; an outer gymnasium TimeLimit
        # reports truncated instead. Either way a time limit must not stop bootstrapping.
        truncated = (bool(done) or bool(truncated)) and not terminated
        if terminated or truncated:
            self.agents = []
        agents = self.possible_agents
        return (
            self._set_obs(obs),
            {a: float(r) for a, r in zip(agents, rewards)},
            {a: terminated for a in agents},
            {a: truncated for a in agents},
            self._infos(),
        )

    def render(self) -> Any:
        """Render with the wrapped env in ``render_mode`` (``None`` renders nothing)."""
        if self.render_mode is None:
            return None
        return self._env.unwrapped.render(mode=self.render_mode)

    def close(self) -> None:
        """Close the wrapped env."""
        self._env.close()
