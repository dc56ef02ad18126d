"""``overlap_learning``: gradient steps in a learner process, acting one round behind."""

from __future__ import annotations

import copy
import csv
import os
import signal

import numpy as np
import pytest
import torch as th
from conftest import params, toy_model
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import configure
from toy_env import ToyEnv

from sb3_emix import EMIX


class LaggedSequential(EMIX):
    """
    The reference: everything in one process, acting with a copy of the agent taken just before
    each round of gradient steps, which is what ``overlap_learning`` promises.
    """

    def _acting_agent(self):
        if getattr(self, "_lagged_agent", None) is None:
            self._lagged_agent = copy.deepcopy(self.policy.agent)
        return self._lagged_agent

    def train(self, gradient_steps: int, batch_size: int = 32) -> None:
        self._acting_agent().load_state_dict(self.policy.agent.state_dict())
        super().train(gradient_steps, batch_size)

    def learn(self, *args, **kwargs):
        # Each learn() starts acting with the weights as they are (set_parameters, load, an earlier learn).
        self._acting_agent().load_state_dict(self.policy.agent.state_dict())
        return super().learn(*args, **kwargs)


# Short exploration, so that the greedy actions (what the lag changes) are most of the run's.
FAST = dict(target_update_interval=3, exploration_steps=60, exploration_final_eps=0.1)


def lagged_model(**kwargs) -> EMIX:
    args = dict(learning_starts=4, batch_size=4, seed=0, device="cpu", **FAST)
    args.update(kwargs)
    return LaggedSequential("MlpPolicy", ToyEnv(), **args)


def assert_same_params(a: EMIX, b: EMIX) -> None:
    pa, pb = params(a), params(b)
    for key in pa:
        np.testing.assert_array_equal(pa[key], pb[key], err_msg=key)


def assert_same_optimizer_state(a: EMIX, b: EMIX) -> None:
    sa, sb = a.policy.optimizer.state_dict()["state"], b.policy.optimizer.state_dict()["state"]
    assert sa.keys() == sb.keys() and len(sa) > 0
    for index in sa:
        for key in sa[index]:
            np.testing.assert_array_equal(sa[index][key].numpy(), sb[index][key].numpy(), err_msg=f"{index}.{key}")


def idle(model: EMIX) -> bool:
    """No round of gradient steps in progress."""
    return model._overlap is None or not model._overlap.busy


@pytest.mark.parametrize(
    "kwargs", [{}, {"beta": 0.0, "n_target_mixers": 1}, {"n_envs": 2}, {"surprise_update": "scaled", "beta": 0.1}]
)
def test_overlapped_learning_equals_sequential_learning_that_acts_one_round_behind(kwargs):
    overlapped = toy_model(overlap_learning=True, **FAST, **kwargs).learn(300)
    reference = lagged_model(**kwargs).learn(300)
    assert overlapped._n_updates == reference._n_updates > 20
    assert_same_params(overlapped, reference)
    # The optimizer's state came back from the learner process at the end of learn().
    assert_same_optimizer_state(overlapped, reference)
    # The lag is real: acting with the newest weights learns something else.
    plain = toy_model(**FAST, **kwargs).learn(300)
    assert any(not np.array_equal(v, params(plain)[k]) for k, v in params(overlapped).items())


def test_overlapped_runs_with_one_seed_give_identical_parameters():
    runs = [toy_model(overlap_learning=True, n_envs=2, **FAST).learn(300) for _ in range(2)]
    assert_same_params(*runs)


def test_learn_returns_with_its_last_gradient_steps_finished_and_logged():
    model = toy_model(overlap_learning=True).learn(120)
    assert idle(model) and model._overlap.process.alive  # the process stays for the next learn()
    assert model.logger.name_to_value["train/n_updates"] == model._n_updates > 0


def test_a_failing_gradient_step_in_the_learner_process_raises_in_learn_and_leaves_the_model_unchanged():
    model = toy_model(overlap_learning=True).learn(60)
    with th.no_grad():
        next(model.policy.mixer.value.parameters()).fill_(float("nan"))
    before, updates = params(model), model._n_updates
    with pytest.raises(FloatingPointError, match="the TD term"):
        model.learn(60, reset_num_timesteps=False)
    assert idle(model) and model._n_updates == updates
    after = params(model)
    for key in before:
        np.testing.assert_array_equal(before[key], after[key])


def test_save_and_predict_wait_for_the_steps_in_progress_and_the_setting_round_trips(tmp_path):
    model = toy_model(overlap_learning=True).learn(60)
    # A round started by hand, as learn() does after an episode: save() must not catch it midway.
    model.train(3, 4)
    path = tmp_path / "model.zip"
    model.save(path)
    assert idle(model)
    loaded = EMIX.load(path, env=ToyEnv())
    assert loaded.overlap_learning is True and loaded._n_updates == model._n_updates
    assert_same_params(model, loaded)
    model.train(1, 4)
    obs = model.env.reset()
    model.predict(obs, deterministic=True)
    assert idle(model)
    loaded.learn(60, reset_num_timesteps=False)


def test_get_and_set_parameters_wait_for_the_steps_in_progress_and_bring_the_optimizer_back():
    model = toy_model(overlap_learning=True).learn(60)
    before = copy.deepcopy(model.get_parameters())  # state dicts hold the live (shared) tensors
    model.train(3, 4)
    taken = model.get_parameters()
    assert idle(model) and not model._overlap.holds_optimizer
    assert any(not th.equal(taken["policy"][k], before["policy"][k]) for k in before["policy"])
    model.train(3, 4)
    model.set_parameters(before)
    # The round finished before the weights were set, so none of its steps landed on them.
    assert idle(model) and not model._overlap.holds_optimizer
    for key, value in before["policy"].items():
        assert th.equal(model.policy.state_dict()[key], value), key


