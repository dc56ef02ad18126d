"""Target updates count gradient steps, at every cadence; the replay ratio is counted and logged.

The paper refreshes its targets every 200 episodes at PyMARL's one gradient step per episode:
200 gradient steps. Counted in episodes, 16 env copies at JaxMARL's cadence put the Maxmin's two
heads 8 gradient steps apart, and the min did nothing.
"""

from __future__ import annotations

import pytest
import torch as th
from conftest import toy_model
from stable_baselines3.common.logger import configure
from toy_env import ToyEnv

from sb3_emix.zoo.presets import SMAX_MAPS, SMAX_REPLAY_RATIO, get_preset

SMAX_CADENCE_KEYS = ("train_freq", "gradient_steps", "batch_size")


def smax_cadence() -> dict:
    """The SMAX presets' cadence (the same for every map)."""
    cadences = [{k: get_preset(f"smax-{name}")["model_kwargs"][k] for k in SMAX_CADENCE_KEYS} for name in SMAX_MAPS]
    assert all(c == cadences[0] for c in cadences)
    return cadences[0]


def updates_seen(model) -> list[int]:
    """Record the gradient-step count of every target update ``model`` makes from now on."""
    seen, update = [], model.policy.update_targets

    def recorded(mixer_heads, n_updates) -> None:
        seen.append(n_updates)
        update(mixer_heads, n_updates)

    model.policy.update_targets = recorded
    return seen


@pytest.mark.parametrize(
    "cadence",
    [
        {"n_envs": 1},  # the paper's: one gradient step per episode
        {"n_envs": 4, "train_freq": (8, "step"), "gradient_steps": 3},
        {"n_envs": 16, **smax_cadence(), "learning_starts": 32},
    ],
    ids=["paper", "steps", "smax-presets"],
)
def test_the_heads_hold_snapshots_the_interval_apart_in_gradient_steps(cadence):
    model = toy_model(n_target_mixers=2, target_update_interval=7, **cadence)
    seen = updates_seen(model)
    model.learn(6 * 16 * 12 if cadence["n_envs"] == 16 else 600)
    n = model._n_updates
    assert n >= 21
    # One update every 7 gradient steps, however many episodes or env steps that takes.
    assert seen == list(range(7, n + 1, 7))
    snapshots = sorted(model.policy.target_snapshot_steps.tolist())
    assert snapshots == [seen[-2], seen[-1]] and snapshots[1] - snapshots[0] == 7


def test_overlapped_learning_refreshes_the_targets_at_the_same_gradient_steps():
    kwargs = dict(n_target_mixers=2, target_update_interval=3, n_envs=2)
    sequential = toy_model(**kwargs)
    sequential.learn(240)
    overlapped = toy_model(overlap_learning=True, **kwargs)
    overlapped.learn(240)
    assert overlapped._n_updates == sequential._n_updates > 6
    assert th.equal(overlapped.policy.target_snapshot_steps, sequential.policy.target_snapshot_steps)


def test_the_replay_ratio_counts_the_real_transitions_sampled_per_env_step():
    model = toy_model(ToyEnv(max_steps=7, random_length=True), batch_size=4)
    model.set_logger(configure(None, []))
    sampled, sample = [], model.replay_buffer.sample

    def counted(batch_size, env=None):
        batch = sample(batch_size, env)
        sampled.append(float(batch.mask.sum()))
        return batch

    model.replay_buffer.sample = counted
    model.learn(300)
    assert model._n_updates == len(sampled) > 0
    assert model.replay_ratio == pytest.approx(sum(sampled) / model.num_timesteps)
    assert model.logger.name_to_value["train/replay_ratio"] == pytest.approx(model.replay_ratio, rel=0.2)


def test_the_smax_presets_feed_the_learner_the_anchors_data():
    # JaxMARL's QMIX samples 16 real transitions per env step; the presets' rounds of collected
    # episodes keep the ratio whatever the episode length (checked here after the warm-up).
    model = toy_model(ToyEnv(max_steps=9), n_envs=16, learning_starts=32, **smax_cadence())
    model.learn(16 * 9 * 8)
    before, steps = model._n_sampled_transitions, model.num_timesteps
    model.learn(16 * 9 * 16, reset_num_timesteps=False)
    ratio = (model._n_sampled_transitions - before) / (model.num_timesteps - steps)
    assert ratio >= SMAX_REPLAY_RATIO
    # Epsilon anneals over at least PyMARL's ~2,000 gradient steps at these episode lengths (SMAX 3m's ~15).
    steps_per_episode = smax_cadence()["gradient_steps"] / smax_cadence()["train_freq"][0]
    assert get_preset("smax-3m")["model_kwargs"]["exploration_steps"] / 15 * steps_per_episode >= 2000
