"""PettingZoo parallel env -> SuperSuit vector env -> one SB3 ``VecEnv`` of teams.

SuperSuit flattens a ParallelEnv into agent slots (flat index = env_idx * n_agents + agent_idx)
and auto-resets finished copies. SB3 counts one env per slot, which would make a "timestep" an
agent-step and an "episode" an agent's episode. :class:`TeamVecEnv` regroups the slots so that
``num_envs`` is the number of env copies, an observation is the whole team's, and SB3's
counters, ``VecMonitor``, ``evaluate_policy`` and callbacks mean team episodes and joint steps.

What SuperSuit does not carry (global state, action masks, who is alive, terminated vs
truncated at the team level, the terminal state) travels in agent 0's info, written by
:class:`TeamInfoWrapper` inside the (possibly remote) env process as a :class:`TeamStepRecord`
or :class:`TeamResetRecord`. The two use distinct keys because SuperSuit merges the auto-reset
infos over the last step's infos.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, TypedDict

import gymnasium as gym
import numpy as np
import supersuit as ss
from gymnasium import spaces
from pettingzoo.utils.env import AECEnv, ParallelEnv
from pettingzoo.utils.wrappers import BaseParallelWrapper
from stable_baselines3.common.vec_env import VecEnv, VecMonitor
from supersuit.vector.multiproc_vec import ProcConcatVec, decompress_info

STEP_KEY = "sb3_emix"
RESET_KEY = "sb3_emix_reset"
REWARD_AGGREGATIONS = ("sum", "mean")

ParallelEnvLike = ParallelEnv | Callable[[], ParallelEnv]
# Keys of every team observation ("state" too, when the env implements state()).
TEAM_OBS_KEYS = {"obs", "action_mask", "alive"}
# The team env's own settings: how it is built around a ParallelEnv (make_team_vec_env's arguments).
TEAM_SETTINGS = ("black_death", "reward_aggregation")


class TeamResetRecord(TypedDict):
    """
    What :class:`TeamInfoWrapper` writes under :data:`RESET_KEY` in agent 0's reset info: the
    parts of the team's first observation that SuperSuit does not carry. Only arrays and plain
    Python values, so it pickles across SuperSuit's worker processes.

    - ``state``: [S] float32 global state, ``None`` when the env has no ``state()``
    - ``action_mask``: [N, A] bool, the actions each agent may take
    - ``alive``: [N] bool, the agents present
    """

    state: np.ndarray | None
    action_mask: np.ndarray
    alive: np.ndarray


class _TeamStepRecordRequired(TeamResetRecord):
    terminated: bool
    n_acting: int


class TeamStepRecord(_TeamStepRecordRequired, total=False):
    """
    What :class:`TeamInfoWrapper` writes under :data:`STEP_KEY` in agent 0's step info: the
    team's transition beyond the agents' observations and rewards. ``state``, ``action_mask``
    and ``alive`` (as in :class:`TeamResetRecord`) describe the observation after the step, the
    terminal one at an episode end. Like that record, it pickles across worker processes.

    - ``terminated``: the team reached a true terminal (a time limit is not one)
    - ``n_acting``: the agents that acted at this step; a ``"mean"`` team reward divides by them
    - ``obs``: [N, O] float32 terminal observations, only at an episode end (SuperSuit's
      auto-reset replaces the step's observations with the next episode's first)
    """

    obs: np.ndarray


# One copy's info from TeamVecEnv.step_wait. "TimeLimit.truncated" is not an identifier, hence
# the functional form. agent_infos: the agents' own infos (agent 0's holds the records above);
# only at an episode end: terminal_observation (a team observation dict), terminated and
# TimeLimit.truncated (SB3's name for "bootstrap from terminal_observation").
TeamInfo = TypedDict(
    "TeamInfo",
    {
        "agent_infos": list[dict[str, Any]],
        "terminal_observation": dict[str, np.ndarray],
        "terminated": bool,
        "TimeLimit.truncated": bool,
    },
    total=False,
)


def _obs_box(space: spaces.Space, agent: str) -> tuple[spaces.Box, bool]:
    """Return the flat observation Box of one agent and whether it sits in a dict with a mask."""
    has_mask = False
    if isinstance(space, spaces.Dict):
        if "observation" not in space.spaces:
            raise ValueError(
                f"Agent {agent!r} has a Dict observation space without an 'observation' key: {space}. "
                "EMIX takes a flat Box observation, optionally as {'observation': Box, 'action_mask': ...}; "
                "flatten other dicts first (e.g. supersuit.flatten_v0 or gymnasium.spaces.flatten)."
            )
        has_mask = "action_mask" in space.spaces
        space = space.spaces["observation"]
    if not isinstance(space, spaces.Box) or len(space.shape) != 1:
        raise ValueError(
            f"Agent {agent!r} has observation space {space}, but EMIX's MLP/GRU agent takes a flat "
            "(1-D) Box. Flatten image or nested observations first, e.g. with supersuit.flatten_v0, "
            "or write a wrapper that encodes them as a vector."
        )
    return space, has_mask


def check_parallel_env(env: Any) -> None:
    """
    Raise a ``TypeError``/``ValueError`` that says what to do when ``env`` cannot be trained on.

    :param env: the environment to check
    """
    if isinstance(env, AECEnv):
        raise TypeError(
            f"{type(env).__name__} is a PettingZoo AEC env; EMIX needs a ParallelEnv. Convert it with "
            "`from pettingzoo.utils.conversions import aec_to_parallel; env = aec_to_parallel(env)` "
            "or use the package's `parallel_env()` constructor."
        )
    if isinstance(env, str):
        # PettingZoo has no registry of env ids (unlike gymnasium.make), so a name cannot be built here.
        raise TypeError(
            f"EMIX takes a PettingZoo ParallelEnv, not a name ({env!r}): build the env first, e.g. "
            "`from sb3_emix.envs import simple_spread; env = simple_spread(N=3, local_ratio=0.0, "
            "continuous_actions=False)`, or a shipped task with `sb3_emix.zoo.presets.make_env(name)` "
            "(`sb3-emix presets` lists the names)."
        )
    if not isinstance(env, ParallelEnv):
        raise TypeError(
            f"EMIX takes a PettingZoo ParallelEnv, a zero-argument callable returning one, or a VecEnv "
            f"from sb3_emix.make_team_vec_env; got {type(env).__name__}. Single-agent gymnasium envs "
            "are not multi-agent: use stable_baselines3.DQN for them."
        )
    agents = list(env.possible_agents)
    if not agents:
        raise ValueError("The env has no possible_agents.")
    act_spaces = [env.action_space(a) for a in agents]
    obs_spaces = [env.observation_space(a) for a in agents]
    for agent, space in zip(agents, act_spaces):
        if not isinstance(space, spaces.Discrete):
            raise ValueError(
                f"Agent {agent!r} has action space {space}; EMIX (a Q-learning method) needs Discrete "
                "actions. Discretise continuous actions (e.g. mpe2 envs take continuous_actions=False)."
            )
    if any(s.n != act_spaces[0].n or s.start != act_spaces[0].start for s in act_spaces):
        raise ValueError(
            f"Agents have different action spaces {act_spaces}; the shared agent network needs one "
            "space. Wrap the env with supersuit.pad_action_space_v0 and mask the padded actions."
        )
    boxes = [_obs_box(s, a)[0] for a, s in zip(agents, obs_spaces)]
    if any(b.shape != boxes[0].shape for b in boxes):
        raise ValueError(
            f"Agents have observations of different shapes {[b.shape for b in boxes]}; wrap the env "
            "with supersuit.pad_observations_v0 so all agents share one observation size."
        )


# Attributes by which PettingZoo envs commonly declare their longest episode (mpe2: max_cycles).
EPISODE_LIMIT_ATTRIBUTES = ("max_cycles", "max_steps", "max_episode_steps", "n_steps")


def declared_episode_limit(env: ParallelEnv) -> int | None:
    """
    The longest an episode of ``env`` can last, in steps, when the env says so through one of
    :data:`EPISODE_LIMIT_ATTRIBUTES` on ``env.unwrapped``; ``None`` when it does not.

    :param env: the PettingZoo ParallelEnv
    :return: the time limit, or ``None``
    """
    unwrapped = getattr(env, "unwrapped", env)
    for name in EPISODE_LIMIT_ATTRIBUTES:
        value = getattr(unwrapped, name, None)
        if isinstance(value, (int, np.integer)) and not isinstance(value, bool) and value > 0:
            return int(value)
    return None


class TeamInfoWrapper(BaseParallelWrapper):
    """
    Writes what SuperSuit does not carry into agent 0's info and validates each step.

    It exposes plain float32 Box observations (a dict observation's ``"observation"``), keeps
    every possible agent present (an agent that left gets zeros, reward 0 and only action 0
    available, when ``black_death=True``) and reports the episode's end for all agents at once,
    with terminated and truncated apart: terminated only when every agent alive at the last step
    has terminated, truncated (bootstrapped) when any of them is truncated.

    :param env: the PettingZoo ParallelEnv
    :param black_death: allow agents to leave mid-episode. SuperSuit's ``black_death_v3`` is not
        used: in SuperSuit 3.11 it reports the end one step late and merges terminated with
        truncated, which would turn time limits into terminals.
    """

    def __init__(self, env: ParallelEnv, black_death: bool = False) -> None:
        check_parallel_env(env)
        super().__init__(env)
        self.black_death = black_death
        self.possible_agents = list(env.possible_agents)
        self.agents = list(self.possible_agents)
        first = self.possible_agents[0]
        self._box, self._dict_obs = _obs_box(env.observation_space(first), first)
        self._box = spaces.Box(self._box.low, self._box.high, self._box.shape, np.float32)
        self._n_actions = int(env.action_space(first).n)
        self._has_state: bool | None = None
        self._t = 0

    def observation_space(self, agent: str) -> spaces.Box:
        """
        The flat observation space of ``agent`` (the same for all agents).

        :param agent: agent name
        """
        return self._box

    def _state(self) -> np.ndarray | None:
        if self._has_state is False:
            return None
        try:
            state = np.asarray(self.env.state(), dtype=np.float32).ravel()
        except (NotImplementedError, AttributeError):
            if self._has_state:
                raise
            self._has_state = False
            return None
        self._has_state = True
        if not np.isfinite(state).all():
            raise ValueError(f"env.state() returned non-finite values at step {self._t}: {state}")
        return state

    def _team(
        self, obs: dict, infos: dict, alive: np.ndarray
    ) -> tuple[dict[str, np.ndarray], dict[str, Any], np.ndarray]:
        """Fill absent agents, split dict observations and build the action mask [N, A]."""
        out_obs, out_infos = {}, {}
        action_mask = np.ones((len(self.possible_agents), self._n_actions), dtype=bool)
        for n, agent in enumerate(self.possible_agents):
            # Only agent 0's info gets the team record: copy that one, not the env's dict.
            info = dict(infos.get(agent, {})) if n == 0 else infos.get(agent, {})
            o = obs.get(agent)
            if o is None:
                o = np.zeros(self._box.shape, np.float32)
            elif self._dict_obs:
                if "action_mask" in o:
                    action_mask[n] = np.asarray(o["action_mask"], dtype=bool)
                o = o["observation"]
            o = np.asarray(o, dtype=np.float32)
            if "action_mask" in info:
                action_mask[n] = np.asarray(info["action_mask"], dtype=bool)
            if not alive[n]:
                # An agent that left may only take the no-op action 0 (SMAC convention).
                action_mask[n] = False
                action_mask[n, 0] = True
            elif not np.isfinite(o).all():
                raise ValueError(f"Agent {agent!r} observed non-finite values at step {self._t}: {o}")
            if not action_mask[n].any():
                raise ValueError(
                    f"Agent {agent!r} has no valid action at step {self._t} (its action mask is all "
                    "zeros). Every live agent needs at least one available action, e.g. a no-op."
                )
            out_obs[agent], out_infos[agent] = o, info
        return out_obs, out_infos, action_mask

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        """
        Reset the env and record the team's first state, mask and alive flags.

        :param seed: seed for the underlying env
        :param options: reset options for the underlying env
        """
        obs, infos = self.env.reset(seed=seed, options=options)
        self._t = 0
        self.agents = list(self.possible_agents)
        live = set(self.env.agents)
        alive = np.array([a in live for a in self.possible_agents])
        obs, infos, action_mask = self._team(obs, infos, alive)
        record: TeamResetRecord = {"state": self._state(), "action_mask": action_mask, "alive": alive}
        infos[self.possible_agents[0]][RESET_KEY] = record
        return obs, infos

    def step(self, actions: dict) -> tuple[dict, dict, dict, dict, dict]:
        """
        Step the live agents and report the team's transition.

        :param actions: one action per possible agent (those of absent agents are dropped)
        """
        live = set(self.env.agents)
        obs, rewards, terms, truncs, infos = self.env.step({a: actions[a] for a in self.possible_agents if a in live})
        self._t += 1
        still = set(self.env.agents)
        ended = {a for a in live if terms.get(a, False) or truncs.get(a, False)} | (live - still)
        done = live <= ended
        if ended and not done and not self.black_death:
            raise ValueError(
                f"Agents {sorted(ended)} left the episode at step {self._t} while others play on. "
                "Pass black_death=True to EMIX / make_team_vec_env so departed agents are padded "
                "(zero observations, no-op action) and masked out of the energy term."
            )
        # A truncated agent is still there to bootstrap from; a terminated or vanished one is not.
        departed = {a for a in ended if terms.get(a, False) or not truncs.get(a, False)}
        alive = np.array([a in live and a not in departed for a in self.possible_agents])
        for agent, r in rewards.items():
            if not np.isfinite(r):
                raise ValueError(f"Agent {agent!r} got a non-finite reward {r} at step {self._t}.")
        obs, infos, action_mask = self._team(obs, infos, alive)
        # A time limit ends the episode without a true terminal: only terminated stops bootstrapping.
        # The team is terminated only when every agent alive at this step has terminated (or
        # vanished); if one is truncated, it is still there and the target bootstraps.
        terminated = bool(done and live <= departed)
        truncated = bool(done and not terminated)
        record: TeamStepRecord = {
            "state": self._state(),
            "action_mask": action_mask,
            "alive": alive,
            "terminated": terminated,
            # The agents that acted at this step: a "mean" team reward divides by them.
            "n_acting": len(live),
        }
        if done:
            record["obs"] = np.stack([obs[a] for a in self.possible_agents])
        infos[self.possible_agents[0]][STEP_KEY] = record
        flags_t = {a: terminated for a in self.possible_agents}
        flags_tr = {a: truncated for a in self.possible_agents}
        rewards = {a: float(rewards.get(a, 0.0)) for a in self.possible_agents}
        return obs, rewards, flags_t, flags_tr, infos


class TeamVecEnv(VecEnv):
    """
    A SuperSuit agent-slot vector env seen as ``n_envs`` teams.

    Observations are dicts with ``"obs"`` [n_envs, N, O], ``"action_mask"`` [n_envs, N, A],
    ``"alive"`` [n_envs, N] and, when the env implements ``state()``, ``"state"`` [n_envs, S].
    Actions are ``MultiDiscrete([A] * N)``. ``infos[i]`` is a :data:`TeamInfo`: on an episode
    end it holds ``terminal_observation``, ``terminated`` and SB3's ``TimeLimit.truncated``.

    :param slot_env: a SuperSuit gymnasium vector env over ``n_envs * n_agents`` agent slots,
        built from envs wrapped in :class:`TeamInfoWrapper`
    :param n_envs: number of env copies
    :param n_agents: number of agents per copy
    :param n_actions: number of actions per agent
    :param state_dim: size of the global state, or ``None`` when the env has no ``state()``
    :param reward_aggregation: how agents' rewards become the team reward, ``"sum"`` or ``"mean"``
        (over the agents that acted at that step, not those that left)
    :param max_episode_steps: the env's time limit when it declares one (``None``: unknown); used
        only to tell whether a training budget can reach the first gradient step
    :param black_death: whether the copies were wrapped to let agents leave mid-episode (the team
        env is the owner of this setting; EMIX reads it back to rebuild the env on ``load``)
    """

    def __init__(
        self,
        slot_env: gym.vector.VectorEnv,
        n_envs: int,
        n_agents: int,
        n_actions: int,
        state_dim: int | None,
        reward_aggregation: str = "sum",
        max_episode_steps: int | None = None,
        black_death: bool = False,
    ) -> None:
        if reward_aggregation not in REWARD_AGGREGATIONS:
            raise ValueError(f"reward_aggregation must be one of {REWARD_AGGREGATIONS}, got {reward_aggregation!r}")
        self.slot_env = slot_env
        self.n_agents = n_agents
        self.reward_aggregation = reward_aggregation
        self.black_death = black_death
        self.max_episode_steps = max_episode_steps
        obs_dim = slot_env.observation_space.shape[0]
        box = slot_env.observation_space
        obs_spaces = {
            "obs": spaces.Box(np.tile(box.low, (n_agents, 1)), np.tile(box.high, (n_agents, 1)), dtype=np.float32),
            "action_mask": spaces.MultiBinary([n_agents, n_actions]),
            "alive": spaces.MultiBinary(n_agents),
        }
        if state_dim is not None:
            obs_spaces["state"] = spaces.Box(-np.inf, np.inf, (state_dim,), np.float32)
        self.obs_dim = obs_dim
        self._actions: np.ndarray | None = None
        super().__init__(n_envs, spaces.Dict(obs_spaces), spaces.MultiDiscrete([n_actions] * n_agents))

    def _infos(self, infos: Any) -> list[dict]:
        # SuperSuit 3.11's ProcConcatVec.reset returns its infos still compressed per worker.
        if isinstance(self.slot_env, ProcConcatVec) and len(infos) != self.num_envs * self.n_agents:
            return decompress_info(self.num_envs * self.n_agents, self.slot_env.idx_starts, infos)
        return infos

    def _team_obs(self, obs: np.ndarray, records: Sequence[TeamResetRecord]) -> dict[str, np.ndarray]:
        out = {
            "obs": obs.reshape(len(records), self.n_agents, self.obs_dim),
            "action_mask": np.stack([r["action_mask"] for r in records]).astype(np.int8),
            "alive": np.stack([r["alive"] for r in records]).astype(np.int8),
        }
        if "state" in self.observation_space.spaces:
            out["state"] = np.stack([r["state"] for r in records])
        return out

    def reset(self) -> dict[str, np.ndarray]:
        """Reset every copy, seeded by the last ``seed`` call if any."""
        seed = self._seeds[0]
        obs, infos = self.slot_env.reset(seed=seed)
        infos = self._infos(infos)
        self._reset_seeds()
        records: list[TeamResetRecord] = [infos[i * self.n_agents][RESET_KEY] for i in range(self.num_envs)]
        self.reset_infos = [{} for _ in range(self.num_envs)]
        return self._team_obs(np.asarray(obs), records)

    def step_async(self, actions: np.ndarray) -> None:
        """
        Send one joint action per copy.

        :param actions: [n_envs, N] integer actions
        """
        self._actions = np.asarray(actions).reshape(self.num_envs * self.n_agents)

    def step_wait(self) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, list[TeamInfo]]:
        """Step every copy; finished copies are reset and their last observation kept in ``infos``."""
        obs, rewards, terms, truncs, infos = self.slot_env.step(self._actions)
        infos = self._infos(infos)
        rewards = np.asarray(rewards, dtype=np.float32).reshape(self.num_envs, self.n_agents)
        team_rewards = rewards.sum(1)
        dones = (np.asarray(terms) | np.asarray(truncs)).reshape(self.num_envs, self.n_agents).all(1)
        records: list[TeamResetRecord] = []
        out_infos: list[TeamInfo] = []
        for i in range(self.num_envs):
            agent_infos = infos[i * self.n_agents : (i + 1) * self.n_agents]
            step: TeamStepRecord = agent_infos[0][STEP_KEY]
            if self.reward_aggregation == "mean":
                # Agents that left get reward 0 and must not dilute the mean of those still playing.
                team_rewards[i] /= step["n_acting"]
            info: TeamInfo = {"agent_infos": agent_infos}
            if dones[i]:
                terminal = self._team_obs(step["obs"][None], [step])
                info["terminal_observation"] = {k: v[0] for k, v in terminal.items()}
                info["terminated"] = step["terminated"]
                info["TimeLimit.truncated"] = not step["terminated"]
                records.append(agent_infos[0][RESET_KEY])
            else:
                records.append(step)
            out_infos.append(info)
        return self._team_obs(np.asarray(obs), records), team_rewards, dones, out_infos

    def close(self) -> None:
        """Close every copy (and SuperSuit's worker processes)."""
        self.slot_env.close()

    def get_images(self) -> list[Any]:
        """
        Each copy's ``render()`` (a frame when the env was built with ``render_mode="rgb_array"``;
        SB3's ``VecEnv.get_images``, which ``VecVideoRecorder`` reads).

        :return: one frame per copy
        """
        return self.env_method("render")

    def _par_envs(self, indices: Any) -> list[ParallelEnv]:
        if isinstance(self.slot_env, ProcConcatVec):
            raise AttributeError("Env attributes are not reachable when the env copies run in subprocesses.")
        return [self.slot_env.vec_envs[i].par_env for i in self._get_indices(indices)]

    def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
        """
        Read an attribute of the ParallelEnv copies.

        :param attr_name: attribute name
        :param indices: which copies
        """
        if attr_name == "render_mode":
            return [getattr(self.slot_env, "render_mode", None) for _ in self._get_indices(indices)]
        return [getattr(env, attr_name) for env in self._par_envs(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
        """
        Set an attribute of the ParallelEnv copies.

        :param attr_name: attribute name
        :param value: new value
        :param indices: which copies
        """
        for env in self._par_envs(indices):
            setattr(env, attr_name, value)

    def env_method(self, method_name: str, *method_args: Any, indices: Any = None, **method_kwargs: Any) -> list[Any]:
        """
        Call a method of the ParallelEnv copies.

        :param method_name: method name
        :param method_args: positional arguments
        :param indices: which copies
        :param method_kwargs: keyword arguments
        """
        return [getattr(env, method_name)(*method_args, **method_kwargs) for env in self._par_envs(indices)]

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: Any = None) -> list[bool]:
        """
        Gymnasium wrappers do not apply to PettingZoo envs: always ``False``.

        :param wrapper_class: the wrapper class
        :param indices: which copies
        """
        return [False for _ in self._get_indices(indices)]


def team_env_settings(env: VecEnv) -> dict[str, Any]:
    """
    The team settings a team VecEnv was built with, read through any VecEnv wrappers.

    :param env: a team VecEnv from :func:`make_team_vec_env`
    :return: ``{"black_death": ..., "reward_aggregation": ...}`` (:data:`TEAM_SETTINGS`), the
        keyword arguments that rebuild the same team view around a ParallelEnv
    """
    return {
        "black_death": bool(getattr(env, "black_death", False)),
        "reward_aggregation": getattr(env, "reward_aggregation", "sum"),
    }


def as_team_vec_env(
    env: ParallelEnvLike | VecEnv,
    n_envs: int = 1,
    num_cpus: int = 0,
    black_death: bool | None = None,
    reward_aggregation: str | None = None,
) -> VecEnv:
    """
    The team VecEnv an algorithm trains on: a ParallelEnv (or a callable returning one) is
    wrapped by :func:`make_team_vec_env`; a team VecEnv is checked and returned as it is, and
    since it owns its team settings, any given here must match its own.

    :param env: a ParallelEnv, a zero-argument callable returning one, or a team VecEnv
    :param n_envs: env copies when wrapping
    :param num_cpus: worker processes for the copies when wrapping
    :param black_death: allow agents to leave (``None``: ``False`` when wrapping, the VecEnv's own otherwise)
    :param reward_aggregation: ``"sum"`` or ``"mean"`` (``None``: ``"sum"`` when wrapping, the VecEnv's own)
    :return: the team VecEnv
    """
    if not isinstance(env, VecEnv):
        return make_team_vec_env(env, n_envs, num_cpus, bool(black_death), reward_aggregation or "sum")
    check_team_vec_env(env)
    given = {"black_death": black_death, "reward_aggregation": reward_aggregation}
    own = team_env_settings(env)
    differing = {k: v for k, v in given.items() if v is not None and v != own[k]}
    if differing:
        raise ValueError(
            f"{differing} differ from the team VecEnv's own settings {own}: they are "
            "env settings. Pass them to make_team_vec_env, or pass EMIX the ParallelEnv itself."
        )
    return env


def make_team_vec_env(
    env: ParallelEnvLike,
    n_envs: int = 1,
    num_cpus: int = 0,
    black_death: bool = False,
    reward_aggregation: str = "sum",
    monitor: bool = True,
) -> VecEnv:
    """
    Build the team VecEnv EMIX trains on, through SuperSuit.

    :param env: a PettingZoo ParallelEnv (cloned with cloudpickle for each copy) or a
        zero-argument callable returning one
    :param n_envs: number of env copies stepped together
    :param num_cpus: worker processes for the copies (SuperSuit ``concat_vec_envs_v1``); 0 or 1
        keeps them in this process
    :param black_death: allow agents to leave mid-episode (padded, action-masked, out of the energy)
    :param reward_aggregation: team reward from the agents' rewards: ``"sum"`` (EPyMARL's default)
        or ``"mean"`` (over the agents that acted at that step, not those that left)
    :param monitor: wrap in SB3's ``VecMonitor`` so episodes are counted and logged
    :return: the team VecEnv
    """
    if isinstance(n_envs, bool) or not isinstance(n_envs, (int, np.integer)) or n_envs < 1:
        raise ValueError(f"n_envs must be a positive integer (env copies), got {n_envs!r}")
    if callable(env) and not isinstance(env, (ParallelEnv, AECEnv)):
        env = env()
    wrapped = TeamInfoWrapper(env, black_death=black_death)
    _, infos = wrapped.reset()
    first: TeamResetRecord = infos[wrapped.possible_agents[0]][RESET_KEY]
    state = first["state"]
    slot_env = ss.concat_vec_envs_v1(
        ss.pettingzoo_env_to_vec_env_v1(wrapped), n_envs, num_cpus=num_cpus, base_class="gymnasium"
    )
    team = TeamVecEnv(
        slot_env,
        n_envs=int(n_envs),
        n_agents=len(wrapped.possible_agents),
        n_actions=wrapped._n_actions,
        state_dim=None if state is None else state.shape[0],
        reward_aggregation=reward_aggregation,
        max_episode_steps=declared_episode_limit(env),
        black_death=black_death,
    )
    return VecMonitor(team) if monitor else team


def describe_team_space(observation_space: Any, action_space: Any) -> str:
    """
    One line on a team VecEnv's sizes, for error messages.

    :param observation_space: the team Dict observation space
    :param action_space: the team ``MultiDiscrete`` action space
    :return: e.g. ``"3 agents, 18 observations, 5 actions, state 54"``
    """
    try:
        n_agents, obs_dim = observation_space["obs"].shape
        state = observation_space["state"].shape[0] if "state" in observation_space.spaces else "none"
        return f"{n_agents} agents, {obs_dim} observations, {int(action_space.nvec[0])} actions, state {state}"
    except (KeyError, TypeError, AttributeError, ValueError):
        return f"observations {observation_space}, actions {action_space}"


def check_team_observation(observation: Any) -> None:
    """
    Check that ``observation`` is a team observation (what a team VecEnv's ``reset``/``step`` return).

    :param observation: what was given to :meth:`EMIX.predict`
    """
    if isinstance(observation, dict) and {"obs", "action_mask"} <= set(observation):
        return
    given = (
        f"a dict with keys {sorted(map(str, observation))} (a PettingZoo per-agent observation?)"
        if isinstance(observation, dict)
        else f"a {type(observation).__name__}"
    )
    raise ValueError(
        f"EMIX.predict takes the team observation, a dict with keys {sorted(TEAM_OBS_KEYS)} (and 'state' "
        f"when the env has one), got {given}. Step the env through its team VecEnv: "
        "env = sb3_emix.make_team_vec_env(parallel_env); obs = env.reset(); actions, state = "
        "model.predict(obs, state); obs, rewards, dones, infos = env.step(actions)."
    )


def check_team_vec_env(env: VecEnv) -> None:
    """
    Check that ``env`` is a team VecEnv (from :func:`make_team_vec_env`).

    :param env: the VecEnv
    """
    space = env.observation_space
    if not hasattr(space, "spaces") or not TEAM_OBS_KEYS <= set(space.spaces):
        raise TypeError(
            f"EMIX needs a team VecEnv (observations with keys {sorted(TEAM_OBS_KEYS)}), got observation "
            f"space {space}. Pass the PettingZoo ParallelEnv itself, or sb3_emix.make_team_vec_env(env)."
        )
