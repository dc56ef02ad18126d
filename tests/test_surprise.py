"""The ``scaled`` reading of the surprise term: what each of its parts guarantees.

The loss itself is checked against the independent reference in ``test_reference_loss.py``;
these tests pin the properties a user relies on (beta sized in rewards, a bounded term,
finiteness, statistics that travel with the checkpoint).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from conftest import toy_model, train_on
from test_reference_loss import BETA, model_for, synthetic_batch
from toy_env import ToyEnv

from sb3_emix import EMIX
from sb3_emix.loss import surprise_term
from sb3_emix.surprise import RunningMoments, SurpriseScale


def scaled_term(batch) -> tuple[th.Tensor, th.Tensor]:
    """E and the term of a fresh float64 ``scaled`` model (the same seed every call) on ``batch``."""
    model = model_for("scaled", 2)
    g = th.Generator().manual_seed(3)
    b, t, n = batch.actions.shape
    q = th.randn(b, t, n, generator=g, dtype=th.float64)
    q_next = th.randn(b, t, n, generator=g, dtype=th.float64)
    return surprise_term(model.policy, batch, q, q_next, BETA)


def batch_and_model():
    model = model_for("scaled", 2)
    return synthetic_batch(model.policy.obs_dim, model.policy.state_dim, model.policy.n_actions)


def test_the_term_scales_with_the_reward():
    batch = batch_and_model()
    energy, term = scaled_term(batch)
    energy_k, term_k = scaled_term(batch._replace(rewards=batch.rewards * 7.0))
    th.testing.assert_close(energy_k, energy)
    th.testing.assert_close(term_k, 7.0 * term)
    assert term.abs().max() > 0


def test_the_term_is_clipped_at_c_reward_rms():
    batch = batch_and_model()
    # One non-terminal real step (the last of a truncated episode) whose next observations are
    # 1e3 times larger: its E is an outlier, some 4 stds from the mean.
    obs = batch.obs.clone()
    obs[2, 6] *= 1e3
    batch = batch._replace(obs=obs)
    model = model_for("scaled", 2)
    b, t, n = batch.actions.shape
    q = th.randn(b, t, n, dtype=th.float64)
    _, term = surprise_term(model.policy, batch, q, q, BETA)
    scale = model.policy.surprise_scale
    bound = BETA * SurpriseScale.CLIP * scale.reward.rms()
    real = batch.mask.bool()
    assert (term[real].abs() <= bound * (1 + 1e-12)).all()
    th.testing.assert_close(term[real].abs().max(), bound)  # the outlier sits at the bound


def test_a_batch_with_zero_reward_and_zero_energy_stays_finite():
    batch = batch_and_model()
    # Every step alike and q = q_next: E = 0 everywhere (sigma_E at its floor) and rho_r = 0.
    batch = batch._replace(
        rewards=th.zeros_like(batch.rewards),
        obs=batch.obs[:, :1].expand_as(batch.obs),
        state=batch.state[:, :1].expand_as(batch.state),
    )
    model = model_for("scaled", 2)
    q = th.ones(batch.actions.shape, dtype=th.float64)
    energy, term = surprise_term(model.policy, batch, q, q, BETA)
    assert (energy == 0).all() and (term == 0).all()
    loss, stats = model.loss(batch)
    # oldest_head_min is NaN by design while every head holds the same snapshot.
    assert th.isfinite(loss) and all(th.isfinite(v) for k, v in stats.items() if k != "oldest_head_min")


def test_running_moments_weigh_the_first_batches_equally():
    rng = np.random.default_rng(0)
    moments = RunningMoments((3,), rate=0.01).double()
    batches = [rng.normal(size=(8, 3)) * (i + 1) + i for i in range(5)]
    for x in batches:
        moments.update(th.as_tensor(x), th.ones(8, dtype=th.float64))
    pooled = np.concatenate(batches)
    np.testing.assert_allclose(moments.mean.numpy(), pooled.mean(0), rtol=1e-12)
    np.testing.assert_allclose(moments.var.numpy(), pooled.var(0), rtol=1e-12)
    np.testing.assert_allclose(moments.rms().numpy(), np.sqrt((pooled**2).mean(0)), rtol=1e-12)
    # Padding (weight 0) is left out, and an all-padding batch changes nothing.
    before = moments.state_dict()
    moments.update(th.full((4, 3), 1e6, dtype=th.float64), th.zeros(4, dtype=th.float64))
    for key, value in moments.state_dict().items():
        assert th.equal(value, before[key])


def test_past_one_over_rate_updates_the_statistics_forget():
    moments = RunningMoments(rate=0.5)
    for value in (0.0, 0.0, 0.0, 8.0):
        moments.update(th.tensor([value]), th.ones(1))
    # Weights 1, 1/2, 1/2, 1/2: the last batch counts half.
    assert moments.mean.item() == pytest.approx(4.0)


def test_the_statistics_are_saved_and_a_loaded_model_continues_as_the_original(tmp_path):
    model = toy_model(beta=0.1, surprise_update="scaled")
    model.learn(150)
    scale = model.policy.surprise_scale
    assert scale.reward.count.item() == model._n_updates > 0
    model.save(tmp_path / "m.zip")
    loaded = EMIX.load(tmp_path / "m.zip", env=ToyEnv(), device="cpu")
    for key, value in scale.state_dict().items():
        assert th.equal(value, loaded.policy.surprise_scale.state_dict()[key]), key
    batch = model.replay_buffer.sample(4)
    train_on(model, batch)
    train_on(loaded, batch)
    for key, value in model.policy.state_dict().items():
        assert th.equal(value, loaded.policy.state_dict()[key]), key


def test_moments_of_chunks_combined_equal_the_moments_of_the_whole_batch():
    # A chunked batch (long episodes) updates the scaled reading's statistics once, from its chunks' moments.
    th.manual_seed(0)
    x, weight = th.randn(9, 4, 3) * 5 + 2, (th.rand(9, 4) > 0.3).float()
    weight[3:6] = 0.0  # a chunk of padding only
    whole = RunningMoments.moments(x, weight)
    parts = [RunningMoments.moments(x[i : i + 3], weight[i : i + 3]) for i in range(0, 9, 3)]
    for got, want in zip(RunningMoments.combine(parts), whole):
        th.testing.assert_close(got, want)
    assert RunningMoments.combine([None, None]) is None


def test_restoring_a_snapshot_puts_the_statistics_back_in_place():
    model = toy_model(beta=0.1, surprise_update="scaled")
    model.learn(60)
    scale = model.policy.surprise_scale
    before = {k: v.clone() for k, v in scale.state_dict().items()}
    buffers = [buffer.data_ptr() for buffer in scale.buffers()]
    snapshot = scale.snapshot()
    batch = model.replay_buffer.sample(4)
    scale.observe([batch], [batch.rewards.new_ones(batch.actions.shape)], [batch.obs.new_ones(batch.alive.shape)])
    scale.observe_energy([batch], [batch.rewards])
    assert not th.equal(scale.energy.mean, before["energy.mean"])
    scale.restore(snapshot)
    for key, value in scale.state_dict().items():
        assert th.equal(value, before[key]), key
    # In place: a copy in shared memory (the learner process's) sees the restored values.
    assert [buffer.data_ptr() for buffer in scale.buffers()] == buffers
