"""The EMIX policy: it owns every network (agents, mixers, the surprise mixer) and acts.

The networks have files of their own (``agents.py``, ``mixers.py``, ``surprise.py``).
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Iterable
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import Schedule
from torch import nn

from sb3_emix.agents import AgentSnapshot, RNNAgent
from sb3_emix.arguments import check_structure_arguments
from sb3_emix.mixers import Mixer, QMixer
from sb3_emix.surprise import SurpriseMixer, SurpriseScale
from sb3_emix.utils import derived_seed


class EMIXPolicy(BasePolicy):
    """
    Policy owning every EMIX network: the agent and its target, the mixer and ``n_target_mixers``
    target mixers, the surprise mixer (fixed: it is its own target), the ``scaled`` reading's
    running statistics, and one optimizer over the agent and the mixer.

    :param observation_space: the team VecEnv's Dict observation space
    :param action_space: the team VecEnv's ``MultiDiscrete([A] * N)`` action space
    :param lr_schedule: learning rate schedule
    :param mixer: name of a mixer in :data:`~sb3_emix.mixers.MIXERS` (``"qmix"``, ``"vdn"``)
    :param mixer_class: a :class:`~sb3_emix.mixers.Mixer` subclass to use instead of the named one
    :param mixer_kwargs: keyword arguments of ``mixer_class`` (default: none; QMIX's sizes come
        from ``mixer_embed_dim`` and ``hypernet_dim``)
    :param n_target_mixers: number m of target mixers (Maxmin over them)
    :param use_surprise: build the surprise mixers (``beta > 0``)
    :param surprise_update: reading of the surprise term, one of :data:`~sb3_emix.surprise.SURPRISE_UPDATES`; in
        both the surprise mixer keeps its initial weights (it is not optimised and serves as its
        own target), and ``"scaled"`` adds :class:`~sb3_emix.surprise.SurpriseScale`'s running statistics
    :param agent_hidden_dim: GRU hidden size of the agent
    :param mixer_embed_dim: QMIX mixing embedding size
    :param hypernet_dim: QMIX hypernetwork hidden size
    :param surprise_hidden_dim: width of the surprise mixer
    :param optimizer_class: optimizer (RMSprop, as in the paper, or e.g. ``th.optim.Adam``)
    :param optimizer_kwargs: optimizer arguments; RMSprop defaults to ``alpha=0.99, eps=1e-5``, and
        every optimizer that takes ``foreach`` to ``foreach=True``
    """

    def __init__(
        self,
        observation_space: spaces.Dict,
        action_space: spaces.MultiDiscrete,
        lr_schedule: Schedule,
        mixer: str = "qmix",
        mixer_class: type[Mixer] | None = None,
        mixer_kwargs: dict[str, Any] | None = None,
        n_target_mixers: int = 2,
        use_surprise: bool = True,
        surprise_update: str = "scaled",
        agent_hidden_dim: int = 64,
        mixer_embed_dim: int = 32,
        hypernet_dim: int = 64,
        surprise_hidden_dim: int = 256,
        optimizer_class: type[th.optim.Optimizer] = th.optim.RMSprop,
        optimizer_kwargs: dict[str, Any] | None = None,
    ) -> None:
        mixer_class = check_structure_arguments(mixer, mixer_class, surprise_update, n_target_mixers)
        if optimizer_class is th.optim.RMSprop:
            # The paper's RMSprop settings (PyMARL's), unless overridden one by one.
            optimizer_kwargs = {"alpha": 0.99, "eps": 1e-5, **(optimizer_kwargs or {})}
        if "foreach" in inspect.signature(optimizer_class).parameters:
            # foreach is torch's default on CUDA only; on the CPU it is faster too, same result.
            optimizer_kwargs = {"foreach": True, **(optimizer_kwargs or {})}
        super().__init__(
            observation_space, action_space, optimizer_class=optimizer_class, optimizer_kwargs=optimizer_kwargs
        )
        self.n_agents, self.obs_dim = observation_space["obs"].shape
        self.n_actions = int(action_space.nvec[0])
        self.state_dim = (
            observation_space["state"].shape[0] if "state" in observation_space.spaces else self.n_agents * self.obs_dim
        )
        self.mixer_kind, self.mixer_class, self.n_target_mixers = mixer, mixer_class, n_target_mixers
        self.mixer_kwargs = dict(mixer_kwargs or {})
        self.use_surprise = use_surprise
        self.surprise_update = surprise_update
        self.net_args = {
            "agent_hidden_dim": agent_hidden_dim,
            "mixer_embed_dim": mixer_embed_dim,
            "hypernet_dim": hypernet_dim,
            "surprise_hidden_dim": surprise_hidden_dim,
        }
        # Each module draws its initial weights from a generator of its own, derived from one draw of
        # torch's global generator (which SB3 seeds from `seed`): QMIX, TwinQMIX and EMIX with one
        # seed then start from the same agent and mixer, whatever else each of them builds.
        base_seed = int(th.randint(0, 2**62, ()).item())

        def build(stream: str, make: Callable[[], nn.Module]) -> nn.Module:
            with th.random.fork_rng(devices=[]):
                th.manual_seed(derived_seed(base_seed, stream))
                return make()

        self.agent = build("agent", lambda: RNNAgent(self.obs_dim, self.n_actions, self.n_agents, agent_hidden_dim))
        self.agent_target = build(
            "agent_target", lambda: RNNAgent(self.obs_dim, self.n_actions, self.n_agents, agent_hidden_dim)
        )
        self.mixer = build("mixer", lambda: self._make_mixer(1))
        self.mixer_targets = build("mixer_targets", lambda: self._make_mixer(n_target_mixers))
        self.surprise_mixer = (
            build("surprise_mixer", lambda: SurpriseMixer(self.state_dim, surprise_hidden_dim))
            if use_surprise
            else None
        )
        use_scale = use_surprise and surprise_update == "scaled"
        self.surprise_scale = SurpriseScale(self.state_dim) if use_scale else None
        self.online_parameters = [p for module in (self.agent, self.mixer) for p in module.parameters()]
        self.agent_target.load_state_dict(self.agent.state_dict())
        for head in range(n_target_mixers):
            self.mixer_targets.copy_head_from(self.mixer, head)
        # The gradient step each target mixer's snapshot was taken at (saved, shared with the learner).
        self.register_buffer("target_snapshot_steps", th.zeros(n_target_mixers, dtype=th.long))
        for module in (self.agent_target, self.mixer_targets, self.surprise_mixer):
            if module is not None:
                module.requires_grad_(False)
        self.optimizer = self.optimizer_class(self.online_parameters, lr=lr_schedule(1), **self.optimizer_kwargs)

    def _make_mixer(self, n_heads: int) -> Mixer:
        kwargs = dict(self.mixer_kwargs)
        if issubclass(self.mixer_class, QMixer):
            kwargs = {
                "embed_dim": self.net_args["mixer_embed_dim"],
                "hypernet_dim": self.net_args["hypernet_dim"],
                **kwargs,
            }
        return self.mixer_class(self.n_agents, self.state_dim, n_heads, **kwargs)

    @th.no_grad()
    def update_targets(self, mixer_heads: Iterable[int], n_updates: int) -> None:
        """
        Copy agent -> target agent and the mixer into the given target heads (one in the round
        robin, every head at the first update), so the m target mixers hold the m most recent mixer
        snapshots. The surprise mixer is fixed: its own target.

        :param mixer_heads: which target mixers receive the snapshot
        :param n_updates: gradient steps taken so far (recorded as the snapshot's step)
        """
        self.agent_target.load_state_dict(self.agent.state_dict())
        for head in mixer_heads:
            self.mixer_targets.copy_head_from(self.mixer, head)
            self.target_snapshot_steps[head] = n_updates

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            mixer=self.mixer_kind,
            mixer_class=self.mixer_class,
            mixer_kwargs=self.mixer_kwargs,
            n_target_mixers=self.n_target_mixers,
            use_surprise=self.use_surprise,
            surprise_update=self.surprise_update,
            **self.net_args,
        )
        return data

    def initial_state(self, n_envs: int) -> tuple[th.Tensor, th.Tensor]:
        """
        The recurrent state at an episode start: zero hidden state, no previous action.

        :param n_envs: number of env copies
        :return: hidden [n_envs, N, H] and previous actions [n_envs, N] (-1)
        """
        hidden = th.zeros(n_envs, self.n_agents, self.agent.hidden_dim, device=self.device)
        prev = th.full((n_envs, self.n_agents), -1, dtype=th.long, device=self.device)
        return hidden, prev

    def reset_states(
        self, hidden: th.Tensor, prev_actions: th.Tensor, episode_starts: np.ndarray
    ) -> tuple[th.Tensor, th.Tensor]:
        """
        The recurrent state with the env copies that start a new episode reset: a zero hidden
        state and no previous action there (:meth:`initial_state`), the others unchanged.

        :param hidden: [n_envs, N, H] GRU state
        :param prev_actions: [n_envs, N] previous actions
        :param episode_starts: [n_envs] bool, the copies whose new episode starts now
        :return: hidden state and previous actions
        """
        starts = th.as_tensor(episode_starts, device=self.device)
        return hidden.masked_fill(starts[:, None, None], 0.0), prev_actions.masked_fill(starts[:, None], -1)

    def predict(
        self,
        observation: dict[str, np.ndarray],
        state: tuple[np.ndarray, np.ndarray] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
        epsilon: float = 0.0,
        rng: np.random.Generator | None = None,
    ) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray]]:
        """
        Joint actions for a team observation, carrying the GRU state as sb3-contrib's recurrent
        policies do.

        :param observation: team observation dict (``[n_envs, ...]`` per key, or one env's)
        :param state: ``(hidden [n_envs, N, H], previous actions [n_envs, N])`` returned by the
            last call, or ``None`` at the start
        :param episode_start: [n_envs] bool, where a new episode starts (state is reset there)
        :param deterministic: unused: exploration is ``epsilon``, which the algorithm owns
            (:meth:`EMIX.predict` passes its rate unless ``deterministic``)
        :param epsilon: probability that an agent acts uniformly among its available actions
        :param rng: the generator exploration draws from (default: numpy's global one)
        :return: actions ([n_envs, N], or [N] for one env's observation) and the next state
        """
        vectorized = self._check_prediction_shapes(observation, state, episode_start)
        if not vectorized:
            observation = {k: np.asarray(v)[None] for k, v in observation.items()}
        obs = th.as_tensor(observation["obs"], device=self.device)
        action_mask = th.as_tensor(observation["action_mask"], device=self.device).bool()
        n = obs.shape[0]
        if state is None:
            hidden, prev = self.initial_state(n)
        else:
            hidden = th.as_tensor(np.asarray(state[0]), device=self.device, dtype=th.float32)
            prev = th.as_tensor(np.asarray(state[1]), device=self.device, dtype=th.long)
        if episode_start is not None:
            hidden, prev = self.reset_states(hidden, prev, np.asarray(episode_start, dtype=bool).reshape(n))
        agent = self.agent.for_acting(n)
        actions_th, hidden = self.act(obs.float(), action_mask, hidden, prev, epsilon, agent, rng)
        actions = actions_th.cpu().numpy()
        next_state = (hidden.cpu().numpy(), actions)
        return (actions if vectorized else actions[0]), next_state

    def _check_prediction_shapes(
        self,
        observation: dict[str, np.ndarray],
        state: tuple[np.ndarray, np.ndarray] | None,
        episode_start: np.ndarray | None,
    ) -> bool:
        """
        Check the shapes :meth:`predict` is given against this policy's observation space, so that
        a model used on another env gets a sentence instead of a matmul error from inside the agent.

        :param observation: the team observation (its keys are already checked)
        :param state: the recurrent state given to :meth:`predict`, or ``None``
        :param episode_start: the episode starts given to :meth:`predict`, or ``None``
        :return: whether the observation holds several envs (``[n_envs, N, ...]``)
        :raises ValueError: a key's shape, or the state's, is not the one this policy acts on
        """
        obs_shape = np.shape(observation["obs"])
        vectorized = len(obs_shape) == 3
        n_envs = obs_shape[0] if vectorized else None
        for key in ("obs", "action_mask"):
            expected = self.observation_space[key].shape  # (N, O) and (N, A)
            given = np.shape(observation[key])
            if given != ((n_envs, *expected) if vectorized else expected):
                what = {"obs": "observation features", "action_mask": "actions"}[key]
                raise ValueError(
                    f"predict: observation[{key!r}] has shape {given}, expected {expected} for one env or "
                    f"(n_envs, {', '.join(map(str, expected))}) ({expected[0]} agents, {expected[1]} {what} "
                    "each): this model was trained on another env, or the observation is not its team VecEnv's"
                )
        n = n_envs or 1
        if episode_start is not None and np.size(episode_start) != n:
            raise ValueError(
                f"predict: episode_start has {np.size(episode_start)} values, expected one per env ({n}): "
                f"the observation holds {n} env(s)"
            )
        if state is not None:
            expected_state = ((n, self.n_agents, self.agent.hidden_dim), (n, self.n_agents))
            given_state = (np.shape(state[0]), np.shape(state[1]))
            if given_state != expected_state:
                raise ValueError(
                    f"predict: state has shapes {given_state}, expected {expected_state} (hidden state and previous "
                    f"actions of {n} env(s)): pass the state the last predict returned for these envs, or "
                    "None at an episode start"
                )
        return vectorized

    def act(
        self,
        obs: th.Tensor,
        action_mask: th.Tensor,
        hidden: th.Tensor,
        prev_actions: th.Tensor,
        epsilon: float = 0.0,
        agent: RNNAgent | AgentSnapshot | None = None,
        rng: np.random.Generator | None = None,
    ) -> tuple[th.Tensor, th.Tensor]:
        """
        One step of per-agent epsilon-greedy acting; masked actions are never chosen.

        :param obs: [E, N, O] observations
        :param action_mask: [E, N, A] bool available actions
        :param hidden: [E, N, H] GRU state
        :param prev_actions: [E, N] previous actions (-1 at an episode start)
        :param epsilon: probability that an agent acts uniformly among its available actions
        :param agent: the agent network to act with, or its :meth:`RNNAgent.for_acting` (default:
            this policy's; ``overlap_learning`` acts with a copy while the policy's is being trained)
        :param rng: the generator exploration draws from (default: numpy's global one); the same
            draws at every step whatever the Q-values, so that one seed explores alike in every method
        :return: actions [E, N] and the new hidden state
        """
        with th.no_grad():
            q, hidden = (self.agent if agent is None else agent).step(obs, prev_actions, hidden)
            mask = action_mask.cpu().numpy()
            actions = np.where(mask, q.cpu().numpy(), -np.inf).argmax(-1)
            if epsilon > 0:
                draw = np.random.random if rng is None else rng.random
                # argmax of uniform noise over the available actions is a uniform valid action.
                random = np.where(mask, draw(mask.shape), -1.0).argmax(-1)
                explore = draw(actions.shape) < epsilon
                actions = np.where(explore, random, actions)
        return th.from_numpy(actions).to(hidden.device), hidden

    def forward(self, obs: dict[str, th.Tensor], deterministic: bool = True) -> th.Tensor:
        """
        Greedy joint actions for one step from a fresh (episode-start) hidden state.

        Recurrent use goes through :meth:`predict`, which carries the hidden state.

        :param obs: team observation dict of tensors ([E, ...] per key)
        :param deterministic: unused; acting here is always greedy
        :return: [E, N] actions
        """
        return self._predict(obs, deterministic)

    def _predict(self, observation: dict[str, th.Tensor], deterministic: bool = True) -> th.Tensor:
        hidden, prev = self.initial_state(observation["obs"].shape[0])
        actions, _ = self.act(observation["obs"].float(), observation["action_mask"].bool(), hidden, prev)
        return actions
