"""The mixer registry: a new mixer is one class plus one registry line (or a policy kwarg)."""

from __future__ import annotations

import pytest
import torch as th
from conftest import toy_model
from torch import nn

from sb3_emix import EMIX
from sb3_emix.mixers import MIXERS, Mixer, VDNMixer


class WeightedSumMixer(Mixer):
    """Q_tot = sum_n |w_n| q_n with learned per-head weights: monotonic, and small enough to check by hand."""

    def __init__(self, n_agents: int, state_dim: int, n_heads: int = 1, scale: float = 1.0) -> None:
        super().__init__(n_agents, state_dim, n_heads)
        self.weight = nn.Parameter(th.full((n_heads, n_agents), scale))

    def forward(self, q: th.Tensor, state: th.Tensor) -> th.Tensor:
        lead = state.shape[:-1]
        q = q.reshape(-1, *lead, self.n_agents).expand(self.n_heads, *lead, self.n_agents)
        w = self.weight.abs().reshape(self.n_heads, *([1] * len(lead)), self.n_agents)
        return (q * w).sum(-1)


def test_a_registered_mixer_is_selectable_by_name_trains_and_round_trips(monkeypatch, tmp_path):
    monkeypatch.setitem(MIXERS, "weighted", WeightedSumMixer)
    model = toy_model(mixer="weighted", beta=0.0, n_target_mixers=2, target_update_interval=2)
    assert isinstance(model.policy.mixer, WeightedSumMixer) and model.policy.mixer_targets.n_heads == 2
    before = model.policy.mixer.weight.detach().clone()
    model.learn(150)
    assert model._n_updates > 0 and not th.equal(model.policy.mixer.weight, before)
    # The default copy_head_from writes a snapshot into one head and leaves the other alone.
    other = model.policy.mixer_targets.weight[0].clone()
    model.policy.update_targets([1], model._n_updates)
    assert th.equal(model.policy.mixer_targets.weight[1], model.policy.mixer.weight[0])
    assert th.equal(model.policy.mixer_targets.weight[0], other)
    model.save(tmp_path / "m.zip")
    loaded = EMIX.load(tmp_path / "m.zip")
    assert th.equal(loaded.policy.mixer.weight, model.policy.mixer.weight)


def test_a_mixer_class_in_policy_kwargs_gets_its_kwargs():
    model = toy_model(beta=0.0, policy_kwargs=dict(mixer_class=WeightedSumMixer, mixer_kwargs=dict(scale=3.0)))
    assert isinstance(model.policy.mixer, WeightedSumMixer)
    assert th.all(model.policy.mixer.weight == 3.0)
    model.learn(60)


def test_bad_mixers_get_clear_errors():
    with pytest.raises(ValueError, match="mixer must be one of"):
        toy_model(mixer="nope")
    with pytest.raises(TypeError, match="subclass of sb3_emix.mixers.Mixer"):
        toy_model(policy_kwargs=dict(mixer_class=nn.Linear))
    with pytest.raises(ValueError, match="VDN.*no parameters.*n_target_mixers=1"):
        toy_model(mixer="vdn", beta=0.0, n_target_mixers=2)


def test_vdn_returns_one_row_per_head():
    mixer = VDNMixer(n_agents=3, state_dim=4, n_heads=2)
    q, s = th.randn(5, 3), th.randn(5, 4)
    out = mixer(q, s)
    assert out.shape == (2, 5)
    th.testing.assert_close(out[1], q.sum(-1))


@pytest.mark.parametrize("mixer_class", [cls for cls in MIXERS.values()])
def test_q_tot_never_falls_when_one_agents_q_rises(mixer_class):
    # QMIX's monotonicity (dQ_tot/dq_n >= 0), checked directly on random states, heads and rises.
    th.manual_seed(0)
    mixer = mixer_class(n_agents=4, state_dim=6, n_heads=3)
    with th.no_grad():
        for p in mixer.parameters():
            p.mul_(3.0)  # large weights of both signs: a missing |.| would show
    state, q = th.randn(512, 6), th.randn(512, 4)
    for agent in range(4):
        risen = q.clone()
        risen[:, agent] += th.rand(512) * 2.0
        assert (mixer(risen, state) >= mixer(q, state) - 1e-6).all(), agent
