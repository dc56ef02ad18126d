"""What the surprise term measures, and the common random numbers that pair methods by seed.

E comes from one network (the target agent) on both sides, is off at true terminals, and the
``scaled`` term is centred; a step that fails before the optimizer leaves the statistics as they
were. Methods given one seed start from the same weights and draw the same exploration noise.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from conftest import toy_model, train_on
from stable_baselines3.common.callbacks import BaseCallback
from test_reference_loss import BETA, model_for, synthetic_batch
from toy_env import ToyEnv

from sb3_emix import EMIX
from sb3_emix.loss import agent_q_values, emix_loss, observation_std, surprise_term
from sb3_emix.surprise import SurpriseScale
from sb3_emix.zoo.presets import METHODS


def batch_for(model):
    return synthetic_batch(model.policy.obs_dim, model.policy.state_dim, model.policy.n_actions)


def energies_seen_by_the_loss(model, batch) -> th.Tensor:
    """The lse pairs the loss asks the surprise mixer for, stacked (statistics left unchanged)."""
    mixer, seen = model.policy.surprise_mixer, []
    original = mixer.energy_pair

    def spy(*args):
        pair = original(*args)
        seen.append(th.stack(pair))
        return pair

    mixer.energy_pair = spy
    try:
        emix_loss(model.policy, batch, model._loss_settings(), update_statistics=False)
    finally:
        del mixer.energy_pair
    return seen[0]


def online_next_actions(model, batch) -> th.Tensor:
    """[B, T, N] a', the online agent's greedy next actions among the available ones."""
    prev = th.cat([th.full_like(batch.actions[:, :1], -1), batch.actions], 1)
    with th.no_grad():
        q_all, _ = model.policy.agent(batch.obs, prev)
    return q_all[:, 1:].masked_fill(~batch.action_mask[:, 1:], -th.inf).argmax(-1)


@pytest.mark.parametrize("surprise_update", ["frozen", "scaled"])
def test_the_energy_reads_the_target_agent_at_the_next_actions_the_online_agent_picks(surprise_update):
    model = model_for(surprise_update, 2)
    batch = batch_for(model)
    before, picked = energies_seen_by_the_loss(model, batch), online_next_actions(model, batch)
    th.manual_seed(4)
    with th.no_grad():
        for p in model.policy.agent.parameters():  # random noise on the online agent alone
            p.add_(0.15 * th.randn_like(p))
    after, repicked = energies_seen_by_the_loss(model, batch), online_next_actions(model, batch)
    real = batch.mask.bool()
    moved = (picked != repicked).any(-1) & real  # [B, T]: a step where some agent's a' changed
    assert moved.any() and (real & ~moved).any()
    # The loss sees the batch's transitions end to end ([1, M - 1]): so must the masks.
    real, moved = (x.bool() for x in batch.end_to_end(real.float(), moved.float())[1])
    # lse (the target agent's values of the actions taken) does not depend on the online agent ...
    th.testing.assert_close(after[0], before[0], rtol=0, atol=0)
    # ... and lse' does through a' only: it moves exactly at the steps where a' changed.
    th.testing.assert_close(after[1][real & ~moved], before[1][real & ~moved], rtol=0, atol=0)
    assert (after[1][moved] != before[1][moved]).all()
    with th.no_grad():
        model.policy.agent_target.fc2.bias.add_(5.0)
    assert not th.allclose(energies_seen_by_the_loss(model, batch), after)


@pytest.mark.parametrize("surprise_update", ["frozen", "scaled"])
def test_no_surprise_term_at_a_true_terminal_and_a_truncated_step_keeps_it(surprise_update):
    model = model_for(surprise_update, 2)
    batch = batch_for(model)
    g = th.Generator().manual_seed(5)
    q, q_next = (th.randn(batch.actions.shape, generator=g, dtype=th.float64) for _ in range(2))
    energy, term = surprise_term(model.policy, batch, q, q_next, BETA)
    terminal = batch.terminated.bool()
    assert terminal.sum() == 2 and (term[terminal] == 0).all() and (energy[terminal] == 0).all()
    real, kept = batch.mask.bool(), ~terminal & batch.mask.bool()
    assert (term[kept] != 0).all()
    # The last step of a truncated episode bootstraps, and keeps its term.
    assert term[0, 5] != 0 and batch.terminated[0, 5] == 0 and real[0, 5]
    if surprise_update == "scaled":
        # A fresh model's energy statistics are this batch's, over non-terminal real steps only.
        statistics = model.policy.surprise_scale.energy
        th.testing.assert_close(statistics.mean, energy[kept].mean())
        th.testing.assert_close(statistics.var, energy[kept].var(correction=0))


def test_a_toy_env_with_terminals_gets_no_term_at_its_terminal_steps():
    model = toy_model(ToyEnv(terminate_at=3, max_steps=6), beta=0.5, surprise_update="frozen")
    model.learn(60)
    batch = model.replay_buffer.sample(8)
    chosen = agent_q_values(model.policy, batch)
    sigma = observation_std(batch.obs)
    lse, lse_next = model.policy.surprise_mixer.energy_pair(batch.state, sigma, chosen.target, chosen.next)
    _, term = surprise_term(model.policy, batch, chosen.target, chosen.next, 0.5)
    terminal, real = batch.terminated.bool(), batch.mask.bool()
    assert terminal.any()
    # After a true terminal nothing follows: lse' - lse would measure no transition, so the term is 0 there.
    assert (lse_next[terminal] != 0).all() and (lse[terminal] != 0).all()
    assert (term[terminal] == 0).all() and (term[real & ~terminal] != 0).all()


def test_the_scaled_term_is_centred_so_a_one_signed_energy_gives_both_signs():
    scale = SurpriseScale(state_dim=2).double()
    g = th.Generator().manual_seed(7)
    # An energy of one sign throughout, as phi's initial weights can make it.
    energy = 0.5 + 0.1 * (2 * th.rand(200, generator=g, dtype=th.float64) - 1)
    scale.reward.update(th.full((10,), 2.0, dtype=th.float64), th.ones(10, dtype=th.float64))
    scale.energy.update(energy, th.ones(200, dtype=th.float64))
    term = scale.term(energy, BETA)
    assert (energy > 0).all() and (term > 0).any() and (term < 0).any()
    assert abs(float(term.mean())) < 1e-12  # no value is clipped here: exactly centred
    th.testing.assert_close(term.std(correction=0), th.tensor(BETA * 2.0, dtype=th.float64))


def test_an_exception_before_the_optimizer_step_leaves_the_statistics_and_weights_as_they_were(monkeypatch):
    model = toy_model(beta=0.1, surprise_update="scaled")
    model.learn(60)
    scale = model.policy.surprise_scale
    statistics = {k: v.clone() for k, v in scale.state_dict().items()}
    weights = {k: v.clone() for k, v in model.policy.state_dict().items()}
    n_updates = model._n_updates

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(th.nn.utils, "clip_grad_norm_", interrupted)
    with pytest.raises(KeyboardInterrupt):
        train_on(model, model.replay_buffer.sample(4))
    assert model._n_updates == n_updates
    for key, value in scale.state_dict().items():
        assert th.equal(value, statistics[key]), key
    for key, value in model.policy.state_dict().items():
        assert th.equal(value, weights[key]), key


class RecordActions(BaseCallback):
    """The joint actions of every step, optionally reseeding the global generators first."""

    def __init__(self, scramble_globals: bool = False) -> None:
        super().__init__()
        self.actions, self.scramble = [], scramble_globals
        self.draws = np.random.default_rng(99)

    def _on_step(self) -> bool:
        self.actions.append(self.locals["actions"].copy())
        if self.scramble:
            th.manual_seed(int(self.draws.integers(2**31)))
            np.random.seed(int(self.draws.integers(2**31)))
        return True


# These runs stop before the first gradient step on purpose.
pytestmark = pytest.mark.filterwarnings("ignore:learn.*take no gradient step")


def acted(method: str, steps: int, **kwargs) -> tuple[EMIX, np.ndarray]:
    model = toy_model(ToyEnv(masks=True), learning_starts=50, batch_size=4, seed=3, **METHODS[method])
    record = RecordActions(**kwargs)
    model.learn(steps, callback=record)
    return model, np.stack(record.actions)


def test_one_seed_gives_every_method_the_same_initial_weights_and_the_same_actions_until_training():
    models, actions = {}, {}
    for method in ("QMIX", "TwinQMIX", "EMIX"):
        models[method], actions[method] = acted(method, 240)  # 40 episodes, before learning_starts
    for method in ("TwinQMIX", "EMIX"):
        np.testing.assert_array_equal(actions[method], actions["QMIX"])
        for module in ("agent", "mixer"):
            ours, qmix = getattr(models[method].policy, module), getattr(models["QMIX"].policy, module)
            for (name, value), other in zip(ours.state_dict().items(), qmix.state_dict().values()):
                assert th.equal(value, other), f"{method} {module}.{name}"
        # Their replay sampling draws the same episodes too.
        assert (
            models[method].replay_buffer.rng.bit_generator.state == models["QMIX"].replay_buffer.rng.bit_generator.state
        )
    assert 0 < (actions["EMIX"] != actions["EMIX"][0]).mean()  # exploration did vary the actions
    other_seed = toy_model(ToyEnv(masks=True), seed=4, **METHODS["EMIX"])
    assert not th.equal(other_seed.policy.agent.fc1.weight, models["EMIX"].policy.agent.fc1.weight)


def test_exploration_and_replay_sampling_ignore_the_global_generators():
    _, plain = acted("EMIX", 120)
    model, scrambled = acted("EMIX", 120, scramble_globals=True)
    np.testing.assert_array_equal(scrambled, plain)
    first = toy_model(seed=5)
    first.learn(60)
    second = toy_model(seed=5)
    second.learn(60)
    th.manual_seed(1)
    np.random.seed(1)
    a = first.replay_buffer.sample(4)
    th.manual_seed(2)
    np.random.seed(2)
    b = second.replay_buffer.sample(4)
    assert th.equal(a.obs, b.obs)


def test_the_random_streams_resume_where_they_stopped(tmp_path):
    model = toy_model(seed=6)
    model.learn(90)
    model.save(tmp_path / "m")
    model.save_replay_buffer(tmp_path / "b")
    loaded = EMIX.load(tmp_path / "m.zip", env=ToyEnv(), device="cpu")
    loaded.load_replay_buffer(tmp_path / "b.pkl")
    np.testing.assert_array_equal(loaded._exploration_rng.random(6), model._exploration_rng.random(6))
    np.testing.assert_array_equal(
        loaded.replay_buffer.rng.integers(1000, size=6), model.replay_buffer.rng.integers(1000, size=6)
    )
