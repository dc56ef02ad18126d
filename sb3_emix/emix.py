"""EMIX: Energy-based MIXer (Suri et al., 2020, https://arxiv.org/abs/2009.09842)."""

from __future__ import annotations

import functools
import io
import pathlib
from collections.abc import Callable, Iterable
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from pettingzoo.utils.env import ParallelEnv
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import MaybeCallback, RolloutReturn, TrainFreq, TrainFrequencyUnit
from stable_baselines3.common.utils import should_collect_more_steps
from stable_baselines3.common.vec_env import VecEnv

from sb3_emix.agents import RNNAgent
from sb3_emix.arguments import (
    check_buffer_arguments,
    check_exploration_arguments,
    check_update_arguments,
    policy_class,
    warn_if_budget_cannot_train,
    warn_if_no_gradient_step,
)
from sb3_emix.buffers import EpisodeBatch, EpisodeReplayBuffer
from sb3_emix.learner import OverlapLearning, check_device
from sb3_emix.loss import LossSettings, emix_loss, gradient_step, mean_statistics
from sb3_emix.policies import EMIXPolicy
from sb3_emix.safe_load import plain_record
from sb3_emix.save_util import CheckpointMixin
from sb3_emix.utils import atomic_save, deferred_interrupt, derived_seed, reuse_freed_memory
from sb3_emix.vec_env import as_team_vec_env, check_team_observation, team_env_settings

SelfEMIX = TypeVar("SelfEMIX", bound="EMIX")
Method = TypeVar("Method", bound=Callable[..., Any])


# Team episodes between log dumps: a short try prints a table (SB3's DQN uses 4; too many here).
DEFAULT_LOG_INTERVAL = 50


def _learner_synced(take_optimizer: bool = False) -> Callable[[Method], Method]:
    """
    The rule of ``overlap_learning``, declared on every :class:`EMIX` method that reads or changes
    the policy's weights: first wait for the learner process's round of gradient steps in progress
    (:meth:`EMIX._finish_gradient_steps`). Outside ``learn()`` none is; inside it, the target updates,
    the next round and callbacks (``EvalCallback``'s predict, ``CheckpointCallback``'s save) would
    otherwise meet the weights mid-step. ``learn()`` also ends with every round it started finished.

    :param take_optimizer: the method also uses the optimizer's state: bring it back from the learner
    :return: the decorator
    """

    def decorator(method: Method) -> Method:
        @functools.wraps(method)
        def synced(self: EMIX, *args: Any, **kwargs: Any) -> Any:
            self._finish_gradient_steps(take_optimizer)
            return method(self, *args, **kwargs)

        return synced  # type: ignore[return-value]

    return decorator


