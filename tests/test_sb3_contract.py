"""EMIX keeps the Stable-Baselines3 contract: learn, save/load, callbacks, evaluation, seeding."""

from __future__ import annotations

import csv
import pickle
import warnings

import numpy as np
import pytest
import torch as th
from conftest import params, spread_env, toy_model
from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback, EvalCallback
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.logger import configure
from toy_env import ToyEnv

from sb3_emix import EMIX, EpisodeReplayBuffer, make_team_vec_env
from sb3_emix.arguments import NoGradientStepWarning
from sb3_emix.emix import DEFAULT_LOG_INTERVAL
from sb3_emix.envs import mpe2_module
from sb3_emix.vec_env import RESET_KEY, STEP_KEY, TeamInfoWrapper, TeamResetRecord, TeamStepRecord


def test_learns_on_simple_spread_and_logs_every_key(tmp_path):
    model = EMIX("MlpPolicy", spread_env(), learning_starts=4, batch_size=4, seed=0, device="cpu")
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(400, log_interval=4)
    assert model.num_timesteps == 400 and model._episode_num == 16
    assert model._n_updates == 16 - 3  # one gradient step per episode once 4 are stored
    with open(tmp_path / "progress.csv") as f:
        header = next(csv.reader(f))
    for key in [
        "train/loss",
        "train/td_error_abs",
        "train/q_taken_mean",
        "train/target_mean",
        "train/energy_ratio",
        "train/grad_norm",
        "train/n_updates",
        "rollout/ep_rew_mean",
        "rollout/exploration_rate",
        "time/fps",
    ]:
        assert key in header, key


def test_save_load_round_trip_gives_identical_actions_and_parameters(tmp_path):
    model = toy_model()
    model.learn(120)
    model.save(tmp_path / "m.zip")
    loaded = EMIX.load(tmp_path / "m.zip")  # no env: predict only
    before, after = params(model), params(loaded)
    assert before.keys() == after.keys()
    for key in before:
        np.testing.assert_array_equal(before[key], after[key])
    opt_a, opt_b = model.policy.optimizer.state_dict(), loaded.policy.optimizer.state_dict()
    for k, state in opt_a["state"].items():
        for name, value in state.items():
            th.testing.assert_close(value, opt_b["state"][k][name])
    env = make_team_vec_env(ToyEnv())
    env.seed(3)
    obs = env.reset()
    state_a = state_b = None
    for _ in range(5):
        a, state_a = model.predict(obs, state_a, deterministic=True)
        b, state_b = loaded.predict(obs, state_b, deterministic=True)
        np.testing.assert_array_equal(a, b)
        obs, _, _, _ = env.step(a)
    assert loaded.policy.n_agents == 2 and loaded.policy.obs_dim == 4 and loaded.policy.n_actions == 3
    assert loaded._n_updates == model._n_updates
    assert th.equal(loaded.policy.target_snapshot_steps, model.policy.target_snapshot_steps)


def test_load_with_env_continues_training(tmp_path):
    model = toy_model()
    model.learn(120)
    model.save(tmp_path / "m.zip")
    loaded = EMIX.load(tmp_path / "m.zip", env=ToyEnv(), device="cpu")
    updates = loaded._n_updates
    loaded.learn(60, reset_num_timesteps=False)
    assert loaded.num_timesteps == 180
    # The replay buffer is not in the zip: 4 new episodes are collected before training resumes.
    assert loaded._n_updates == updates + 10 - 3


def test_load_with_a_different_env_says_what_is_wrong(tmp_path):
    model = toy_model()
    model.save(tmp_path / "m.zip")
    with pytest.raises(ValueError, match="different env"):
        EMIX.load(tmp_path / "m.zip", env=ToyEnv(n_agents=3))
    with pytest.raises(ValueError, match="different env"):
        EMIX.load(tmp_path / "m.zip", env=ToyEnv(obs_dim=5))


