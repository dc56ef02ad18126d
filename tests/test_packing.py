"""The learner's layout computes what the padded batch computes: the agent on packed sequences
(``RNNAgent.q_values``, ``PackedGRU``) and everything after it on the transitions end to end
(``EpisodeBatch.end_to_end``), against ``nn.GRU`` on the padded batch and the loss without either.
"""

from __future__ import annotations

import pytest
import torch as th
from conftest import toy_model
from test_reference_loss import N, model_for, synthetic_batch
from toy_env import ToyEnv

from sb3_emix.agents import PackedSequences, RNNAgent
from sb3_emix.buffers import EpisodeBatch
from sb3_emix.loss import emix_loss
from sb3_emix.zoo.presets import METHODS

LENGTHS = [[7, 3, 7, 1, 5, 2], [4], [3, 3, 3], [1, 1]]


@pytest.mark.parametrize("lengths", LENGTHS)
def test_packed_layout_holds_each_real_step_once_sorted_longest_first(lengths):
    rows, n = th.tensor(lengths), 2
    packed = PackedSequences.of(rows, max(lengths), n)
    real = (th.arange(max(lengths))[None] < rows[:, None]).unsqueeze(-1).expand(-1, -1, n)
    assert sorted(packed.padded_index.tolist()) == real.flatten().nonzero().squeeze(1).tolist()
    assert packed.sizes == sorted(packed.sizes, reverse=True) and sum(packed.sizes) == int(real.sum())
    # A row's previous step is the same sequence one step earlier, in the padded layout too.
    steps = packed.previous >= 0
    here, before = packed.padded_index[steps], packed.padded_index[packed.previous[steps]]
    assert th.equal(here - before, th.full_like(here, n))


@pytest.mark.parametrize("lengths", LENGTHS)
def test_packed_agent_equals_the_padded_gru_with_every_gradient(lengths):
    th.manual_seed(0)
    agent = RNNAgent(obs_dim=5, n_actions=4, n_agents=3, hidden_dim=16).double()
    b, t, n = len(lengths), max(lengths), 3
    obs, prev = th.randn(b, t, n, 5, dtype=th.float64), th.randint(-1, 4, (b, t, n))
    real = (th.arange(t)[None] < th.tensor(lengths)[:, None]).double()[..., None, None]
    weight = th.randn(b, t, n, 4, dtype=th.float64) * real  # a loss that reads the real steps alone

    def outputs_and_gradients(q_of):
        agent.zero_grad()
        q = q_of()
        (q * weight).sum().backward()
        return q.detach(), [p.grad.clone() for p in agent.parameters()]

    padded, padded_grads = outputs_and_gradients(lambda: agent(obs, prev)[0])
    packed, packed_grads = outputs_and_gradients(
        lambda: agent.q_values(obs, prev, PackedSequences.of(th.tensor(lengths), t, n))
    )
    th.testing.assert_close(packed * real, padded * real, rtol=1e-5, atol=1e-5)
    assert (packed * (1 - real) == 0).all()
    for got, want in zip(packed_grads, padded_grads):
        th.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
        # One-step sequences start from h = 0: only there may the recurrent weights get none.
        assert want.abs().sum() > 0 or t == 1


def test_end_to_end_keeps_each_transition_and_masks_the_slots_between_episodes():
    model = toy_model(ToyEnv(n_agents=N, obs_dim=4, n_actions=3))
    batch = synthetic_batch(model.policy.obs_dim, model.policy.state_dim, model.policy.n_actions)
    flat, (steps,) = batch.end_to_end(th.arange(batch.mask.numel()).reshape(batch.mask.shape).double())
    real = batch.mask.bool()
    n_real, b = int(real.sum()), len(real)
    assert flat.obs.shape[:2] == (1, n_real + b) and flat.rewards.shape == (1, n_real + b - 1)
    kept = flat.mask[0].bool()
    assert int(kept.sum()) == n_real
    th.testing.assert_close(steps[0][kept], real.flatten().nonzero().squeeze(1).double())
    th.testing.assert_close(flat.rewards[0][kept], batch.rewards[real])
    for name in ("rewards", "terminated"):
        assert (getattr(flat, name)[0][~kept] == 0).all()
    # Each transition's next row is its episode's next observation.
    th.testing.assert_close(flat.state[0, 1:][kept], batch.state[:, 1:][real])


def padded_computation(monkeypatch) -> None:
    """The learner as it was before its layout: nn.GRU on the padded batch, the loss on [B, T]."""
    monkeypatch.setattr(RNNAgent, "q_values", lambda self, obs, prev, packed: self(obs, prev)[0])
    monkeypatch.setattr(EpisodeBatch, "end_to_end", lambda self, *more: (self, list(more)))


@pytest.mark.parametrize("method", ["EMIX-frozen", "EMIX", "QMIX", "TwinQMIX"])
def test_the_loss_and_every_gradient_equal_the_padded_computations(method, monkeypatch):
    frozen = method == "EMIX-frozen"
    model = model_for("frozen" if frozen else "scaled", 1 if method == "QMIX" else 2)
    if method in ("QMIX", "TwinQMIX"):
        model.beta = METHODS[method]["beta"]
    policy = model.policy
    batch = synthetic_batch(policy.obs_dim, policy.state_dim, policy.n_actions)
    saved = None if policy.surprise_scale is None else policy.surprise_scale.snapshot()

    def loss_and_gradients():
        if saved is not None:
            policy.surprise_scale.restore(saved)
        policy.optimizer.zero_grad(set_to_none=True)
        loss, stats = emix_loss(policy, batch, model._loss_settings())
        loss.backward()
        return loss.detach(), stats, [p.grad.clone() for p in policy.online_parameters]

    got = loss_and_gradients()
    with monkeypatch.context() as patched:
        padded_computation(patched)
        want = loss_and_gradients()
    th.testing.assert_close(got[0], want[0], rtol=1e-5, atol=1e-5)
    assert got[1].keys() == want[1].keys()
    for key in want[1]:
        th.testing.assert_close(got[1][key], want[1][key], rtol=1e-5, atol=1e-5, equal_nan=True)
    for g, w in zip(got[2], want[2]):
        th.testing.assert_close(g, w, rtol=1e-5, atol=1e-5)
    assert any(w.abs().sum() > 0 for w in want[2])


def test_chunks_hold_whole_episodes_within_the_bound_on_real_agent_steps():
    model = toy_model(ToyEnv(n_agents=N, obs_dim=4, n_actions=3))
    batch = synthetic_batch(model.policy.obs_dim, model.policy.state_dim, model.policy.n_actions)
    rows = ((batch.mask.sum(1) + 1) * N).tolist()  # 21, 15, 21, 9, 18
    chunks = list(batch.chunks(40))
    assert [len(c.mask) for c in chunks] == [2, 2, 1]  # 21 + 15 = 36 | 21 + 9 = 30 | 18
    assert th.equal(th.cat([c.mask for c in chunks]), batch.mask)
    assert all(sum(((c.mask.sum(1) + 1) * N).tolist()) <= 40 for c in chunks)
    assert list(batch.chunks(int(sum(rows)))) == [batch]
    assert [len(c.mask) for c in batch.chunks(1)] == [1] * len(rows)  # never less than one episode
