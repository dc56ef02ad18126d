"""Nothing lost, nothing confusing: resume, atomic checkpoints, interrupts, faults, bad input."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import traceback

import numpy as np
import pytest
import torch as th
from conftest import params, toy_model
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.evaluation import evaluate_policy
from toy_env import ToyEnv

from sb3_emix import EMIX, make_team_vec_env
from sb3_emix.utils import deferred_interrupt


def test_resume_restores_every_piece_of_training_state(tmp_path):
    model = toy_model(n_target_mixers=3, target_update_interval=4, exploration_steps=1000)
    model.learn(330)  # 55 episodes, 52 gradient steps: 13 target updates, so the next target mixer is head 1
    model.save(tmp_path / "m")
    model.save_replay_buffer(tmp_path / "b")
    loaded = EMIX.load(tmp_path / "m.zip", env=ToyEnv(), device="cpu")
    loaded.load_replay_buffer(tmp_path / "b.pkl")
    assert loaded.num_timesteps == 330 and loaded._episode_num == 55
    assert loaded.exploration_rate == pytest.approx(model.exploration_rate) and 0.01 < loaded.exploration_rate < 1
    assert loaded._n_updates == model._n_updates > 0
    assert loaded._n_updates == 52 and loaded.policy.target_snapshot_steps.tolist() == [52, 44, 48]
    for name, tensor in model.policy.mixer_targets.state_dict().items():
        th.testing.assert_close(tensor, loaded.policy.mixer_targets.state_dict()[name])
    saved_opt, loaded_opt = model.policy.optimizer.state_dict(), loaded.policy.optimizer.state_dict()
    assert saved_opt["param_groups"] == loaded_opt["param_groups"]
    for key, state in saved_opt["state"].items():
        for name, value in state.items():
            th.testing.assert_close(value, loaded_opt["state"][key][name])
    assert loaded.replay_buffer.size() == model.replay_buffer.size() == 55
    for name, array in model.replay_buffer.storage.items():
        np.testing.assert_array_equal(array, loaded.replay_buffer.storage[name])

    # Continuing counts on from where it stopped: epsilon keeps annealing, the target phase
    # goes on with head 1, the episode counter and the buffer grow.
    head_before = [p[1].clone() for p in loaded.policy.mixer_targets.parameters()]
    loaded.learn(30, reset_num_timesteps=False)  # 5 episodes, 5 gradient steps: the 56th is update 14
    assert loaded.num_timesteps == 360 and loaded._episode_num == 60
    assert loaded.exploration_rate < model.exploration_rate
    assert loaded.policy.target_snapshot_steps.tolist() == [52, 56, 48]
    assert any(not th.equal(a, p[1]) for a, p in zip(head_before, loaded.policy.mixer_targets.parameters()))
    assert loaded.replay_buffer.size() == 60
    assert loaded._n_updates == model._n_updates + 5


def test_a_model_restarted_saved_loaded_and_restarted_trains_as_the_one_that_saved_it(tmp_path):
    def model_on(env):
        return toy_model(env, learning_starts=4, batch_size=4, n_envs=2, seed=5)

    def trained(model):
        model.learn(400, reset_num_timesteps=False)
        return model

    whole = model_on(ToyEnv(random_length=True, max_steps=9))
    whole.learn(290)
    assert whole.replay_buffer.unfinished_steps() > 0  # the checkpoint cuts episodes in progress
    dropped = whole.restart_episodes()
    assert dropped > 0 and whole.replay_buffer.unfinished_steps() == 0 and whole.num_timesteps == 294
    whole.save(tmp_path / "m")
    whole.save_replay_buffer(tmp_path / "b")
    loaded = EMIX.load(tmp_path / "m.zip", env=ToyEnv(random_length=True, max_steps=9), device="cpu")
    loaded.load_replay_buffer(tmp_path / "b.pkl")
    loaded.restart_episodes()  # the new env reset as the saved model's will be
    trained(whole), trained(loaded)
    assert loaded.num_timesteps == whole.num_timesteps and loaded.n_updates == whole.n_updates > 0
    for (name, ours), theirs in zip(whole.policy.state_dict().items(), loaded.policy.state_dict().values()):
        assert th.equal(ours, theirs), name


def _greedy_return(model, n: int = 30) -> float:
    env = make_team_vec_env(ToyEnv())
    env.seed(123)
    return float(evaluate_policy(model, env, n_eval_episodes=n)[0])


@pytest.mark.slow
def test_resumed_training_keeps_improving_rather_than_restarting(tmp_path):
    kwargs = dict(exploration_steps=1500, target_update_interval=20, learning_rate=1e-3, batch_size=16)
    model = toy_model(**kwargs)
    untrained = _greedy_return(model)
    model.learn(2400)
    before = _greedy_return(model)
    model.save(tmp_path / "m")
    model.save_replay_buffer(tmp_path / "b")
    resumed = EMIX.load(tmp_path / "m.zip", env=ToyEnv(), device="cpu")
    resumed.load_replay_buffer(tmp_path / "b.pkl")
    assert _greedy_return(resumed) == pytest.approx(before)
    resumed.learn(1200, reset_num_timesteps=False)
    after = _greedy_return(resumed)
    # Random play matches the target 1/3 of the time (team return ~4 of 12 here).
    assert untrained < 6.0 < before
    assert after >= before - 0.5, (untrained, before, after)


def test_a_killed_save_leaves_the_previous_checkpoint_intact(tmp_path):
    path = tmp_path / "model.zip"
    model = toy_model()
    model.save(path)
    original = path.read_bytes()
    # The child trains, then saves over the same path but stalls before the data reaches the
    # disk (a slow disk, simulated); it is killed there with SIGKILL.
    child = textwrap.dedent(
        f"""
        import sys, time
        sys.path.insert(0, {os.path.dirname(__file__)!r})
        import sb3_emix.utils as utils
        from conftest import toy_model

        def stall(fd):
            print("writing", flush=True)
            time.sleep(60)

        model = toy_model(seed=5)
        model.learn(60)
        utils.os.fsync = stall
        model.save({str(path)!r})
        """
    )
    proc = subprocess.Popen([sys.executable, "-c", child], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "writing"
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        proc.kill()
    assert path.read_bytes() == original
    leftovers = [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]
    assert leftovers, "the kill landed after the save had finished"
    EMIX.load(path)
    # A later save still works and replaces the file.
    model.learn(12)
    model.save(path)
    assert path.read_bytes() != original


def test_saves_keep_normal_file_permissions(tmp_path):
    model = toy_model()
    model.save(tmp_path / "m.zip")
    umask = os.umask(0)
    os.umask(umask)
    assert (tmp_path / "m.zip").stat().st_mode & 0o777 == 0o666 & ~umask


def test_a_failed_save_leaves_no_partial_file(tmp_path):
    model = toy_model()

    class Unpicklable:
        def __reduce__(self):
            raise RuntimeError("cannot pickle")

    model.save(tmp_path / "m.zip")
    before = (tmp_path / "m.zip").read_bytes()
    with pytest.raises(RuntimeError, match="cannot pickle"):
        model.replay_buffer.poison = Unpicklable()
        model.save_replay_buffer(tmp_path / "b.pkl")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.zip"]
    assert (tmp_path / "m.zip").read_bytes() == before


class RaiseAt(BaseCallback):
    def __init__(self, step: int, error: BaseException) -> None:
        super().__init__()
        self.step, self.error = step, error

    def _on_step(self) -> bool:
        if self.n_calls == self.step:
            raise self.error
        return True


def test_keyboard_interrupt_mid_episode_keeps_the_model_consistent(tmp_path):
    model = toy_model()
    with pytest.raises(KeyboardInterrupt):
        model.learn(1000, callback=RaiseAt(40, KeyboardInterrupt()))  # step 4 of episode 7
    # The 4 steps of the dropped half episode are not counted: 6 whole episodes of 6 steps.
    assert model.num_timesteps == 36
    assert model.replay_buffer.size() == 6  # only whole episodes
    assert np.all(model.replay_buffer.lengths[:6] == 6)
    model.save(tmp_path / "m.zip")
    EMIX.load(tmp_path / "m.zip")
    model.learn(36, reset_num_timesteps=False)  # the env is reset: 6 fresh whole episodes
    assert model.num_timesteps == 72
    assert model.replay_buffer.size() == 12 and np.all(model.replay_buffer.lengths[:12] == 6)


def test_an_interrupt_uncounts_the_steps_of_every_dropped_half_episode():
    # Two copies: a fault inside the third env step, then a Ctrl-C in a callback at the third
    # step of the second episodes; neither leaves the steps of the episodes in progress counted.
    model = toy_model(ToyEnv(fail_at=3), n_envs=2)
    with pytest.raises(RuntimeError, match="toy env failure"):
        model.learn(1000)
    assert model.num_timesteps == 0
    model = toy_model(n_envs=2)
    with pytest.raises(KeyboardInterrupt):
        model.learn(1000, callback=RaiseAt(9, KeyboardInterrupt()))
    assert model.num_timesteps == 2 * 6 and model.replay_buffer.size() == 2


@pytest.fixture
def sigint_handler():
    """Set the SIGINT handler for one test (the process may start with SIGINT ignored, e.g. ``cmd &``)."""
    before = signal.getsignal(signal.SIGINT)
    yield lambda handler: signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGINT, before)


def test_ctrl_c_inside_a_critical_section_waits_for_its_end(sigint_handler):
    sigint_handler(signal.default_int_handler)
    done = []
    with pytest.raises(KeyboardInterrupt):
        with deferred_interrupt():
            os.kill(os.getpid(), signal.SIGINT)
            done.append("finished")
    assert done == ["finished"]
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_a_critical_section_keeps_an_ignored_sigint_ignored(sigint_handler):
    # A background job or nohup run starts with SIGINT ignored: the block must not end it.
    sigint_handler(signal.SIG_IGN)
    done = []
    with deferred_interrupt():
        os.kill(os.getpid(), signal.SIGINT)
        done.append("finished")
    assert done == ["finished"]
    assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN


def test_a_critical_section_hands_a_held_back_sigint_to_the_handler_before(sigint_handler):
    calls = []

    def handler(signum, frame):
        calls.append(signum)

    sigint_handler(handler)
    with deferred_interrupt():
        os.kill(os.getpid(), signal.SIGINT)
        assert calls == []
    assert calls == [signal.SIGINT]
    assert signal.getsignal(signal.SIGINT) is handler


def test_env_fault_reaches_the_user_with_its_traceback_and_nothing_half_stored(tmp_path):
    model = toy_model(ToyEnv(fail_at=4))
    with pytest.raises(RuntimeError, match="toy env failure") as info:
        model.learn(100)
    frames = [frame.name for frame in traceback.extract_tb(info.tb)]
    assert "step" in frames and frames[-1] == "step"
    assert model.replay_buffer.size() == 0
    model.save(tmp_path / "m.zip")
    model.learn(60, reset_num_timesteps=False)  # the fault was transient: training resumes
    assert model.replay_buffer.size() == 10 and np.all(model.replay_buffer.lengths[:10] == 6)


@pytest.mark.parametrize(
    "env, words",
    [
        (ToyEnv(masks=True, empty_mask_at=2), "agent_0.*no valid action at step 2"),
        (ToyEnv(nan_at=3), "agent_0.*non-finite.*step 3"),
        (ToyEnv(bad_reward_at=2), "agent_0.*non-finite reward inf at step 2"),
        (ToyEnv(n_agents=3, leave_at=2), "left the episode at step 2"),
    ],
)
def test_bad_env_data_is_named_with_agent_and_step(env, words):
    model = toy_model(env)
    with pytest.raises(ValueError, match=words):
        model.learn(30)


@pytest.mark.parametrize("n_envs", [0, -1, 1.5, True])
def test_n_envs_must_be_a_positive_integer(n_envs):
    with pytest.raises(ValueError, match="n_envs must be a positive integer"):
        EMIX("MlpPolicy", ToyEnv(), n_envs=n_envs)


def test_dict_observations_without_an_observation_key_are_refused():
    from gymnasium import spaces

    class DictObs(ToyEnv):
        def observation_space(self, agent):
            return spaces.Dict({"position": spaces.Box(-1, 1, (2,)), "velocity": spaces.Box(-1, 1, (2,))})

    with pytest.raises(ValueError, match="'observation' key"):
        EMIX("MlpPolicy", DictObs())


@pytest.mark.parametrize("damage", ["garbage", "truncated", "empty"])
def test_corrupted_or_truncated_checkpoints_get_a_clear_error(tmp_path, damage):
    model = toy_model()
    model.save(tmp_path / "m.zip")
    data = (tmp_path / "m.zip").read_bytes()
    bad = {"garbage": os.urandom(len(data)), "truncated": data[: len(data) // 2], "empty": b""}[damage]
    (tmp_path / "bad.zip").write_bytes(bad)
    with pytest.raises(ValueError, match="corrupted or truncated"):
        EMIX.load(tmp_path / "bad.zip")
    assert (tmp_path / "bad.zip").read_bytes() == bad


@pytest.mark.parametrize("name", ["missing.zip", "missing"])
def test_a_missing_checkpoint_is_reported_by_the_path_given(tmp_path, name):
    path = tmp_path / name
    with pytest.raises(FileNotFoundError) as info:
        EMIX.load(path)
    # SB3 retries with ".zip" appended and reports that path: "missing.zip.zip".
    assert info.value.filename == str(path)
    assert ".zip.zip" not in str(info.value)


@pytest.mark.parametrize("term", ["TD", "energy"])
def test_non_finite_loss_names_its_term_and_leaves_the_model_unchanged(term):
    model = toy_model(beta=0.1)
    model.learn(60)
    with th.no_grad():
        net = model.policy.surprise_mixer.main_net if term == "energy" else model.policy.mixer.value
        next(net.parameters()).fill_(float("nan"))
    before = params(model)
    updates = model._n_updates
    with pytest.raises(FloatingPointError, match=f"the {term} term"):
        model.train(1, 4)
    after = params(model)
    assert model._n_updates == updates
    for key in before:
        np.testing.assert_array_equal(before[key], after[key])


def test_non_finite_state_and_agentless_envs_are_refused():
    class NanState(ToyEnv):
        def state(self):
            state = super().state()
            if self.t == 2:
                state[0] = np.nan
            return state

    with pytest.raises(ValueError, match="state\\(\\) returned non-finite values at step 2"):
        toy_model(NanState()).learn(20)

    class NoAgents(ToyEnv):
        def __init__(self):
            super().__init__()
            self.possible_agents = []

    with pytest.raises(ValueError, match="no possible_agents"):
        EMIX("MlpPolicy", NoAgents())


def test_the_buffer_stores_whole_episodes_only():
    model = toy_model()
    env = make_team_vec_env(ToyEnv(max_steps=3), n_envs=2)
    obs, buffer = env.reset(), model.replay_buffer
    for step in range(3):
        actions = np.zeros((2, 2), dtype=np.int64)
        new_obs, rewards, dones, infos = env.step(actions)
        buffer.add(obs, new_obs, actions, rewards, dones, infos)  # SB3's ReplayBuffer.add
        obs = new_obs
        assert buffer.size() == (2 if step == 2 else 0)  # an episode is stored when it ends
    new_obs, rewards, dones, infos = env.step(actions)
    buffer.add(obs, new_obs, actions, rewards, dones, infos)
    assert buffer.drop_unfinished() == 2 and buffer.size() == 2  # one step of each copy, dropped
    from sb3_emix import EpisodeReplayBuffer

    with pytest.raises(ValueError, match="optimize_memory_usage"):
        EpisodeReplayBuffer(10, model.observation_space, model.action_space, optimize_memory_usage=True)