def train_logs(model: EMIX) -> dict[str, float]:
    return {key: value for key, value in model.logger.name_to_value.items() if key.startswith("train/")}


def test_the_learner_process_statistics_are_recorded_under_the_sequential_keys_with_its_values():
    # No dumps (log_interval=None): each key keeps the value of its last record, the last round's.
    overlapped = toy_model(overlap_learning=True, **FAST).learn(300, log_interval=None)
    reference = lagged_model().learn(300, log_interval=None)
    logs = train_logs(overlapped)
    assert logs.keys() >= {"train/loss", "train/td_error_abs", "train/grad_norm", "train/energy_ratio"}
    assert logs == train_logs(reference)


def test_progress_csv_of_an_overlapped_run_fills_the_columns_of_a_sequential_one(tmp_path):
    columns = {}
    for overlap in (False, True):
        model = toy_model(overlap_learning=overlap, **FAST)
        model.set_logger(configure(str(tmp_path / str(overlap)), ["csv"]))
        model.learn(300, log_interval=10)
        with open(tmp_path / str(overlap) / "progress.csv") as file:
            rows = list(csv.DictReader(file))
        columns[overlap] = {key for key in rows[0] if key.startswith("train/")}
        for key in ["train/loss", "train/td_error_abs", "train/grad_norm", "train/energy_ratio", "train/n_updates"]:
            assert rows[-1][key], (overlap, key)
    assert columns[True] == columns[False]


def test_parameters_and_settings_changed_between_learn_calls_reach_the_learner_process():
    donor = toy_model(seed=1).learn(150).get_parameters()  # weights and optimizer state
    # One model's calls at a time: both draw on the global RNGs, which construction seeds.
    models = []
    for make in (lambda: toy_model(overlap_learning=True, **FAST), lagged_model):
        model = make().learn(150)
        model.set_parameters(donor)
        model.gamma, model.beta = 0.9, 0.05
        models.append(model.learn(150, reset_num_timesteps=False))
    overlapped, reference = models
    assert overlapped._n_updates == reference._n_updates
    assert_same_params(overlapped, reference)
    assert_same_optimizer_state(overlapped, reference)


def test_a_killed_learner_process_is_reported_and_a_new_one_takes_over():
    model = toy_model(overlap_learning=True).learn(60)
    first = model._overlap.process
    first._process.kill()
    first._process.join()
    model.train(1, 4)  # a dead process is replaced before a round starts
    assert model._overlap.process is not first and model._overlap.process.alive
    model._overlap.process._process.kill()
    with pytest.raises(RuntimeError, match="learner process of overlap_learning ended unexpectedly"):
        model.learn(60, reset_num_timesteps=False)
    assert model._overlap.process is None
    model.learn(60, reset_num_timesteps=False)
    assert idle(model)
    # Dead between rounds while it held the newest optimizer state: that loss is reported too.
    model.train(1, 4)
    model._finish_gradient_steps()
    model._overlap.process._process.kill()
    model._overlap.process._process.join()
    with pytest.raises(RuntimeError, match="ended unexpectedly"):
        model.train(1, 4)


def test_saving_after_the_learner_process_died_with_the_optimizer_state_refuses_and_writes_nothing(tmp_path):
    model = toy_model(overlap_learning=True).learn(60)
    model.train(1, 4)
    model._finish_gradient_steps()  # the newest optimizer state is still the learner's
    model._overlap.process._process.kill()
    model._overlap.process._process.join()
    with pytest.raises(RuntimeError, match="ended unexpectedly"):
        model.save(tmp_path / "model.zip")
    assert not list(tmp_path.iterdir())


def test_overlapped_learning_refuses_a_device_other_than_the_cpu():
    model = toy_model(overlap_learning=True)
    model.device = th.device("cuda")  # set by hand: learn() must refuse before touching it
    with pytest.raises(ValueError, match="needs device='cpu'"):
        model.learn(60)


class InterruptBoth(BaseCallback):
    """Sends SIGINT to this process and the learner process once, as Ctrl-C in a terminal does."""

    def __init__(self, learner_pid: int, at_step: int) -> None:
        super().__init__()
        self.learner_pid, self.at_step, self.sent = learner_pid, at_step, False

    def _on_step(self) -> bool:
        if not self.sent and self.num_timesteps >= self.at_step:
            self.sent = True
            os.kill(self.learner_pid, signal.SIGINT)
            os.kill(os.getpid(), signal.SIGINT)
        return True


@pytest.fixture
def ctrl_c_raises():
    """Python's own SIGINT handler, as in a terminal: a background job (CI's) inherits SIGINT ignored."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)


def test_ctrl_c_stops_learn_and_the_learner_process_survives_it_for_the_next_learn(ctrl_c_raises):
    model = toy_model(overlap_learning=True).learn(60)  # the learner starts with SIGINT handled, not ignored
    learner = model._overlap.process
    os.kill(learner._process.pid, signal.SIGINT)  # while it waits for a round
    learner._process.join(timeout=1)
    assert learner.alive
    with pytest.raises(KeyboardInterrupt):
        model.learn(300, reset_num_timesteps=False, callback=InterruptBoth(learner._process.pid, 100))
    assert model._overlap.process is learner and learner.alive and idle(model)
    updates = model._n_updates
    model.learn(60, reset_num_timesteps=False)
    assert model._overlap.process is learner and model._n_updates > updates