def test_replay_buffer_save_load_round_trip(tmp_path):
    model = toy_model()
    model.learn(60)
    model.save_replay_buffer(tmp_path / "buffer.pkl")
    other = toy_model()
    other.load_replay_buffer(tmp_path / "buffer.pkl")
    assert isinstance(other.replay_buffer, EpisodeReplayBuffer)
    assert other.replay_buffer.size() == model.replay_buffer.size() == 10
    for name, array in model.replay_buffer.storage.items():
        np.testing.assert_array_equal(array, other.replay_buffer.storage[name])
    np.testing.assert_array_equal(model.replay_buffer.lengths, other.replay_buffer.lengths)


class StopAfter(BaseCallback):
    def __init__(self, n_calls: int, value) -> None:
        super().__init__()
        self.limit, self.value, self.seen = n_calls, value, []

    def _on_step(self):
        self.seen.append({k: self.locals[k] for k in ("dones", "infos", "rewards", "new_obs")})
        return self.value if self.n_calls >= self.limit else True


@pytest.mark.parametrize("stop", [False, np.bool_(False), 0])
def test_a_falsy_callback_return_stops_training(stop):
    model = toy_model()
    callback = StopAfter(7, stop)
    model.learn(1000, callback=callback)
    assert model.num_timesteps == 7
    last = callback.seen[-1]
    assert last["new_obs"]["obs"].shape == (1, 2, 4) and last["rewards"].shape == (1,)
    assert len(last["infos"]) == 1 and last["dones"].shape == (1,)


def test_eval_and_checkpoint_callbacks_count_team_episodes(tmp_path):
    model = toy_model()
    eval_cb = EvalCallback(
        make_team_vec_env(ToyEnv()), n_eval_episodes=3, eval_freq=30, log_path=str(tmp_path), verbose=0
    )
    ckpt = CheckpointCallback(save_freq=60, save_path=str(tmp_path / "ckpt"), save_replay_buffer=True)
    model.learn(120, callback=[eval_cb, ckpt])
    evaluations = np.load(tmp_path / "evaluations.npz")
    assert evaluations["timesteps"].tolist() == [30, 60, 90, 120]
    assert evaluations["results"].shape == (4, 3)
    assert np.all(evaluations["ep_lengths"] == 6)
    saved = sorted(p.name for p in (tmp_path / "ckpt").iterdir())
    assert "rl_model_60_steps.zip" in saved and "rl_model_replay_buffer_120_steps.pkl" in saved
    EMIX.load(tmp_path / "ckpt" / "rl_model_120_steps.zip")


def test_evaluate_policy_returns_team_returns():
    model = toy_model()
    env = make_team_vec_env(ToyEnv(max_steps=6))
    returns, lengths = evaluate_policy(model, env, n_eval_episodes=4, return_episode_rewards=True)
    assert lengths == [6, 6, 6, 6]
    # Team reward sums the agents' rewards; each agent's reward is in [0, 1] per step.
    assert all(0 <= r <= 2 * 6 for r in returns)
    # Recompute one episode's team return by hand.
    env.seed(5)
    obs, state, total, done = env.reset(), None, 0.0, False
    while not done:
        actions, state = model.predict(obs, state, deterministic=True)
        obs, reward, dones, _ = env.step(actions)
        total, done = total + float(reward[0]), bool(dones[0])
    env.seed(5)
    again, _ = evaluate_policy(model, env, n_eval_episodes=1, return_episode_rewards=True)
    assert again[0] == pytest.approx(total)


def test_hidden_state_travels_through_predict_only():
    model = toy_model()
    model.learn(60)
    rollout_hidden = model._last_rnn_states[0].clone()
    env = make_team_vec_env(ToyEnv(), n_envs=2)
    obs = env.reset()
    _, state = model.predict(obs, deterministic=True)
    hidden, prev = state
    assert hidden.shape == (2, 2, 64) and prev.shape == (2, 2)
    assert np.abs(hidden).sum() > 0
    q_first = model.predict(obs, state, deterministic=True)[1][0]
    q_fresh = model.predict(obs, None, deterministic=True)[1][0]
    assert not np.allclose(q_first, q_fresh)  # the state changed the computation
    reset = model.predict(obs, state, episode_start=np.array([True, False]), deterministic=True)[1][0]
    np.testing.assert_allclose(reset[0], q_fresh[0], rtol=1e-6)
    np.testing.assert_allclose(reset[1], q_first[1], rtol=1e-6)
    th.testing.assert_close(model._last_rnn_states[0], rollout_hidden)  # training rollout untouched
    single, _ = model.predict({k: v[0] for k, v in obs.items()}, deterministic=True)
    assert single.shape == (2,)