class EMIX(CheckpointMixin, OffPolicyAlgorithm):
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
        (Algorithm 1), E comes from the target agent's Q-values and the term is off at true
        terminals: ``"scaled"`` (the default, ours: standardised inputs and ``beta * rho_r *
        clip((E - mu_E) / sigma_E, -3, 3)``, so that beta is the term's size relative to a typical
        per-step reward) or ``"frozen"`` (the paper's term, literally: ``beta * E``, tiny with a
        random surprise mixer on raw inputs)
    :param n_target_mixers: number m of target mixers; the TD target takes their minimum
    :param mixer: ``"qmix"`` (monotonic hypernetwork mixer) or ``"vdn"`` (sum)
    :param target_update_interval: gradient steps between target updates (the paper's 200
        episodes at PyMARL's one gradient step per episode); the same at any cadence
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
        surprise_update: str = "scaled",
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
        policy = policy_class(policy, self.policy_aliases)
        check_buffer_arguments(buffer_size, learning_starts, batch_size)
        check_update_arguments(learning_rate, gamma, beta, max_grad_norm, gradient_steps, target_update_interval)
        check_exploration_arguments(exploration_initial_eps, exploration_final_eps, exploration_steps)
        env = None if env is None else as_team_vec_env(env, n_envs, num_cpus, black_death, reward_aggregation)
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
        self.exploration_initial_eps, self.exploration_final_eps = exploration_initial_eps, exploration_final_eps
        self.exploration_steps = exploration_steps
        self.max_grad_norm, self.overlap_learning = max_grad_norm, overlap_learning
        self.exploration_rate = exploration_initial_eps
        # Real (unpadded) transitions in the batches drawn for gradient steps: the replay ratio's numerator.
        self._n_sampled_transitions = 0
        # Its own generator (saved): methods given one seed explore alike until their policies differ.
        self._exploration_rng = np.random.default_rng(derived_seed(seed, "exploration"))
        # What load() needs to rebuild the team env around a ParallelEnv, read from the env (its owner).
        self._team_env_settings = team_env_settings(self.env) if self.env is not None else {}
        # The policy owns its structure (as QRDQN's policy owns n_quantiles); read it back from there.
        self.policy_kwargs.update(
            mixer=mixer, n_target_mixers=n_target_mixers, use_surprise=beta > 0, surprise_update=surprise_update
        )
        if _init_setup_model:
            self._setup_model()

    def _setup_model(self) -> None:
        super()._setup_model()
        self.replay_buffer.seed(derived_seed(self.seed, "replay"))
        # The GRU state and previous actions of every env copy's episode in progress, beside
        # _last_obs (as RecurrentPPO keeps _last_lstm_states); None: the env must be reset.
        self._last_rnn_states: tuple[th.Tensor, th.Tensor] | None = None
        # The learner process and the acting copy of the agent, once learn() ran with overlap_learning.
        self._overlap: OverlapLearning | None = None
        self._pending_steps = 0

    @property
    def n_updates(self) -> int:
        """Gradient steps taken so far (SB3's ``_n_updates``, logged as ``train/n_updates``)."""
        return self._n_updates

    @property
    def n_episodes(self) -> int:
        """Team episodes finished so far in training (SB3's ``_episode_num``)."""
        return self._episode_num

    @property
    def team_settings(self) -> dict[str, Any]:
        """The team env's settings the model trains with (``black_death``, ``reward_aggregation``), saved with it."""
        return dict(self._team_env_settings)

    @property
    def n_target_mixers(self) -> int:
        """Number m of target mixers (owned by the policy)."""
        return self.policy.n_target_mixers

    @property
    def mixer(self) -> str:
        """The mixer's kind, the ``mixer`` argument (owned by the policy, whose ``mixer`` is the network)."""
        return self.policy.mixer_kind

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
        # A team VecEnv brings its own settings; a ParallelEnv gets the current ones.
        env = as_team_vec_env(env, **({} if isinstance(env, VecEnv) else self._team_env_settings))
        super().set_env(env, force_reset)
        self._team_env_settings = team_env_settings(env)

    def _on_step(self) -> None:
        """Anneal epsilon linearly over ``exploration_steps`` joint steps; called after every step."""
        progress = min(1.0, self.num_timesteps / max(1, self.exploration_steps))
        start, end = self.exploration_initial_eps, self.exploration_final_eps
        self.exploration_rate = start + (end - start) * progress
        self.logger.record("rollout/exploration_rate", self.exploration_rate)

    def _loss_settings(self) -> LossSettings:
        """The settings a gradient step reads, as they are now."""
        return LossSettings(self.gamma, self.beta, self.max_grad_norm, self.target_update_interval)

    def loss(self, batch: EpisodeBatch, n_real: th.Tensor | None = None) -> tuple[th.Tensor, dict[str, th.Tensor]]:
        """
        The EMIX loss of ``docs/algorithm.md`` (:func:`~sb3_emix.loss.emix_loss`) with this model's
        settings: what a gradient step of :meth:`train` minimises, for tests and benchmarks (it
        updates the ``scaled`` reading's statistics, as a gradient step does).

        :param batch: sampled episodes
        :param n_real: real transitions of the whole batch when ``batch`` is one chunk of it
        :return: the loss and detached statistics for the logger
        """
        return emix_loss(self.policy, batch, self._loss_settings(), n_real)

    @_learner_synced()
    def train(self, gradient_steps: int, batch_size: int = 32) -> None:
        """
        Take ``gradient_steps`` gradient steps on batches of ``batch_size`` episodes (with
        ``overlap_learning``, as a round in the learner process while the next episodes are collected).

        :param gradient_steps: number of gradient steps
        :param batch_size: episodes per batch
        """
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        settings = self._loss_settings()
        # Drawn lazily: start_round checks for a dead learner process first.
        batches = (self._sample(batch_size) for _ in range(gradient_steps))
        if self.overlap_learning:
            self._overlap_learning().start_round(batches, settings, self._n_updates)
            return
        logs = [gradient_step(self.policy, batch, settings, self._n_updates, self._count_update) for batch in batches]
        self._record_train_logs(mean_statistics(logs))

    def _sample(self, batch_size: int) -> EpisodeBatch:
        """One batch for a gradient step, its real transitions counted in :attr:`replay_ratio`."""
        batch = self.replay_buffer.sample(batch_size)
        self._n_sampled_transitions += int(batch.mask.sum())
        return batch

    @property
    def replay_ratio(self) -> float:
        """Real transitions sampled for gradient steps per joint env step collected (0 before any step)."""
        return self._n_sampled_transitions / max(1, self.num_timesteps)

    def _finish_gradient_steps(self, take_optimizer: bool = False) -> None:
        """
        The guard of ``overlap_learning`` (declared with :func:`_learner_synced`): wait for the
        learner process's round in progress, if any, then count and record its steps as
        :meth:`train` does steps taken here.

        :param take_optimizer: also bring the optimizer's state back from the learner process (it
            comes back anyway with ``overlap_learning`` off: the next steps are taken here)
        """
        if self._overlap is None:
            return
        result = self._overlap.wait(take_optimizer or not self.overlap_learning)
        self._n_updates += result.n_done
        if result.error is not None:
            raise result.error
        self._record_train_logs(result.statistics)

    def _overlap_learning(self) -> OverlapLearning:
        """The learner process and acting copy of ``overlap_learning``, made on first use."""
        if self._overlap is None:
            self._overlap = OverlapLearning(self.policy)
        return self._overlap

    def _acting_agent(self) -> RNNAgent:
        """The agent that acts in ``learn()``: the policy's, or its lagged copy under ``overlap_learning``."""
        return self._overlap_learning().actor if self.overlap_learning else self.policy.agent

    def _count_update(self) -> None:
        """Count one gradient step, as part of its optimizer step."""
        self._n_updates += 1

    def _record_train_logs(self, statistics: dict[str, float]) -> None:
        """Record a round's :func:`~sb3_emix.loss.mean_statistics` (if any) under SB3's ``train/`` keys."""
        if not statistics:
            return
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/replay_ratio", self.replay_ratio)
        for key, value in statistics.items():
            self.logger.record(f"train/{key}", value)

    def _setup_learn(
        self,
        total_timesteps: int,
        callback: MaybeCallback = None,
        reset_num_timesteps: bool = True,
        tb_log_name: str = "run",
        progress_bar: bool = False,
    ) -> tuple[int, BaseCallback]:
        if self._last_rnn_states is None:
            # No record of the episodes in progress: have SB3 reset the env so they start afresh.
            self._last_obs = None
        resets = reset_num_timesteps or self._last_obs is None  # SB3 resets the env in these cases
        total_timesteps, callback = super()._setup_learn(
            total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar
        )
        if self.device.type == "cpu":
            reuse_freed_memory()
        if resets:
            self._last_rnn_states = self.policy.initial_state(self.env.num_envs)
            self.replay_buffer.drop_unfinished()  # num_timesteps restarts or never counted them
        return total_timesteps, callback

    def restart_episodes(self) -> int:
        """
        End the training envs' episodes in progress: they are dropped (their steps stay counted,
        the envs took them) and the next :meth:`learn` starts from envs reset with a seed derived
        from the model's seed and ``num_timesteps``. Called between two ``learn`` calls, it
        leaves nothing that :meth:`save` and ``save_replay_buffer`` do not keep: a model loaded
        from them, given its env, and restarted trains exactly as this one does (the checkpoints of
        ``sb3-emix train`` and of the benchmarks).

        :return: the steps of the dropped episodes, summed over the env copies
        """
        dropped = 0 if self.replay_buffer is None else self.replay_buffer.drop_unfinished()
        self._last_obs, self._last_rnn_states = None, None
        if self.seed is not None and self.env is not None:
            self.env.seed(derived_seed(self.seed, "episodes", self.num_timesteps) % 2**31)
        return dropped

    def _obs_tensors(self, obs: dict[str, np.ndarray]) -> tuple[th.Tensor, th.Tensor]:
        device = self.device
        return th.as_tensor(obs["obs"], device=device), th.as_tensor(obs["action_mask"], device=device).bool()

    def collect_rollouts(
        self,
        env: VecEnv,
        callback: BaseCallback,
        train_freq: TrainFreq,
        replay_buffer: EpisodeReplayBuffer,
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
        hidden, prev = self._last_rnn_states
        # The acting weights do not change within a rollout (training happens between rollouts,
        # or in the learner process on the policy's agent, not on the acting copy).
        agent = self._acting_agent().for_acting(env.num_envs)
        n_steps = n_episodes = 0
        # Steps counted in num_timesteps but not yet in the buffer's episodes in progress (this
        # step's, between the count and the record); an attribute, as save() reads it too.
        self._pending_steps = 0
        try:
            callback.on_rollout_start()
            while should_collect_more_steps(train_freq, n_steps, n_episodes):
                obs, action_mask = self._obs_tensors(self._last_obs)
                actions_th, hidden = self.policy.act(
                    obs, action_mask, hidden, prev, self.exploration_rate, agent, self._exploration_rng
                )
                actions = actions_th.cpu().numpy()
                new_obs, rewards, dones, infos = env.step(actions)
                self.num_timesteps += env.num_envs
                self._pending_steps = env.num_envs
                n_steps += 1

                callback.update_locals(locals())
                # Any falsy return stops (np.bool_(False) included), but only after this step is
                # stored, so a stopped run resumes exactly where it left off.
                keep_going = bool(callback.on_step())
                self._update_info_buffer(infos, dones)
                with deferred_interrupt():
                    replay_buffer.add(self._last_obs, new_obs, actions, rewards, dones, infos)
                    self._pending_steps = 0
                    prev = actions_th
                    if dones.any():
                        hidden, prev = self.policy.reset_states(hidden, prev, dones)
                    self._last_obs = new_obs
                    self._last_episode_starts = dones
                    self._last_rnn_states = (hidden, prev)
                    self._update_current_progress_remaining(self.num_timesteps, self._total_timesteps)
                    self._on_step()
                    n_episodes += int(dones.sum())
                    self._episode_num += int(dones.sum())
                if dones.any() and log_interval is not None and self._episode_num % log_interval < dones.sum():
                    self.dump_logs()
                if not keep_going:
                    return RolloutReturn(n_steps * env.num_envs, n_episodes, continue_training=False)
            callback.on_rollout_end()
        except BaseException:
            # The env's episodes in progress are unknown now (it raised or was interrupted
            # mid-step): the next learn() resets it, and the half episodes, which never reached
            # the samples, are dropped with their steps, so that num_timesteps counts only steps
            # of episodes that reached the buffer or go on.
            self.num_timesteps -= replay_buffer.drop_unfinished() + self._pending_steps
            self._pending_steps = 0
            self._last_obs = None
            self._last_rnn_states = None
            raise
        return RolloutReturn(n_steps * env.num_envs, n_episodes, continue_training=True)

    @_learner_synced()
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
        epsilon = 0.0 if deterministic else self.exploration_rate
        return self.policy.predict(
            observation, state, episode_start, deterministic, epsilon=epsilon, rng=self._exploration_rng
        )

    @_learner_synced()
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
        :param log_interval: dump logs every this many team episodes (default 50: a table every
            1,250 steps of 25-step episodes)
        :param tb_log_name: tensorboard run name
        :param reset_num_timesteps: start counting from 0 (``False`` to continue a run)
        :param progress_bar: show a progress bar (needs ``tqdm`` and ``rich``)
        :return: this model
        """
        if self.overlap_learning:
            check_device(self.device)
        total_timesteps, callback = self._setup_learn(
            total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar
        )
        warned = warn_if_budget_cannot_train(self, total_timesteps - self.num_timesteps, self._episode_length())
        updates_before = self._n_updates
        # SB3's OffPolicyAlgorithm.learn, except: the buffer fills with whole episodes, so training
        # waits for max(batch_size, learning_starts) *episodes*, and with train_freq in episodes a
        # rollout that ends several copies' episodes at once gets a gradient step for each.
        callback.on_training_start(locals(), globals())
        if self.overlap_learning:
            # Acting starts from the weights as they are (set_parameters, load, an earlier learn).
            self._acting_agent().load_state_dict(self.policy.agent.state_dict())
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
                        self.train(steps, self.batch_size)
        finally:
            # learn() returns (or raises) with every gradient step it started finished and counted.
            self._finish_gradient_steps(take_optimizer=True)
        callback.on_training_end()
        if not warned and self._n_updates == updates_before and self.num_timesteps >= total_timesteps:
            warn_if_no_gradient_step(self)
        return self

    def _episode_length(self) -> float | None:
        """Joint steps per episode: the mean of the episodes seen, else the env's declared time limit."""
        if self.ep_info_buffer:
            return float(np.mean([info["l"] for info in self.ep_info_buffer]))
        return getattr(self.env, "max_episode_steps", None)

    def _excluded_save_params(self) -> list[str]:
        # This instance's: the env's episodes in progress (a load does not restore them) and the learner.
        return [
            *super()._excluded_save_params(),
            "_last_rnn_states",
            "_last_obs",
            "_last_episode_starts",
            "_last_original_obs",
            "_overlap",
            "_pending_steps",
        ]

    @_learner_synced(take_optimizer=True)
    def get_parameters(self) -> dict[str, dict]:
        """
        The policy's and optimizer's state dicts (SB3's), after any gradient steps in progress.

        :return: a dict of state dicts, by object name
        """
        return super().get_parameters()

    @_learner_synced(take_optimizer=True)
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
        super().set_parameters(load_path_or_dict, exact_match, device)

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "policy.optimizer"], []

    @_learner_synced(take_optimizer=True)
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
        # What SB3 pickles, also as plain JSON: a safe load rebuilds it from there (sb3_emix.safe_load).
        self._plain_record = plain_record(self)
        # Saved from a callback inside learn(), the model counts steps whose episodes are not in the
        # buffer yet (the step in progress, the episodes in progress), which a load does not restore:
        # the file counts only the steps of stored episodes, as an interrupt leaves the model.
        unstored = self._pending_steps + (0 if self.replay_buffer is None else self.replay_buffer.unfinished_steps())
        self.num_timesteps -= unstored
        try:
            if isinstance(path, io.BufferedIOBase):
                super().save(path, exclude, include)
            else:
                atomic_save(path, lambda file: super(EMIX, self).save(file, exclude, include), "zip")
        finally:
            self.num_timesteps += unstored
