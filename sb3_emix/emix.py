"""EMIX: Energy-based MIXer (Suri et al., 2020, https://arxiv.org/abs/2009.09842)."""

from __future__ import annotations

import copy
import io
import math
import pathlib
import warnings
from collections.abc import Iterable
from typing import Any, ClassVar, NamedTuple, TypeVar

import numpy as np
import torch as th
from pettingzoo.utils.env import ParallelEnv
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.save_util import load_from_zip_file
from stable_baselines3.common.type_aliases import MaybeCallback, RolloutReturn, TrainFreq, TrainFrequencyUnit
from stable_baselines3.common.utils import should_collect_more_steps
from stable_baselines3.common.vec_env import VecEnv

from sb3_emix.buffers import EpisodeAccumulator, EpisodeBatch, EpisodeReplayBuffer
from sb3_emix.learner import LearnerError, LearnerProcess
from sb3_emix.policies import LOADABLE_AS, REMOVED_SURPRISE_UPDATES, EMIXPolicy, RNNAgent, removed_reading_message
from sb3_emix.utils import atomic_save, deferred_interrupt
from sb3_emix.vec_env import make_team_vec_env, team_env_settings

SelfEMIX = TypeVar("SelfEMIX", bound="EMIX")


class RolloutState(NamedTuple):
    """
    The env's episodes in progress, carried from one ``collect_rollouts`` to the next (the
    recurrent state of sb3-contrib's ``RNNStates``, plus the half-collected episodes).

    :param episodes: the transitions of every env copy's current episode
    :param hidden: [n_envs, N, H] GRU state of each agent
    :param prev_actions: [n_envs, N] previous actions (-1 at an episode start)
    """

    episodes: EpisodeAccumulator
    hidden: th.Tensor
    prev_actions: th.Tensor


TEAM_OBS_KEYS = {"obs", "action_mask", "alive"}
# Agent-steps (episodes x (T+1) x N) per backward pass: bounds the learner's activation memory.
MAX_ROWS_PER_CHUNK = 8192
# Episodes between log dumps: 16 tables in 100k steps of 25-step episodes (SB3's 4 printed 1,000).
DEFAULT_LOG_INTERVAL = 250