def test_predict_on_a_raw_pettingzoo_observation_says_what_to_pass():
    model = toy_model()
    raw_obs, _ = ToyEnv().reset(seed=0)  # {"agent_0": array, "agent_1": array}
    with pytest.raises(ValueError, match="team observation.*agent_0.*make_team_vec_env"):
        model.predict(raw_obs)
    with pytest.raises(ValueError, match="team observation"):
        model.predict(raw_obs["agent_0"])


def test_predict_with_the_wrong_shapes_names_the_key_and_both_shapes():
    model = EMIX("MlpPolicy", spread_env(max_cycles=6), seed=0, device="cpu")
    obs = model.get_env().reset()  # obs [1, 3, 18], action_mask [1, 3, 5]
    with pytest.raises(ValueError, match=r"observation\['obs'\] has shape \(1, 3, 7\), expected \(3, 18\)"):
        model.predict({**obs, "obs": obs["obs"][..., :7]})
    two_agents = {k: v[:, :2] for k, v in obs.items()}
    with pytest.raises(ValueError, match=r"observation\['obs'\] has shape \(1, 2, 18\).*3 agents"):
        model.predict(two_agents)
    with pytest.raises(ValueError, match=r"observation\['action_mask'\] has shape \(3, 3\), expected \(3, 5\)"):
        model.predict({k: v[0] for k, v in {**obs, "action_mask": obs["action_mask"][..., :3]}.items()})
    _, state = model.predict(obs)
    two_envs = {k: np.concatenate([v, v]) for k, v in obs.items()}
    with pytest.raises(ValueError, match=r"state has shapes \(\(1, 3, 64\), \(1, 3\)\), expected \(\(2, 3, 64\)"):
        model.predict(two_envs, state)
    with pytest.raises(ValueError, match="episode_start has 3 values, expected one per env \\(2\\)"):
        model.predict(two_envs, episode_start=np.zeros(3, dtype=bool))
    assert model.predict(two_envs, episode_start=np.zeros(2, dtype=bool))[0].shape == (2, 3)


def test_same_seed_gives_identical_parameters():
    # Seeding covers the global RNGs, so each run is built and trained in turn (as in SB3's tests).
    a = toy_model(seed=3)
    a.learn(150)
    b = toy_model(seed=3)
    b.learn(150)
    pa, pb = params(a), params(b)
    for key in pa:
        np.testing.assert_array_equal(pa[key], pb[key])
    c = toy_model(seed=4)
    c.learn(150)
    assert any(not np.array_equal(pa[k], v) for k, v in params(c).items())


def test_subprocess_env_copies_train():
    model = EMIX("MlpPolicy", ToyEnv(), n_envs=2, num_cpus=2, learning_starts=4, batch_size=4, seed=0, device="cpu")
    try:
        model.learn(60)
        assert model.env.num_envs == 2 and model._episode_num == 10
        # Two episodes finish per round; from the round that stores the 4th, one step per episode.
        assert model._n_updates == 8
    finally:
        model.env.close()


def test_the_team_records_carry_their_documented_keys_and_pickle():
    # They cross SuperSuit's worker pipes: plain arrays and values, the keys their TypedDicts name.
    wrapped = TeamInfoWrapper(ToyEnv(max_steps=2))
    first_agent = wrapped.possible_agents[0]
    _, infos = wrapped.reset(seed=0)
    records = [infos[first_agent][RESET_KEY]]
    for _ in range(2):
        *_, infos = wrapped.step({agent: 0 for agent in wrapped.possible_agents})
        records.append(infos[first_agent][STEP_KEY])
    reset_record, step_record, last_record = records
    assert set(reset_record) == TeamResetRecord.__required_keys__ == {"state", "action_mask", "alive"}
    assert set(step_record) == TeamStepRecord.__required_keys__ == set(reset_record) | {"terminated", "n_acting"}
    assert set(last_record) == set(step_record) | TeamStepRecord.__optional_keys__ == set(step_record) | {"obs"}
    for record in records:
        copy = pickle.loads(pickle.dumps(record))
        assert copy.keys() == record.keys()
        assert all(np.array_equal(copy[k], v) for k, v in record.items() if v is not None)


