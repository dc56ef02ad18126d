"""``overlap_learning``: gradient steps in a background thread, acting one round behind."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch as th
from conftest import params, toy_model
from toy_env import ToyEnv

from sb3_emix import EMIX


class LaggedSequential(EMIX):
    """
    The reference: everything in one thread, acting with a copy of the agent taken just before
    each round of gradient steps, which is what ``overlap_learning`` promises.
    """

    def _acting_agent(self):
        if self._actor is None:
            self._actor = copy.deepcopy(self.policy.agent)
        return self._actor

    def train(self, gradient_steps: int, batch_size: int = 32) -> None:
        self._acting_agent().load_state_dict(self.policy.agent.state_dict())
        super().train(gradient_steps, batch_size)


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


@pytest.mark.parametrize("kwargs", [{}, {"beta": 0.0, "n_target_mixers": 1}, {"n_envs": 2}])
def test_overlapped_learning_equals_sequential_learning_that_acts_one_round_behind(kwargs):
    overlapped = toy_model(overlap_learning=True, **FAST, **kwargs).learn(300)
    reference = lagged_model(**kwargs).learn(300)
    assert overlapped._n_updates == reference._n_updates > 20
    assert_same_params(overlapped, reference)
    # The lag is real: acting with the newest weights learns something else.
    plain = toy_model(**FAST, **kwargs).learn(300)
    assert any(not np.array_equal(v, params(plain)[k]) for k, v in params(overlapped).items())


def test_overlapped_runs_with_one_seed_give_identical_parameters():
    runs = [toy_model(overlap_learning=True, n_envs=2, **FAST).learn(300) for _ in range(2)]
    assert_same_params(*runs)


def test_learn_returns_with_its_last_gradient_steps_finished_and_logged():
    model = toy_model(overlap_learning=True).learn(120)
    assert model._learner is None
    assert model.logger.name_to_value["train/n_updates"] == model._n_updates > 0


def test_a_failing_gradient_step_in_the_thread_raises_in_learn_and_leaves_the_model_unchanged():
    model = toy_model(overlap_learning=True).learn(60)
    with th.no_grad():
        next(model.policy.mixer.value.parameters()).fill_(float("nan"))
    before, updates = params(model), model._n_updates
    with pytest.raises(FloatingPointError, match="the TD term"):
        model.learn(60, reset_num_timesteps=False)
    assert model._learner is None and model._n_updates == updates
    after = params(model)
    for key in before:
        np.testing.assert_array_equal(before[key], after[key])


def test_save_and_predict_wait_for_the_steps_in_progress_and_the_setting_round_trips(tmp_path):
    model = toy_model(overlap_learning=True).learn(60)
    # A round started by hand, as learn() does after an episode: save() must not catch it midway.
    model._train_in_background(3, 4)
    path = tmp_path / "model.zip"
    model.save(path)
    assert model._learner is None
    loaded = EMIX.load(path, env=ToyEnv())
    assert loaded.overlap_learning is True and loaded._n_updates == model._n_updates
    assert_same_params(model, loaded)
    model._train_in_background(1, 4)
    obs = model.env.reset()
    model.predict(obs, deterministic=True)
    assert model._learner is None
    loaded.learn(60, reset_num_timesteps=False)
