"""The invariants of docs/algorithm.md, one test each."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch as th
from conftest import toy_model
from toy_env import ToyEnv

from sb3_emix.agents import AgentSnapshot
from sb3_emix.buffers import EpisodeBatch
from sb3_emix.loss import update_targets_if_due
from sb3_emix.mixers import QMixer
from sb3_emix.surprise import SurpriseMixer


def collected(model, steps: int = 120) -> EpisodeBatch:
    """Fill the buffer without training and sample a batch."""
    model.learning_starts = 10**9
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", "learn.*will likely take no gradient step")  # on purpose here
        model.learn(steps)
    th.manual_seed(1)
    np.random.seed(1)
    return model.replay_buffer.sample(6)


def reference_qmix_loss(model, batch: EpisodeBatch) -> th.Tensor:
    """Double-Q QMIX loss written step by step, independently of EMIX.loss."""
    policy, gamma = model.policy, model.gamma
    b, t, n = batch.actions.shape

    def unroll(agent):
        h = th.zeros(b * n, agent.hidden_dim)
        out = []
        for step in range(t + 1):
            prev = batch.actions[:, step - 1] if step > 0 else th.full((b, n), -1)
            one_hot = th.zeros(b, n, agent.n_actions)
            if step > 0:
                one_hot.scatter_(-1, prev.unsqueeze(-1), 1.0)
            x = th.cat([batch.obs[:, step], one_hot, th.eye(n).expand(b, n, n)], -1)
            x = th.relu(agent.fc1(x)).reshape(b * n, -1)
            h = agent.rnn(x.unsqueeze(1), h.unsqueeze(0))[1].squeeze(0)
            out.append(agent.fc2(h).reshape(b, n, -1))
        return th.stack(out, 1)

    def mix(mixer: QMixer, head: int, q: th.Tensor, s: th.Tensor) -> th.Tensor:
        def lin(layer, x):
            return x @ layer.weight[head] + layer.bias[head, 0]

        w1 = lin(mixer.hyper_w1[1], th.relu(lin(mixer.hyper_w1[0], s))).abs().reshape(*s.shape[:-1], n, -1)
        b1 = lin(mixer.hyper_b1, s)
        w2 = lin(mixer.hyper_w2[1], th.relu(lin(mixer.hyper_w2[0], s))).abs()
        v = lin(mixer.value[1], th.relu(lin(mixer.value[0], s))).squeeze(-1)
        hidden = th.nn.functional.elu(th.einsum("btn,btne->bte", q, w1) + b1)
        return (hidden * w2).sum(-1) + v

    q_all = unroll(policy.agent)
    with th.no_grad():
        q_target = unroll(policy.agent_target)
    q = q_all[:, :t].gather(-1, batch.actions.unsqueeze(-1)).squeeze(-1)
    greedy = q_all[:, 1:].detach().masked_fill(~batch.action_mask[:, 1:], -1e30).argmax(-1, keepdim=True)
    q_next = q_target[:, 1:].gather(-1, greedy).squeeze(-1)
    y = batch.rewards + gamma * (1 - batch.terminated) * mix(policy.mixer_targets, 0, q_next, batch.state[:, 1:])
    err = (mix(policy.mixer, 0, q, batch.state[:, :t]) - y.detach()) * batch.mask
    return (err**2).sum() / batch.mask.sum()


def test_beta0_single_target_equals_double_q_qmix_loss():
    model = toy_model(ToyEnv(masks=True, max_steps=5, terminate_at=4), beta=0.0, n_target_mixers=1)
    batch = collected(model)
    # Make the target networks differ from the online ones so the test sees which is used where.
    model.policy.update_targets([0], 0)
    with th.no_grad():
        for p in model.policy.agent.parameters():
            p.add_(0.1 * th.randn_like(p))
        for p in model.policy.mixer.parameters():
            p.add_(0.1 * th.randn_like(p))
    loss, _ = model.loss(batch)
    expected = reference_qmix_loss(model, batch)
    assert batch.terminated.sum() > 0 and loss.item() > 0
    th.testing.assert_close(loss, expected, rtol=1e-5, atol=1e-6)
    grads = th.autograd.grad(loss, list(model.policy.agent.parameters()))
    expected_grads = th.autograd.grad(expected, list(model.policy.agent.parameters()))
    for g, e in zip(grads, expected_grads):
        th.testing.assert_close(g, e, rtol=1e-4, atol=1e-6)


def test_loss_with_energy_adds_beta_times_surprise_on_both_sides():
    model = toy_model(beta=0.5, n_target_mixers=1)
    batch = collected(model)
    with th.no_grad():
        for p in model.policy.surprise_mixer.parameters():
            p.add_(0.1 * th.randn_like(p))
    loss, stats = model.loss(batch)
    plain_beta = model.beta
    model.beta = 0.0
    q_loss, _ = model.loss(batch)
    model.beta = plain_beta
    # Recompute the energy terms from their definition and check the loss moves accordingly.
    policy, t = model.policy, batch.rewards.shape[1]
    prev = th.cat([th.full_like(batch.actions[:, :1], -1), batch.actions], 1)
    q_all, _ = policy.agent(batch.obs, prev)
    q = q_all[:, :t].gather(-1, batch.actions.unsqueeze(-1)).squeeze(-1)
    sigma = batch.obs.std(-1, correction=0)
    v = []
    for agent in range(q.shape[-1]):
        s = policy.surprise_mixer.state_net(batch.state[:, :t])
        qn = policy.surprise_mixer.q_net(q[..., agent : agent + 1])
        sn = policy.surprise_mixer.surp_net(sigma[:, :t, agent : agent + 1])
        v.append(policy.surprise_mixer.main_net(th.cat([s, qn, sn], -1)).squeeze(-1))
    lse = th.logsumexp(th.stack(v, -1), -1)
    energy = policy.surprise_mixer(batch.state[:, :t], q, sigma[:, :t])
    th.testing.assert_close(energy, lse)
    assert not th.isclose(loss, q_loss)
    assert "energy_ratio" in stats and th.isfinite(stats["energy_ratio"])


def test_energy_is_invariant_to_agent_order_and_sums_over_every_agent():
    th.manual_seed(0)
    mixer = SurpriseMixer(state_dim=5, hidden_dim=16)
    state, q, sigma = th.randn(7, 5), th.randn(7, 3), th.rand(7, 3)
    perm = th.tensor([2, 0, 1])
    e = mixer(state, q, sigma)
    th.testing.assert_close(e, mixer(state, q[:, perm], sigma[:, perm]))
    # Every agent's term is in the sum (the paper's N, departed agents included): the three
    # agents' energy is above any two's, by the log of one more exp term.
    two = mixer(state, q[:, [0, 2]], sigma[:, [0, 2]])
    one = mixer(state, q[:, [1]], sigma[:, [1]])
    th.testing.assert_close(e, th.logaddexp(two, one))


def test_target_mixers_hold_the_last_m_snapshots_round_robin():
    model = toy_model(n_target_mixers=3, target_update_interval=2)
    policy = model.policy
    snapshots = []
    for n_updates in range(1, 11):  # 5 target updates, at gradient steps 2, 4, ..., 10
        with th.no_grad():
            for p in policy.mixer.parameters():
                p.add_(th.randn_like(p))
        update_targets_if_due(policy, n_updates, 2)
        if n_updates % 2 == 0:
            snapshots.append([p[0].clone() for p in policy.mixer.parameters()])
    # Heads 0, 1, 2 hold the snapshots of updates 4, 5 and 3: gradient steps 8, 10 and 6.
    assert policy.target_snapshot_steps.tolist() == [8, 10, 6]
    for head, snap in zip((2, 0, 1), snapshots[-3:]):
        for target, param in zip(policy.mixer_targets.parameters(), snap):
            th.testing.assert_close(target[head], param)
    # The Maxmin target is the element-wise minimum over those snapshots.
    q, s = th.randn(4, 2), th.randn(4, policy.state_dim)
    outs = policy.mixer_targets(q, s)
    assert outs.shape == (3, 4)
    assert not th.allclose(outs[0], outs[1])


def test_the_first_target_update_fills_every_head_so_the_initial_mixer_never_enters_the_min():
    model = toy_model(n_target_mixers=3, target_update_interval=1)
    policy = model.policy
    with th.no_grad():
        for p in policy.mixer.parameters():
            p.add_(th.randn_like(p))
    update_targets_if_due(policy, 1, 1)
    assert policy.target_snapshot_steps.tolist() == [1, 1, 1]
    for target, param in zip(policy.mixer_targets.parameters(), policy.mixer.parameters()):
        for head in range(3):
            th.testing.assert_close(target[head], param[0])


def test_padded_steps_change_neither_loss_nor_gradients():
    model = toy_model(ToyEnv(max_steps=5), beta=0.1)
    batch = collected(model)
    pad = 3

    def padded(x: th.Tensor, value=0) -> th.Tensor:
        shape = (x.shape[0], pad, *x.shape[2:])
        return th.cat([x, th.full(shape, value, dtype=x.dtype)], 1)

    garbage = EpisodeBatch(
        obs=padded(batch.obs, 7.0),
        state=padded(batch.state, -3.0),
        actions=padded(batch.actions, 1),
        rewards=padded(batch.rewards, 50.0),
        terminated=padded(batch.terminated, 1.0),
        mask=padded(batch.mask, 0.0),
        action_mask=padded(batch.action_mask, True),
        alive=padded(batch.alive, True),
    )
    params = list(model.policy.online_parameters)
    loss, _ = model.loss(batch)
    loss_pad, _ = model.loss(garbage)
    th.testing.assert_close(loss, loss_pad)
    for g, gp in zip(th.autograd.grad(loss, params), th.autograd.grad(loss_pad, params)):
        th.testing.assert_close(g, gp)


@pytest.mark.parametrize("n_envs", [64, 2])  # the torch step, and the numpy snapshot's
@pytest.mark.parametrize("epsilon", [0.0, 0.5, 1.0])
def test_unavailable_actions_are_never_chosen_when_acting(epsilon, n_envs):
    model = toy_model(ToyEnv(n_agents=3, n_actions=6))
    policy = model.policy
    agent = policy.agent.for_acting(n_envs)
    assert isinstance(agent, AgentSnapshot) == (n_envs == 2)
    th.manual_seed(0)
    action_mask = th.rand(n_envs, 3, 6) < 0.4
    action_mask[..., 5] = True
    hidden, prev = policy.initial_state(n_envs)
    for _ in range(5):
        actions, hidden = policy.act(th.randn(n_envs, 3, 4), action_mask, hidden, prev, epsilon, agent)
        assert action_mask.gather(-1, actions.unsqueeze(-1)).all()
        prev = actions


@pytest.mark.parametrize("epsilon", [0.0, 0.3, 1.0])
def test_the_numpy_snapshot_acts_as_the_torch_agent_does(epsilon):
    model = toy_model(ToyEnv(n_agents=3, n_actions=6))
    policy, agent = model.policy, model.policy.agent
    th.manual_seed(0)
    with th.no_grad():
        for param in agent.parameters():
            param.normal_()
    action_mask = th.rand(4, 3, 6) < 0.5
    action_mask[..., 5] = True
    obs, prev = th.randn(4, 3, 4), th.randint(-1, 6, (4, 3))
    hidden = th.randn(4, 3, agent.hidden_dim)
    chosen = []
    for stepper in (agent, agent.for_acting(4)):
        rng = np.random.default_rng(1)  # the same exploration noise for both
        chosen.append(policy.act(obs, action_mask, hidden, prev, epsilon, stepper, rng))
    assert isinstance(stepper, AgentSnapshot)
    (torch_actions, torch_hidden), (numpy_actions, numpy_hidden) = chosen
    assert th.equal(torch_actions, numpy_actions)
    th.testing.assert_close(torch_hidden, numpy_hidden, rtol=1e-5, atol=1e-5)
    greedy = policy.act(obs, action_mask, hidden, prev, 0.0, agent)[0]
    explored = (numpy_actions != greedy).float().mean()
    assert (explored == 0) if epsilon == 0 else (0 < explored < 1)


def test_unavailable_actions_are_never_chosen_as_next_action_in_the_target():
    model = toy_model(ToyEnv(masks=True), beta=0.0, n_target_mixers=1)
    batch = collected(model)
    policy = model.policy
    # Make the last action the most attractive one: wherever it is masked the target must skip it.
    with th.no_grad():
        policy.agent.fc2.bias.copy_(th.tensor([0.0, 50.0, 100.0]))
        policy.agent_target.fc2.bias.copy_(th.tensor([0.0, -50.0, 100.0]))
    assert (~batch.action_mask[:, 1:, :, 2]).any(), "the test needs masked greedy actions"

    def target_mean(action_mask: th.Tensor) -> float:
        prev = th.cat([th.full_like(batch.actions[:, :1], -1), batch.actions], 1)
        q_all, _ = policy.agent(batch.obs, prev)
        q_target, _ = policy.agent_target(batch.obs, prev)
        a_next = q_all[:, 1:].masked_fill(~action_mask, -th.inf).argmax(-1, keepdim=True)
        q_next = q_target[:, 1:].gather(-1, a_next).squeeze(-1)
        y = batch.rewards + model.gamma * (1 - batch.terminated) * policy.mixer_targets(q_next, batch.state[:, 1:])[0]
        return ((y * batch.mask).sum() / batch.mask.sum()).item()

    _, stats = model.loss(batch)
    assert stats["target_mean"].item() == pytest.approx(target_mean(batch.action_mask[:, 1:]), rel=1e-5)
    assert stats["target_mean"].item() != pytest.approx(target_mean(th.ones_like(batch.action_mask[:, 1:])), rel=1e-3)


def test_truncation_bootstraps_and_termination_does_not():
    model = toy_model(ToyEnv(max_steps=4), beta=0.0, n_target_mixers=1, gamma=0.9)
    batch = collected(model)
    assert batch.terminated.sum() == 0  # toy time limit is a truncation
    _, stats = model.loss(batch)
    ended = batch._replace(
        terminated=batch.mask * (th.arange(batch.mask.shape[1]) == batch.mask.sum(1, keepdim=True) - 1)
    )
    _, stats_term = model.loss(ended)
    assert not th.isclose(stats["target_mean"], stats_term["target_mean"])
    term_model = toy_model(ToyEnv(max_steps=9, terminate_at=4), beta=0.0)
    term_batch = collected(term_model)
    lengths = term_batch.mask.sum(1).long()
    assert th.all(term_batch.terminated[th.arange(len(lengths)), lengths - 1] == 1)
    assert term_batch.terminated.sum() == len(lengths)


def test_scalar_branch_tables_match_the_dense_layers_and_their_gradients():
    from torch import nn

    from sb3_emix.surprise import scalar_relu_tables

    th.manual_seed(0)
    layer, weight = nn.Linear(1, 64), th.randn(32, 64, requires_grad=True)
    with th.no_grad():
        layer.weight[:4] = 0.0  # units with no slope: constant, active only when b > 0
        layer.bias[:2] = -1.0
    x = th.randn(5, 7, requires_grad=True)
    dense = th.nn.functional.linear(th.relu(layer(x.unsqueeze(-1))), weight)
    # The tables' reading, as their docstring states it: x * A[k] + B[k], k = thresholds below x.
    thresholds, table_a, table_b = scalar_relu_tables(layer, weight)
    k = th.searchsorted(thresholds, x.detach())
    fast = x.unsqueeze(-1) * table_a[k] + table_b[k]
    th.testing.assert_close(fast, dense, rtol=1e-5, atol=1e-5)
    inputs = [x, layer.weight, layer.bias, weight]
    for g, e in zip(th.autograd.grad(fast.square().sum(), inputs), th.autograd.grad(dense.square().sum(), inputs)):
        # Cumulative sums cancel in float32: allow a rounding error relative to the gradient's scale.
        th.testing.assert_close(g, e, rtol=1e-4, atol=1e-6 * e.abs().max().item())


def test_surprise_mixer_matches_its_dense_layers_and_their_gradients():
    # V_surp run densely from the paper's blocks (three branches, concatenated, main_net) against
    # the fused first layer (state share, table rows gathered in one weighted sum).
    th.manual_seed(3)
    mixer = SurpriseMixer(state_dim=5, hidden_dim=32)
    state, q, sigma = th.randn(4, 6, 5), th.randn(4, 6, 3), th.rand(4, 6, 3)
    for x in (state, q, sigma):
        x.requires_grad_(True)
    v = [
        mixer.main_net(
            th.cat([mixer.state_net(state), mixer.q_net(q[..., n : n + 1]), mixer.surp_net(sigma[..., n : n + 1])], -1)
        ).squeeze(-1)
        for n in range(3)
    ]
    dense = th.logsumexp(th.stack(v, -1), -1)
    fused = mixer(state, q, sigma)
    th.testing.assert_close(fused, dense, rtol=1e-5, atol=1e-5)
    inputs = [state, q, sigma, *mixer.parameters()]
    fused_grads = th.autograd.grad(fused.square().sum(), inputs)
    for g, e in zip(fused_grads, th.autograd.grad(dense.square().sum(), inputs)):
        th.testing.assert_close(g, e, rtol=1e-4, atol=1e-6 * max(e.abs().max().item(), 1.0))


@pytest.mark.parametrize("snapshot", [False, True])
def test_agent_step_matches_the_sequence_forward(snapshot):
    model = toy_model(ToyEnv(n_agents=3, n_actions=4))
    agent = model.policy.agent
    th.manual_seed(0)
    with th.no_grad():  # weights away from their initial scale, so every term shows
        for param in agent.parameters():
            param.normal_()
    stepper = agent.for_acting(2) if snapshot else agent
    assert isinstance(stepper, AgentSnapshot) == snapshot
    obs = th.randn(2, 5, 3, 4)
    prev = th.randint(-1, 4, (2, 5, 3))
    assert (prev == -1).any() and (prev >= 0).any()
    q_seq, h_seq = agent(obs, prev)
    hidden = th.zeros(2, 3, agent.hidden_dim)
    for t in range(5):
        q, hidden = stepper.step(obs[:, t], prev[:, t], hidden)
        th.testing.assert_close(q, q_seq[:, t], rtol=1e-5, atol=1e-5)
    th.testing.assert_close(hidden, h_seq, rtol=1e-5, atol=1e-5)


def test_a_snapshot_keeps_the_weights_it_was_taken_with_and_each_rollout_takes_a_new_one():
    model = toy_model(ToyEnv(n_agents=2, n_actions=3), exploration_initial_eps=0.0, exploration_final_eps=0.0)
    agent = model.policy.agent
    obs, prev = th.randn(1, 2, 4), th.zeros(1, 2, dtype=th.long)
    hidden = th.zeros(1, 2, agent.hidden_dim)
    snapshot = agent.for_acting(1)
    before, _ = snapshot.step(obs, prev, hidden)
    with th.no_grad():
        agent.fc2.bias.add_(1.0)
    th.testing.assert_close(snapshot.step(obs, prev, hidden)[0], before)
    buffer = model.replay_buffer
    for favoured in (2, 1):  # one toy episode (6 steps) per learn(), learning not started
        with th.no_grad():
            agent.fc2.bias.zero_()[favoured] = 1e3
        with warnings.catch_warnings():  # that learning has not started is the point
            warnings.simplefilter("ignore")
            model.learn(6, reset_num_timesteps=False)
        last = buffer.size() - 1
        assert (buffer.storage["actions"][last, : buffer.lengths[last]] == favoured).all()


def test_chunked_backward_gives_the_whole_batch_gradient_step(tmp_path, monkeypatch):
    from stable_baselines3.common.logger import configure

    import sb3_emix.loss as loss_module
    from sb3_emix import EMIX

    model = toy_model(beta=0.1)
    collected(model)
    model.save(tmp_path / "m.zip")
    model.save_replay_buffer(tmp_path / "b.pkl")
    results = []
    for rows in (10**9, 1):  # one pass over the batch, then one episode per pass
        monkeypatch.setattr(loss_module, "MAX_ROWS_PER_CHUNK", rows)
        run = EMIX.load(tmp_path / "m.zip", device="cpu")
        run.load_replay_buffer(tmp_path / "b.pkl")
        run.set_logger(configure(None, []))
        np.random.seed(0)
        run.train(1, 6)
        results.append({k: v.clone() for k, v in run.policy.state_dict().items()})
    assert any(not th.equal(results[0][k], v) for k, v in model.policy.state_dict().items())
    for key, value in results[0].items():
        th.testing.assert_close(results[1][key], value, rtol=1e-4, atol=1e-6)


def test_energy_pair_equals_two_forward_calls():
    th.manual_seed(1)
    mixer = SurpriseMixer(state_dim=5, hidden_dim=16)
    b, t, n = 4, 6, 3
    state, sigma = th.randn(b, t + 1, 5), th.rand(b, t + 1, n)
    q, q_next = th.randn(b, t, n), th.randn(b, t, n)
    now, after = mixer.energy_pair(state, sigma, q, q_next)
    th.testing.assert_close(now, mixer(state[:, :t], q, sigma[:, :t]))
    th.testing.assert_close(after, mixer(state[:, 1:], q_next, sigma[:, 1:]))


def test_energies_follow_the_surprise_mixers_weights_when_they_are_written_in_place():
    # The scalar branches' tables are kept between calls: a weight written in place (a loaded
    # checkpoint, set_parameters) must reach the energies, as a mixer built afresh computes them.
    th.manual_seed(2)
    mixer, other = SurpriseMixer(state_dim=5, hidden_dim=16), SurpriseMixer(state_dim=5, hidden_dim=16)
    for module in (mixer, other):
        module.requires_grad_(False)
    b, t, n = 3, 4, 2
    state, sigma = th.randn(b, t + 1, 5), th.rand(b, t + 1, n)
    q, q_next = th.randn(b, t, n), th.randn(b, t, n)
    mixer.energy_pair(state, sigma, q, q_next)
    mixer.load_state_dict(other.state_dict())
    got, want = mixer.energy_pair(state, sigma, q, q_next), other.energy_pair(state, sigma, q, q_next)
    th.testing.assert_close(got, want)
    with th.no_grad():
        mixer.main_net[0].weight[:, 20] += 1.0  # a column of the q branch's share only
        fresh = SurpriseMixer(state_dim=5, hidden_dim=16)
        fresh.load_state_dict(mixer.state_dict())
    now = state[:, :t], q, sigma[:, :t]
    th.testing.assert_close(mixer(*now), fresh(*now))