def test_action_masks_are_respected_while_training():
    # ToyEnv raises if an agent takes an action its mask forbids.
    for env in (ToyEnv(masks=True, n_actions=5), ToyEnv(dict_obs=True, n_actions=5)):
        model = toy_model(env)
        model.learn(240)
        assert model._n_updates > 0
        buffer = model.replay_buffer
        taken = np.take_along_axis(
            buffer.storage["action_mask"][:, :-1], buffer.storage["actions"][..., None].astype(int), -1
        )
        valid = np.arange(buffer.max_steps)[None] < buffer.lengths[:, None]
        assert taken[valid].all()


def test_agents_that_leave_need_black_death_and_then_drop_out():
    with pytest.raises(ValueError, match="black_death=True"):
        toy_model(ToyEnv(n_agents=3, leave_at=2)).learn(20)
    model = toy_model(ToyEnv(n_agents=3, leave_at=2, max_steps=5), black_death=True)
    model.learn(60)
    buffer = model.replay_buffer
    alive = buffer.storage["alive"][: buffer.size()]
    assert alive[:, :2].all()  # rows 0, 1: everyone acts
    assert not alive[:, 2:5, 2].any() and alive[:, 2:5, :2].all()  # agent 2 left after step 2
    action_mask = buffer.storage["action_mask"][: buffer.size(), 2:5, 2]
    assert action_mask[..., 0].all() and not action_mask[..., 1:].any()  # only the no-op is left to it
    assert np.all(buffer.lengths[: buffer.size()] == 5) and not buffer.storage["terminated"].any()


class SharedReward(ToyEnv):
    """Every agent still in the episode gets reward 1 at every step."""

    def step(self, actions):
        obs, rewards, terms, truncs, infos = super().step(actions)
        return obs, {agent: 1.0 for agent in rewards}, terms, truncs, infos


def test_mean_reward_divides_by_the_agents_alive_at_that_step():
    # Agent 2 of 3 leaves at step 2: a mean over all 3 would turn the shared 1.0 into 2/3.
    env = make_team_vec_env(SharedReward(n_agents=3, leave_at=2), black_death=True, reward_aggregation="mean")
    env.reset()
    for _ in range(6):
        _, rewards, _, _ = env.step(np.zeros((1, 3), dtype=np.int64))
        assert rewards[0] == pytest.approx(1.0)
    summed = make_team_vec_env(SharedReward(n_agents=3, leave_at=2), black_death=True)
    summed.reset()
    assert [float(summed.step(np.zeros((1, 3), dtype=np.int64))[1][0]) for _ in range(3)] == [3.0, 3.0, 2.0]


def _last_step_info(env: ToyEnv, black_death: bool = True) -> dict:
    team = make_team_vec_env(env, black_death=black_death)
    team.reset()
    while True:
        _, _, dones, infos = team.step(np.zeros((1, len(env.possible_agents)), dtype=np.int64))
        if dones[0]:
            return infos[0]


def test_a_team_ends_terminated_only_when_every_agent_still_alive_has_terminated():
    # The last step: agent 2 terminates as the time limit truncates agents 0 and 1, who are
    # still there to bootstrap from, so the team is truncated.
    info = _last_step_info(ToyEnv(n_agents=3, leave_at=6, max_steps=6))
    assert info["terminated"] is False and info["TimeLimit.truncated"] is True
    np.testing.assert_array_equal(info["terminal_observation"]["alive"], [1, 1, 0])
    # Every agent still alive terminates: the team is terminated.
    info = _last_step_info(ToyEnv(n_agents=3, leave_at=2, terminate_at=4, max_steps=6))
    assert info["terminated"] is True and info["TimeLimit.truncated"] is False
    # Agent 2 left earlier (terminated); the time limit then truncates the two still alive.
    info = _last_step_info(ToyEnv(n_agents=3, leave_at=2, max_steps=6))
    assert info["terminated"] is False and info["TimeLimit.truncated"] is True
    # In the replay buffer: no terminal at the mixed last step, so its target bootstraps.
    model = toy_model(ToyEnv(n_agents=3, leave_at=6, max_steps=6), black_death=True)
    model.learn(24)
    assert model.replay_buffer.size() == 4 and not model.replay_buffer.storage["terminated"].any()