class EMIX(OffPolicyAlgorithm):
    """
    EMIX: QMIX with a Maxmin target over several target mixers and an energy-based surprise
    term in the TD target (Suri, Shi, Plataniotis, Lawryshyn, 2020,
    https://arxiv.org/abs/2009.09842). The exact update is in ``docs/algorithm.md``.

    QMIX, TwinQMIX and VDN are settings of this class: ``beta=0, n_target_mixers=1``;
    ``beta=0, n_target_mixers=2``; ``mixer="vdn", beta=0, n_target_mixers=1``.

    :param policy: ``"MlpPolicy"`` or a subclass of :class:`~sb3_emix.policies.EMIXPolicy`
    :param env: a PettingZoo ParallelEnv, a zero-argument callable returning one, or a team
        VecEnv from :func:`~sb3_emix.make_team_vec_env` (``None`` only when loading)
    :param learning_rate: learning rate, constant or a schedule of the remaining progress
    :param buffer_size: replay buffer capacity in episodes
    :param learning_starts: episodes in the buffer before the first gradient step (at least
        ``batch_size`` are always needed)
    :param batch_size: episodes per gradient step
    :param gamma: discount factor
    :param beta: weight of the energy (surprise) term; 0 disables it
    :param surprise_update: how the paper's surprise term is read (``docs/algorithm.md``,
        "Readings of the surprise term"); in both the surprise mixer keeps its initial weights
        (Algorithm 1): ``"frozen"`` (the default, the paper's: ``beta * E`` is added to the
        target) or ``"scaled"`` (ours: standardised inputs and ``beta * rho_r * clip(E / rho_E,
        -3, 3)``, so that beta is the term's size relative to a typical per-step reward)
    :param n_target_mixers: number m of target mixers; the TD target takes their minimum
    :param mixer: ``"qmix"`` (monotonic hypernetwork mixer) or ``"vdn"`` (sum)
    :param target_update_interval: collected episodes between target updates
    :param exploration_initial_eps: initial per-agent epsilon
    :param exploration_final_eps: final per-agent epsilon
    :param exploration_steps: joint env steps over which epsilon anneals linearly
    :param train_freq: collect this much between trainings, ``(n, "episode")`` or ``(n, "step")``
    :param gradient_steps: gradient steps per ``train_freq`` (with ``"episode"``, per ``n``
        collected episodes; several env copies finishing together get one each)
    :param max_grad_norm: clip of the global gradient norm
    :param overlap_learning: in ``learn()``, take each round of gradient steps in a learner
        process (on a second core, the weights in shared memory) while the next episodes are
        collected; acting then uses the agent's weights one round behind (``docs/algorithm.md``,
        "Overlapped learning"). Two runs with the same seed still give identical parameters.
        CPU only; a script using it needs the ``if __name__ == "__main__":`` guard (the learner
        process is spawned)
    :param n_envs: env copies when ``env`` is a ParallelEnv (ignored for a VecEnv)
    :param num_cpus: worker processes for the env copies (0 or 1: in this process)
    :param black_death: allow agents to leave mid-episode (padded, masked out of the energy);
        an env setting: used to wrap a ParallelEnv (default ``False``), and for a team VecEnv it
        must be left out or match the VecEnv's own
    :param reward_aggregation: team reward from the agents' rewards, ``"sum"`` (default) or
        ``"mean"``; an env setting, like ``black_death``
    :param replay_buffer_class: replay buffer class (an :class:`EpisodeReplayBuffer` subclass)
    :param replay_buffer_kwargs: keyword arguments for the replay buffer
    :param stats_window_size: episodes averaged in ``rollout/`` logs
    :param tensorboard_log: tensorboard log folder (``None``: no tensorboard)
    :param policy_kwargs: policy arguments (sizes, ``optimizer_class``, ``optimizer_kwargs``)
    :param verbose: 0 none, 1 training info, 2 debug
    :param seed: seed for numpy, torch, the action space and the env's first reset
    :param device: ``"cpu"``, ``"cuda"`` or ``"auto"``
    :param _init_setup_model: build the networks now (``False`` when loading)
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": EMIXPolicy}
    policy: EMIXPolicy
    replay_buffer: EpisodeReplayBuffer

    def __init__(
        self,
        policy: str | type[EMIXPolicy],
        env: ParallelEnv | VecEnv | Any | None,
        learning_rate: float | Any = 5e-4,
        buffer_size: int = 5000,
        learning_starts: int = 32,
        batch_size: int = 32,
        gamma: float = 0.99,
        beta: float = 0.01,
        surprise_update: str = "frozen",
        n_target_mixers: int = 2,
        mixer: str = "qmix",
        target_update_interval: int = 200,
        exploration_initial_eps: float = 1.0,
        exploration_final_eps: float = 0.01,
        exploration_steps: int = 50_000,
        train_freq: int | tuple[int, str] = (1, "episode"),
        gradient_steps: int = 1,
        max_grad_norm: float = 10.0,
        overlap_learning: bool = False,
        n_envs: int = 1,
        num_cpus: int = 0,
        black_death: bool | None = None,
        reward_aggregation: str | None = None,
        replay_buffer_class: type[EpisodeReplayBuffer] | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ) -> None:
        if isinstance(policy, str):
            if policy not in self.policy_aliases:
                raise ValueError(f"Unknown policy {policy!r}; EMIX has {list(self.policy_aliases)}")
            # SB3 refuses the "MlpPolicy" string with Dict observations; the class is accepted.
            policy = self.policy_aliases[policy]
        if buffer_size < 1:
            raise ValueError(f"buffer_size must be >= 1 (replay buffer capacity in episodes), got {buffer_size}")
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1 (episodes per gradient step), got {batch_size}")
        if batch_size > buffer_size:
            raise ValueError(
                f"batch_size={batch_size} episodes is more than the replay buffer holds (buffer_size={buffer_size} "
                "episodes), so no gradient step could ever be taken: lower batch_size or raise buffer_size."
            )
        if env is not None and not isinstance(env, VecEnv):
            env = make_team_vec_env(env, n_envs, num_cpus, bool(black_death), reward_aggregation or "sum")
        elif env is not None:
            check_team_vec_env(env)
            given = {"black_death": black_death, "reward_aggregation": reward_aggregation}
            # The team VecEnv owns these; with one given, the arguments only build a ParallelEnv's.
            own = team_env_settings(env)
            differing = {k: v for k, v in given.items() if v is not None and v != own[k]}
            if differing:
                raise ValueError(
                    f"{differing} differ from the team VecEnv's own settings {own}: they are "
                    "env settings. Pass them to make_team_vec_env, or pass EMIX the ParallelEnv itself."
                )
        if beta < 0:
            raise ValueError(f"beta must be >= 0, got {beta}")
        if gradient_steps < 0:
            raise ValueError(
                f"gradient_steps must be >= 0 (gradient steps per train_freq), got {gradient_steps}; "
                "EMIX trains on whole episodes, so SB3's -1 ('one per collected step') has no meaning here."
            )
        super().__init__(
            policy,
            env,
            learning_rate,
            buffer_size,
            learning_starts,
            batch_size,
            tau=1.0,
            gamma=gamma,
            train_freq=train_freq,
            gradient_steps=gradient_steps,
            replay_buffer_class=replay_buffer_class or EpisodeReplayBuffer,
            replay_buffer_kwargs=replay_buffer_kwargs,
            policy_kwargs=policy_kwargs,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            seed=seed,
            sde_support=False,
            support_multi_env=True,
        )
        self.beta = beta
        self.target_update_interval = target_update_interval
        self.exploration_initial_eps = exploration_initial_eps
        self.exploration_final_eps = exploration_final_eps
        self.exploration_steps = exploration_steps
        self.max_grad_norm = max_grad_norm
        self.overlap_learning = overlap_learning
        self.exploration_rate = exploration_initial_eps
        self._n_target_updates = 0
        # What load() needs to rebuild the team env around a ParallelEnv; read from the env, its owner.
        self._team_env_settings = team_env_settings(self.env) if self.env is not None else {}
        # The policy owns its structure (as QRDQN's policy owns n_quantiles); read it back from there.
        self.policy_kwargs.update(
            mixer=mixer,
            n_target_mixers=n_target_mixers,
            use_surprise=beta > 0,
            surprise_update=surprise_update,
        )
        if _init_setup_model:
            self._setup_model()

    def _setup_model(self) -> None:
        super()._setup_model()
        self._rollout: RolloutState | None = None
        self._learner: LearnerProcess | None = None
        self._actor: RNNAgent | None = None  # the acting copy of the agent under overlap_learning
        # Whether the optimizer's state is the learner process's (newer than policy.optimizer's).
        self._optimizer_in_learner = False

    @property
    def n_target_mixers(self) -> int:
        """Number m of target mixers (owned by the policy)."""
        return self.policy.n_target_mixers

    @property
    def mixer(self) -> str:
        """Name of the mixer (owned by the policy)."""
        return self.policy.mixer_name

    @property
    def surprise_update(self) -> str:
        """Reading of the surprise term (owned by the policy, which builds the networks it needs)."""
        return self.policy.surprise_update

    def set_env(self, env: ParallelEnv | VecEnv, force_reset: bool = True) -> None:
        """
        Train or evaluate on another env with the same spaces; a ParallelEnv is wrapped with the
        team settings of the current one (``black_death``, ``reward_aggregation``).

        :param env: the new env
        :param force_reset: reset it before the next ``learn``
        """
        if not isinstance(env, VecEnv):
            env = make_team_vec_env(env, **self._team_env_settings)
        check_team_vec_env(env)
        super().set_env(env, force_reset)
        self._team_env_settings = team_env_settings(env)

    def _on_step(self) -> None:
        """Anneal epsilon linearly over ``exploration_steps`` joint steps; called after every step."""
        progress = min(1.0, self.num_timesteps / max(1, self.exploration_steps))
        start, end = self.exploration_initial_eps, self.exploration_final_eps
        self.exploration_rate = start + (end - start) * progress
        self.logger.record("rollout/exploration_rate", self.exploration_rate)

    def _on_episode_end(self) -> None:
        """Target updates count collected episodes (``target_update_interval``)."""
        if self._episode_num % self.target_update_interval == 0:
            # The targets copy the online weights as they are after the last round of steps.
            self._finish_learning()
            self.policy.update_targets(self._n_target_updates % self.n_target_mixers)
            self._n_target_updates += 1

    def _loss(self, batch: EpisodeBatch, n_real: th.Tensor | None = None) -> tuple[th.Tensor, dict[str, th.Tensor]]:
        """
        The EMIX loss of ``docs/algorithm.md``, term by term.

        :param batch: sampled episodes
        :param n_real: real transitions of the whole batch when ``batch`` is one chunk of it
            (sums over chunks then add up to the whole batch's loss); default: this batch's
        :return: the loss and detached statistics for the logger
        """
        policy = self.policy
        n_real = batch.mask.sum() if n_real is None else n_real
        t = batch.rewards.shape[1]
        mask = batch.mask  # [B, T]
        no_action = th.full_like(batch.actions[:, :1], -1)
        prev_actions = th.cat([no_action, batch.actions], dim=1)  # [B, T+1, N]
        q_all, _ = policy.agent(batch.obs, prev_actions)  # [B, T+1, N, A]
        q = q_all[:, :t].gather(-1, batch.actions.unsqueeze(-1)).squeeze(-1)  # [B, T, N]
        q_tot = policy.mixer(q, batch.state[:, :t]).squeeze(0)  # [B, T]
        with th.no_grad():
            target_q_all, _ = policy.agent_target(batch.obs, prev_actions)  # [B, T+1, N, A]
            # Double Q: the online agent picks the next action among the available ones.
            next_action_mask = batch.action_mask[:, 1:]
            a_next = q_all[:, 1:].detach().masked_fill(~next_action_mask, -th.inf).argmax(-1, keepdim=True)
            q_next = target_q_all[:, 1:].gather(-1, a_next).squeeze(-1)  # [B, T, N]
            # Maxmin: the smallest of the m target mixers (the m latest mixer snapshots).
            q_tot_next = policy.mixer_targets(q_next, batch.state[:, 1:]).min(0).values  # [B, T]
            # Only a true terminal stops bootstrapping; a time limit (truncation) bootstraps.
            target = batch.rewards + self.gamma * (1.0 - batch.terminated) * q_tot_next  # [B, T]

        stats: dict[str, th.Tensor] = {}
        if policy.use_surprise:
            with th.no_grad():
                # Algorithm 1: only theta is updated; E is a stop-gradient term of the target, and
                # the surprise mixer, never trained, is its own target.
                energy, term = self._surprise_term(batch, q, q_next)  # [B, T]
            target = target + term
            stats.update(
                energy_ratio=(energy * mask).sum() / n_real,
                surprise_abs=(term.abs() * mask).sum() / n_real,
                reward_abs=(batch.rewards.abs() * mask).sum() / n_real,
            )

        td = (q_tot - target) * mask
        loss = (td**2).sum() / n_real
        stats.update(
            loss=loss.detach(),
            td_error_abs=td.detach().abs().sum() / n_real,
            q_taken_mean=(q_tot.detach() * mask).sum() / n_real,
            target_mean=(target * mask).sum() / n_real,
        )
        return loss, stats

    def _surprise_term(self, batch: EpisodeBatch, q: th.Tensor, q_next: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """
        The energy E = lse' - lse of the fixed surprise mixer and the term the TD target adds.

        ``frozen``: ``beta * E`` on the raw inputs. ``scaled``: the inputs standardised by running
        statistics and ``beta * rho_r * clip(E / rho_E, -c, c)``; this batch updates the
        statistics first (:class:`~sb3_emix.policies.SurpriseScale`).

        :param batch: sampled episodes
        :param q: [B, T, N] Q-values of the actions taken
        :param q_next: [B, T, N] target Q-values of the next actions
        :return: E and the term, each [B, T]
        """
        policy, t, alive = self.policy, batch.rewards.shape[1], batch.alive
        sigma = batch.obs.std(-1, correction=0)  # [B, T+1, N] within each agent's observation
        state = batch.state
        scale = policy.surprise_scale
        if scale is not None:
            agent_steps = batch.mask.unsqueeze(-1) * alive[:, :t]  # [B, T, N] alive agents of real steps
            scale.reward.update(batch.rewards, batch.mask)
            scale.state.update(state[:, :t], batch.mask)
            scale.q.update(q, agent_steps)
            scale.sigma.update(sigma[:, :t], agent_steps)
            state, sigma = scale.state.standardise(state), scale.sigma.standardise(sigma)
            q, q_next = scale.q.standardise(q), scale.q.standardise(q_next)
        lse, lse_next = policy.surprise_mixer.energy_pair(state, sigma, alive, q, q_next)
        energy = lse_next - lse
        if scale is None:
            return energy, self.beta * energy
        scale.energy.update(energy, batch.mask)
        return energy, scale.term(energy, self.beta)

    def train(self, gradient_steps: int, batch_size: int = 32) -> None:
        """
        Take ``gradient_steps`` gradient steps on batches of ``batch_size`` episodes.

        :param gradient_steps: number of gradient steps
        :param batch_size: episodes per batch
        """
        self._finish_learning(take_optimizer=True)
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        batches = (self.replay_buffer.sample(batch_size) for _ in range(gradient_steps))
        self._record_train_logs(self._gradient_steps(batches))

    def _train_in_background(self, gradient_steps: int, batch_size: int) -> None:
        """
        :meth:`train` in the learner process (``overlap_learning``): the batches are drawn now,
        in order, and the acting copy of the agent takes the weights as they are now, so the run
        does not depend on how the processes are scheduled.

        :param gradient_steps: number of gradient steps
        :param batch_size: episodes per batch
        """
        self._finish_learning()
        if self._learner is not None and not self._learner.alive:
            # Died between rounds: only an error if it held the newest optimizer state.
            error, lost = self._learner.died(), self._optimizer_in_learner
            self._learner, self._optimizer_in_learner = None, False
            if lost:
                raise error
        self._update_learning_rate(self.policy.optimizer)
        batches = [self.replay_buffer.sample(batch_size) for _ in range(gradient_steps)]
        self._acting_agent().load_state_dict(self.policy.agent.state_dict())
        if self._learner is None:
            self._learner = LearnerProcess(self)
        # The optimizer's state lives in one place at a time: handed over here, taken back by
        # _finish_learning(take_optimizer=True) before the main process reads or changes it.
        state = None if self._optimizer_in_learner else self.policy.optimizer.state_dict()
        self._learner.start(self, batches, state)
        self._optimizer_in_learner = True

    def _finish_learning(self, take_optimizer: bool = False) -> None:
        """
        Wait for the gradient steps running in the learner process, if any, and log them.

        :param take_optimizer: also bring the optimizer's state back from the learner process
            (for saving, loading or training here)
        """
        learner = self._learner
        if learner is None:
            return
        try:
            logs, n_done, error = learner.join()
            take = take_optimizer and self._optimizer_in_learner and error is None
            state = learner.optimizer_state() if take else None
        except LearnerError:
            # It died: its optimizer state went with it, and the next round starts a new one.
            self._learner, self._optimizer_in_learner = None, False
            raise
        self._n_updates += n_done
        if error is not None:
            raise error
        self._record_train_logs(logs)
        if state is not None:
            self.policy.optimizer.load_state_dict(state)
            self._optimizer_in_learner = False

    def _acting_agent(self) -> RNNAgent:
        """The agent that acts in ``learn()``: the policy's, or its copy under ``overlap_learning``."""
        if not self.overlap_learning:
            return self.policy.agent
        if self._actor is None:
            self._actor = copy.deepcopy(self.policy.agent).requires_grad_(False).eval()
        return self._actor

    def _gradient_steps(self, batches: Iterable[EpisodeBatch]) -> list[dict[str, float]]:
        """
        One gradient step per batch.

        :param batches: sampled episodes
        :return: each step's statistics
        """
        logs: list[dict[str, float]] = []
        for batch in batches:
            self.policy.optimizer.zero_grad(set_to_none=True)
            n_real = batch.mask.sum()
            totals: dict[str, th.Tensor] = {}
            # Long episodes (RWARE: 500 steps) go through in chunks of whole episodes, each loss
            # divided by the whole batch's n_real: the gradients add up to the whole batch's, and
            # activation memory stays bounded.
            for chunk in batch.chunks(MAX_ROWS_PER_CHUNK):
                loss, stats = self._loss(chunk, n_real)
                loss.backward()
                for key, value in stats.items():
                    totals[key] = totals.get(key, 0.0) + value
            values = batch_statistics(totals)
            grad_norm = th.nn.utils.clip_grad_norm_(self.policy.online_parameters, self.max_grad_norm)
            raise_if_non_finite(values, grad_norm, self._n_updates)
            # The step and its counter change together or not at all, even on Ctrl-C.
            with deferred_interrupt():
                self.policy.optimizer.step()
                self._n_updates += 1
            logs.append({**values, "grad_norm": float(grad_norm)})
        return logs

    def _record_train_logs(self, logs: list[dict[str, float]]) -> None:
        """
        Record the mean of each statistic over the steps (SB3's ``train/`` keys).

        :param logs: each step's statistics
        """
        if not logs:
            return
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        for key in logs[0]:
            finite = [log[key] for log in logs if not math.isnan(log[key])]
            if finite:  # surprise_to_reward is undefined on batches without reward
                self.logger.record(f"train/{key}", float(np.mean(finite)))

    def _setup_learn(
        self,
        total_timesteps: int,
        callback: MaybeCallback = None,
        reset_num_timesteps: bool = True,
        tb_log_name: str = "run",
        progress_bar: bool = False,
    ) -> tuple[int, BaseCallback]:
        if self._rollout is None:
            # No record of the episodes in progress: have SB3 reset the env so they start afresh.
            self._last_obs = None
        resets = reset_num_timesteps or self._last_obs is None  # SB3 resets the env in these cases
        total_timesteps, callback = super()._setup_learn(
            total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar
        )
        if resets:
            n_envs = self.env.num_envs
            hidden, prev = self.policy.initial_state(n_envs)
            self._rollout = RolloutState(
                EpisodeAccumulator(n_envs, self.observation_space, self.policy.n_actions), hidden, prev
            )
        return total_timesteps, callback

    def _obs_tensors(self, obs: dict[str, np.ndarray]) -> tuple[th.Tensor, th.Tensor]:
        device = self.device
        return th.as_tensor(obs["obs"], device=device), th.as_tensor(obs["action_mask"], device=device).bool()

    def collect_rollouts(
        self,
        env: VecEnv,
        callback: BaseCallback,
        train_freq: TrainFreq,
        replay_buffer: ReplayBuffer,
        action_noise: None = None,
        learning_starts: int = 0,
        log_interval: int | None = None,
    ) -> RolloutReturn:
        """
        Step the team VecEnv with per-agent epsilon-greedy actions; store finished episodes.

        :param env: the team VecEnv
        :param callback: called after every joint step (a falsy ``on_step()`` stops training)
        :param train_freq: how much to collect
        :param replay_buffer: where finished episodes go
        :param action_noise: unused (discrete actions)
        :param learning_starts: unused (see ``EMIX.learning_starts``)
        :param log_interval: dump logs every this many episodes
        :return: steps and episodes collected, and whether to go on
        """
        self.policy.set_training_mode(False)
        try:
            return self._collect(env, callback, train_freq, replay_buffer, log_interval)
        except BaseException:
            # The env's episodes in progress are unknown now (it raised or was interrupted
            # mid-step): the next learn() resets it and drops the half episodes, which never
            # reached the replay buffer (_collect has taken their steps off num_timesteps).
            self._last_obs = None
            self._rollout = None
            raise

    def _collect(
        self,
        env: VecEnv,
        callback: BaseCallback,
        train_freq: TrainFreq,
        replay_buffer: EpisodeReplayBuffer,
        log_interval: int | None,
    ) -> RolloutReturn:
        accumulator, hidden, prev = self._rollout
        agent = self._acting_agent()
        n_steps = n_episodes = 0
        # Steps counted in num_timesteps but not yet recorded in the accumulator (this step's,
        # between the count and the record).
        pending = 0
        try:
            callback.on_rollout_start()
            while should_collect_more_steps(train_freq, n_steps, n_episodes):
                obs, action_mask = self._obs_tensors(self._last_obs)
                actions_th, hidden = self.policy.act(obs, action_mask, hidden, prev, self.exploration_rate, agent)
                actions = actions_th.cpu().numpy()
                new_obs, rewards, dones, infos = env.step(actions)
                self.num_timesteps += env.num_envs
                pending = env.num_envs
                n_steps += 1

                callback.update_locals(locals())
                # Any falsy return stops (np.bool_(False) included), but only after this step is
                # stored, so a stopped run resumes exactly where it left off.
                keep_going = bool(callback.on_step())
                self._update_info_buffer(infos, dones)
                with deferred_interrupt():
                    for episode in accumulator.add(self._last_obs, actions, rewards, dones, infos):
                        replay_buffer.add_episode(episode)
                    pending = 0
                    prev = actions_th
                    if dones.any():
                        # A new episode starts with a zero hidden state and no previous action.
                        done_rows = th.as_tensor(dones, device=self.device)
                        hidden = hidden.masked_fill(done_rows[:, None, None], 0.0)
                        prev = prev.masked_fill(done_rows[:, None], -1)
                    self._last_obs = new_obs
                    self._last_episode_starts = dones
                    self._rollout = RolloutState(accumulator, hidden, prev)
                    self._update_current_progress_remaining(self.num_timesteps, self._total_timesteps)
                    self._on_step()
                    for _ in range(int(dones.sum())):
                        n_episodes += 1
                        self._episode_num += 1
                        self._on_episode_end()
                if dones.any() and log_interval is not None and self._episode_num % log_interval < dones.sum():
                    self.dump_logs()
                if not keep_going:
                    return RolloutReturn(n_steps * env.num_envs, n_episodes, continue_training=False)
            callback.on_rollout_end()
        except BaseException:
            # The episodes in progress are dropped (collect_rollouts): so are their steps, so that
            # num_timesteps counts only steps of episodes that reached the buffer or go on.
            self.num_timesteps -= int(accumulator.t.sum()) + pending
            raise
        return RolloutReturn(n_steps * env.num_envs, n_episodes, continue_training=True)

    def predict(
        self,
        observation: dict[str, np.ndarray],
        state: tuple[np.ndarray, np.ndarray] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray]]:
        """
        Joint actions for a team observation; the GRU state travels through ``state``.

        :param observation: team observation dict (``[n_envs, ...]`` per key, or one env's)
        :param state: ``(hidden [n_envs, N, H], previous actions [n_envs, N])`` returned by the
            last call, or ``None`` at the start
        :param episode_start: [n_envs] bool, where a new episode starts (state is reset there)
        :param deterministic: greedy actions; otherwise epsilon-greedy at the current rate
        :return: actions ([n_envs, N], or [N] for one env's observation) and the next state
        """
        check_team_observation(observation)
        self._finish_learning()  # act with whole gradient steps only
        vectorized = np.asarray(observation["obs"]).ndim == 3
        if not vectorized:
            observation = {k: np.asarray(v)[None] for k, v in observation.items()}
        obs, action_mask = self._obs_tensors(observation)
        n = obs.shape[0]
        if state is None:
            hidden, prev = self.policy.initial_state(n)
        else:
            hidden = th.as_tensor(np.asarray(state[0]), device=self.device, dtype=th.float32)
            prev = th.as_tensor(np.asarray(state[1]), device=self.device, dtype=th.long)
        if episode_start is not None:
            starts = th.as_tensor(np.asarray(episode_start, dtype=bool).reshape(n), device=self.device)
            hidden = hidden.masked_fill(starts[:, None, None], 0.0)
            prev = prev.masked_fill(starts[:, None], -1)
        epsilon = 0.0 if deterministic else self.exploration_rate
        actions_th, hidden = self.policy.act(obs.float(), action_mask, hidden, prev, epsilon)
        actions = actions_th.cpu().numpy()
        next_state = (hidden.cpu().numpy(), actions)
        return (actions if vectorized else actions[0]), next_state

    def learn(
        self: SelfEMIX,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = DEFAULT_LOG_INTERVAL,
        tb_log_name: str = "EMIX",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfEMIX:
        """
        Train for ``total_timesteps`` joint env steps (each step of ``n_envs`` copies counts ``n_envs``).

        :param total_timesteps: joint env steps to train for
        :param callback: SB3 callback(s)
        :param log_interval: dump logs every this many episodes (default 250: 16 tables in 100k
            steps of 25-step episodes)
        :param tb_log_name: tensorboard run name
        :param reset_num_timesteps: start counting from 0 (``False`` to continue a run)
        :param progress_bar: show a progress bar (needs ``tqdm`` and ``rich``)
        :return: this model
        """
        if self.overlap_learning and self.device.type != "cpu":
            raise ValueError(
                f"overlap_learning=True runs the gradient steps in a second process that shares the weights "
                f"in CPU memory, so it needs device='cpu' (this model is on {self.device}). Set "
                "model.overlap_learning = False to train on this device."
            )
        total_timesteps, callback = self._setup_learn(
            total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar
        )
        warned = self._warn_if_budget_cannot_train(total_timesteps - self.num_timesteps)
        updates_before = self._n_updates
        # SB3's OffPolicyAlgorithm.learn, except: the buffer fills with whole episodes, so training
        # waits for max(batch_size, learning_starts) *episodes*, and with train_freq in episodes a
        # rollout that ends several copies' episodes at once gets a gradient step for each.
        callback.on_training_start(locals(), globals())
        if self.overlap_learning:
            # Acting starts from the weights as they are (set_parameters, load, an earlier learn).
            self._acting_agent().load_state_dict(self.policy.agent.state_dict())
        train = self._train_in_background if self.overlap_learning else self.train
        try:
            while self.num_timesteps < total_timesteps:
                rollout = self.collect_rollouts(
                    self.env, callback, self.train_freq, self.replay_buffer, log_interval=log_interval
                )
                if not rollout.continue_training:
                    break
                if self.replay_buffer.size() >= max(self.batch_size, self.learning_starts):
                    if self.train_freq.unit == TrainFrequencyUnit.EPISODE:
                        steps = round(self.gradient_steps * rollout.n_episodes / self.train_freq.frequency)
                    else:
                        steps = self.gradient_steps
                    if steps > 0:
                        train(steps, self.batch_size)
        finally:
            # learn() returns (or raises) with every gradient step it started finished.
            self._finish_learning(take_optimizer=True)
        callback.on_training_end()
        if not warned and self._n_updates == updates_before and self.num_timesteps >= total_timesteps:
            first = max(self.batch_size, self.learning_starts)
            if self.gradient_steps > 0 and self.replay_buffer.size() < first:
                warnings.warn(
                    f"learn() took no gradient step: the replay buffer holds {self.replay_buffer.size()} of the "
                    f"{first} episodes the first one needs (max(batch_size={self.batch_size}, learning_starts="
                    f"{self.learning_starts})). They count episodes, not steps (unlike DQN): train for longer or "
                    "lower them.",
                    stacklevel=2,
                )
        return self

    def _episode_length(self) -> float | None:
        """Joint steps per episode: the mean of the episodes seen, else the env's declared time limit."""
        if self.ep_info_buffer:
            return float(np.mean([info["l"] for info in self.ep_info_buffer]))
        return getattr(self.env, "max_episode_steps", None)

    def _warn_if_budget_cannot_train(self, budget: int) -> bool:
        """
        Warn when ``budget`` joint steps cannot fill the replay buffer up to the first gradient step.

        ``learning_starts`` and ``batch_size`` count episodes, unlike DQN's steps: a DQN user's
        ``learning_starts=1000`` waits 25k steps on 25-step episodes (issue 10).

        :param budget: joint steps this ``learn`` call will collect
        :return: whether it warned
        """
        first = max(self.batch_size, self.learning_starts)
        missing = first - self.replay_buffer.size()
        if missing <= 0 or self.gradient_steps == 0:
            return False
        length = self._episode_length()
        # Every episode takes at least one step of one copy, so without a length budget >= missing may do.
        estimate = budget if length is None else int(budget // length)
        if estimate >= missing:
            return False
        if length is None:
            made, advice, certainty = f"at most {estimate} episodes", "", "will"
        else:
            made = f"about {estimate} episodes of {length:g} steps"
            advice = f" Raise total_timesteps to at least {math.ceil(missing * length)}, or lower them."
            certainty = "will likely"
        warnings.warn(
            f"learn({budget}) {certainty} take no gradient step: the first needs {first} episodes in the replay "
            f"buffer (max(batch_size={self.batch_size}, learning_starts={self.learning_starts}); it holds "
            f"{self.replay_buffer.size()}), and {budget} joint steps make {made}. learning_starts and batch_size "
            f"count episodes, not steps (unlike DQN).{advice}",
            stacklevel=3,
        )
        return True

    def _excluded_save_params(self) -> list[str]:
        # The rollout state belongs to the env's current episodes, which a load does not restore;
        # the learner process and the acting copy of the agent belong to this instance (save()
        # takes the optimizer's state back from the learner first).
        return [
            *super()._excluded_save_params(),
            "_rollout",
            "_last_obs",
            "_last_episode_starts",
            "_last_original_obs",
            "_learner",
            "_actor",
            "_optimizer_in_learner",
        ]

    def get_parameters(self) -> dict[str, dict]:
        """
        The policy's and optimizer's state dicts (SB3's), after any gradient steps in progress.

        :return: a dict of state dicts, by object name
        """
        self._finish_learning(take_optimizer=True)
        return super().get_parameters()

    def set_parameters(
        self,
        load_path_or_dict: str | pathlib.Path | io.BufferedIOBase | dict[str, dict],
        exact_match: bool = True,
        device: th.device | str = "auto",
    ) -> None:
        """
        Load parameters (SB3's), after any gradient steps in progress have finished.

        :param load_path_or_dict: a saved model's path, or the dict of :meth:`get_parameters`
        :param exact_match: every parameter must be given
        :param device: where to put them
        """
        self._finish_learning(take_optimizer=True)
        if isinstance(load_path_or_dict, dict):
            policy_state = load_path_or_dict.get("policy", {})
            retired = [key for key in policy_state if key.startswith("surprise_mixer_target.")]
            if retired:
                # A checkpoint of the retired `detached` reading, loaded as `frozen` (EMIX.load says
                # how): its target surprise mixer goes, and so does its optimizer state, whose
                # parameter groups held the surprise mixer too.
                load_path_or_dict = {"policy": {k: v for k, v in policy_state.items() if k not in retired}}
                exact_match = False
        super().set_parameters(load_path_or_dict, exact_match, device)

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "policy.optimizer"], []

    def save(
        self,
        path: str | pathlib.Path | io.BufferedIOBase,
        exclude: Iterable[str] | None = None,
        include: Iterable[str] | None = None,
    ) -> None:
        """
        Save the model as a zip file, atomically: it is written beside ``path`` and renamed over
        it when complete, so an interrupted save never destroys the previous file.

        :param path: file path (``.zip`` is appended when it has no suffix) or a file object
        :param exclude: attributes not to save, in addition to the defaults
        :param include: attributes to save even if excluded by default
        """
        self._finish_learning(take_optimizer=True)
        if isinstance(path, io.BufferedIOBase):
            super().save(path, exclude, include)
        else:
            atomic_save(path, lambda file: super(EMIX, self).save(file, exclude, include), "zip")

    def save_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase) -> None:
        """
        Save the replay buffer as a pickle file, atomically (see :meth:`save`).

        :param path: file path (``.pkl`` is appended when it has no suffix) or a file object
        """
        if isinstance(path, io.BufferedIOBase):
            super().save_replay_buffer(path)
        else:
            atomic_save(path, lambda file: super(EMIX, self).save_replay_buffer(file), "pkl")

    @classmethod
    def load(
        cls: type[SelfEMIX],
        path: str | pathlib.Path | io.BufferedIOBase,
        env: ParallelEnv | VecEnv | Any | None = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        **kwargs: Any,
    ) -> SelfEMIX:
        """
        Load a model saved with :meth:`save`; the env may be a ParallelEnv, which is wrapped with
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
        :param kwargs: attributes to set on the loaded model
        :return: the model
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
        saved_reading = (data.get("policy_kwargs") or {}).get("surprise_update")
        if saved_reading in REMOVED_SURPRISE_UPDATES:
            load_as = LOADABLE_AS.get(saved_reading)
            if load_as is None or kwargs.get("surprise_update") != load_as:
                message = removed_reading_message(saved_reading, loading=True)
                raise ValueError(f"{path}: {message} The file was not changed.")
            # Built as the reading it is loaded as; set_parameters drops the retired reading's extra state.
            kwargs.pop("surprise_update")
            custom_objects = {
                **(custom_objects or {}),
                "policy_kwargs": {**data["policy_kwargs"], "surprise_update": load_as},
            }
        check_structure_unchanged(data, kwargs, path)
        # Env settings, not the model's: they shape the team env only.
        team = {**legacy_team_settings(data), **data.get("_team_env_settings", {})}
        team.update({k: kwargs.pop(k) for k in ("black_death", "reward_aggregation") if k in kwargs})
        n_envs, num_cpus = kwargs.pop("n_envs", data.get("n_envs", 1)), kwargs.pop("num_cpus", 0)
        if env is not None and not isinstance(env, VecEnv):
            env = make_team_vec_env(env, n_envs, num_cpus, **team)
        if isinstance(path, io.BufferedIOBase):
            path.seek(0)
        try:
            return super().load(path, env, device, custom_objects, print_system_info, force_reset, **kwargs)
        except ValueError as error:
            if "spaces do not match" not in str(error):
                raise
            saved = data["observation_space"]
            raise ValueError(
                f"The checkpoint {path} was trained on a different env than the one given. Saved: "
                f"{describe_team_space(saved, data['action_space'])}; given: "
                f"{describe_team_space(env.observation_space, env.action_space)}. Load it with the env it "
                "was trained on (same agents, observation and action sizes), or without an env to predict."
            ) from error


def batch_statistics(totals: dict[str, th.Tensor]) -> dict[str, float]:
    """
    The logged statistics of one gradient step, from the sums over its chunks.

    :param totals: each statistic of :meth:`EMIX._loss`, summed over the batch's chunks
    :return: floats, with ``surprise_to_reward`` (``mean|beta * E| / mean|r|``, NaN without
        reward) in place of ``reward_abs``
    """
    values = dict(zip(totals, th.stack(list(totals.values())).tolist()))
    if "reward_abs" in values:
        reward_abs = values.pop("reward_abs")
        values["surprise_to_reward"] = values["surprise_abs"] / reward_abs if reward_abs > 0 else math.nan
    return values


def raise_if_non_finite(values: dict[str, float], grad_norm: th.Tensor, n_updates: int) -> None:
    """
    Refuse a gradient step whose loss or gradient norm is not finite, naming the term (before the
    optimizer step, so the model is left unchanged).

    :param values: the step's statistics (:func:`batch_statistics`)
    :param grad_norm: the global gradient norm before clipping
    :param n_updates: gradient steps taken so far, for the message
    """
    if not math.isfinite(values["loss"]):
        td_broken = not math.isfinite(values["q_taken_mean"])
        term = "energy" if not td_broken and not math.isfinite(values.get("energy_ratio", 0.0)) else "TD"
        raise FloatingPointError(
            f"EMIX's loss became non-finite at update {n_updates} (the {term} term). The model was not changed "
            "by this step. Lower the learning rate, scale the rewards, or lower beta."
        )
    if not th.isfinite(grad_norm):
        raise FloatingPointError(
            f"EMIX's gradient became non-finite at update {n_updates} although the loss is finite. The model "
            "was not changed by this step. Lower the learning rate or beta."
        )


def legacy_team_settings(data: dict[str, Any]) -> dict[str, Any]:
    """
    Team settings of a checkpoint saved before the team env owned them (sb3_emix 0.1 kept
    ``black_death`` and ``reward_aggregation`` as model attributes).

    :param data: the checkpoint's saved attributes
    :return: the keyword arguments of :func:`make_team_vec_env` it records
    """
    return {k: data[k] for k in ("black_death", "reward_aggregation") if k in data}


def check_structure_unchanged(data: dict[str, Any], kwargs: dict[str, Any], path: Any) -> None:
    """
    Refuse ``load`` keyword arguments that would change the saved networks' structure.

    :param data: the checkpoint's saved attributes
    :param kwargs: the keyword arguments given to ``load``
    :param path: the checkpoint, for the message
    """
    saved = data.get("policy_kwargs") or {}
    for key in ("n_target_mixers", "mixer", "surprise_update"):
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