@pytest.mark.parametrize(
    "make, error, words",
    [
        (lambda: mpe2_module("simple_spread").env(), TypeError, "aec_to_parallel"),
        (lambda: spread_env(continuous_actions=True), ValueError, "Discrete"),
        (lambda: __import__("gymnasium").make("CartPole-v1"), TypeError, "ParallelEnv"),
        (lambda: "simple_spread_v3", TypeError, r"not a name \('simple_spread_v3'\): build the env first.*presets"),
    ],
)
def test_unusable_envs_get_a_clear_error(make, error, words):
    with pytest.raises(error, match=words):
        EMIX("MlpPolicy", make())


def test_agents_with_different_or_image_spaces_get_a_clear_error():
    from gymnasium import spaces

    class Mixed(ToyEnv):
        def observation_space(self, agent):
            return spaces.Box(-1, 1, (4 if agent == "agent_0" else 5,), np.float32)

    class Actions(ToyEnv):
        def action_space(self, agent):
            return spaces.Discrete(3 if agent == "agent_0" else 4)

    class Image(ToyEnv):
        def observation_space(self, agent):
            return spaces.Box(0, 255, (8, 8, 3), np.uint8)

    with pytest.raises(ValueError, match="pad_observations_v0"):
        EMIX("MlpPolicy", Mixed())
    with pytest.raises(ValueError, match="pad_action_space_v0"):
        EMIX("MlpPolicy", Actions())
    with pytest.raises(ValueError, match="flat"):
        EMIX("MlpPolicy", Image())
    with pytest.raises(TypeError, match="team VecEnv"):
        from stable_baselines3.common.env_util import make_vec_env

        EMIX("MlpPolicy", make_vec_env("CartPole-v1"))


def test_env_without_state_uses_concatenated_observations():
    model = toy_model(ToyEnv(with_state=False))
    assert "state" not in model.observation_space.spaces
    assert model.policy.state_dim == 2 * 4
    model.learn(60)
    assert "state" not in model.replay_buffer.storage  # not stored twice
    batch = model.replay_buffer.sample(3)
    th.testing.assert_close(batch.state, batch.obs.flatten(2))


@pytest.mark.parametrize(
    "kwargs, words",
    [
        (dict(beta=-0.1), "beta must be >= 0"),
        (dict(mixer="qtran"), "mixer must be one of"),
        (dict(n_target_mixers=0), "n_target_mixers must be >= 1"),
        (dict(reward_aggregation="max"), "reward_aggregation must be one of"),
        (dict(gradient_steps=-1), "gradient_steps must be >= 0"),
        (dict(buffer_size=0), "buffer_size must be >= 1"),
        (dict(batch_size=0), "batch_size must be >= 1"),
        (dict(buffer_size=16, batch_size=32), "batch_size=32 episodes.*buffer_size=16"),
        (dict(learning_rate=-1), r"learning_rate must be > 0 .*got -1"),
        (dict(gamma=1.5), r"gamma must be in \[0, 1\] \(the discount factor\), got 1.5"),
        (dict(exploration_final_eps=2.0), r"exploration_final_eps must be in \[0, 1\]"),
        (dict(exploration_initial_eps=-0.1), r"exploration_initial_eps must be in \[0, 1\]"),
        (dict(exploration_steps=-5), "exploration_steps must be >= 0"),
        (dict(target_update_interval=0), r"target_update_interval must be >= 1 \(gradient steps between target"),
        (dict(learning_starts=-1), "learning_starts must be >= 0"),
        (dict(max_grad_norm=0), "max_grad_norm must be > 0"),
        (dict(beta=float("nan")), "beta must be >= 0"),
    ],
)
def test_bad_settings_get_a_clear_error(kwargs, words):
    with pytest.raises(ValueError, match=words):
        EMIX("MlpPolicy", ToyEnv(), **kwargs)
    with pytest.raises(ValueError, match="Unknown policy"):
        EMIX("CnnPolicy", ToyEnv())


def test_a_budget_that_cannot_reach_the_first_update_warns_at_learn():
    model = toy_model(learning_starts=8)  # 6-step episodes: the first update needs 48 steps
    words = r"will likely take no gradient step.*about 2 episodes.*needs 8 episodes.*at least 48"
    with pytest.warns(NoGradientStepWarning, match=words) as caught:
        model.learn(12)
    # the warning points at the call of learn, not into sb3_emix
    assert [w.filename for w in caught if w.category is NoGradientStepWarning] == [__file__]
    assert model._n_updates == 0
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        model.learn(48, reset_num_timesteps=False)  # 8 episodes in all: the budget reaches it
    assert model._n_updates > 0


def test_a_learn_that_took_no_gradient_step_says_so_when_the_episode_length_is_unknown():
    model = toy_model(learning_starts=8)
    model.env.venv.max_episode_steps = None  # an env that declares no time limit
    with pytest.warns(UserWarning, match=r"took no gradient step.*needs 8 episodes.*holds 2") as caught:
        model.learn(12)
    assert [w.filename for w in caught if w.category is NoGradientStepWarning] == [__file__]


def test_the_default_log_interval_dumps_once_per_that_many_team_episodes(monkeypatch):
    # 100k steps of simple_spread are 4,000 episodes: logging every 4 printed 1,000 tables.
    model = toy_model(ToyEnv(max_steps=1), learning_starts=10**6, buffer_size=10**6, verbose=1)
    dumps = []
    monkeypatch.setattr(model, "dump_logs", lambda: dumps.append(model._episode_num))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # no gradient step is wanted here
        model.learn(4000)
    assert dumps == list(range(DEFAULT_LOG_INTERVAL, 4001, DEFAULT_LOG_INTERVAL)) and len(dumps) <= 100


def test_a_3000_step_run_with_verbose_1_prints_a_rollout_table(capsys):
    # 120 episodes of simple_spread: the default log interval must fall within them.
    model = EMIX("MlpPolicy", spread_env(), learning_starts=10**6, buffer_size=200, seed=0, device="cpu", verbose=1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # no gradient step is wanted here
        model.learn(3000)
    out = capsys.readouterr().out
    assert "rollout/" in out and "ep_rew_mean" in out and out.count("total_timesteps") >= 2


def test_rmsprop_keeps_the_paper_settings_unless_overridden():
    model = toy_model(policy_kwargs=dict(optimizer_kwargs=dict(alpha=0.9)))
    group = model.policy.optimizer.param_groups[0]
    assert (group["alpha"], group["eps"]) == (0.9, 1e-5)
    adam = toy_model(policy_kwargs=dict(optimizer_class=th.optim.Adam))
    assert isinstance(adam.policy.optimizer, th.optim.Adam)


def test_optimizers_update_all_parameters_at_once_unless_told_otherwise():
    # foreach is torch's default on CUDA only; on the CPU the per-parameter loop took 1.5x longer.
    for optimizer_class in (th.optim.RMSprop, th.optim.Adam):
        model = toy_model(policy_kwargs=dict(optimizer_class=optimizer_class))
        assert model.policy.optimizer.param_groups[0]["foreach"] is True
    model = toy_model(policy_kwargs=dict(optimizer_kwargs=dict(foreach=False)))
    assert model.policy.optimizer.param_groups[0]["foreach"] is False


def test_set_env_then_continue_resets_the_env_once():
    model = toy_model()
    model.learn(30)
    env = make_team_vec_env(ToyEnv())
    resets = []
    original = env.reset
    env.reset = lambda: resets.append(1) or original()
    model.set_env(env)
    model.learn(12, reset_num_timesteps=False)
    assert len(resets) == 1 and model.num_timesteps == 42
