"""EMIX's whole loss against an independent reference, for every reading of the surprise term.

The reference is written from ``shared/design/ALGORITHM.md`` with plain loops over episodes,
steps and agents, the GRU and the mixers spelled out from their weights. It shares no code with
``EMIX.loss``: a sign, an index, a mask or a detach that differs shows up in the loss or in the
gradients. ``tests/breaks.py`` applies deliberate breaks to ``_loss`` and checks this file fails.
"""

from __future__ import annotations

import math

import pytest
import torch as th
from conftest import toy_model
from toy_env import ToyEnv

from sb3_emix.buffers import EpisodeBatch
from sb3_emix.surprise import SURPRISE_UPDATES

B, T, N = 5, 6, 3
LENGTHS = [6, 4, 6, 2, 5]
TERMINAL = {1: 3, 3: 1}  # episode -> its terminal step; the others end by a time limit (truncation)
BETA, GAMMA = 0.5, 0.9


def synthetic_batch(obs_dim: int, state_dim: int, n_actions: int) -> EpisodeBatch:
    """Episodes of several lengths with padding, terminals, truncations and agents that leave."""
    g = th.Generator().manual_seed(0)
    mask = th.zeros(B, T, dtype=th.float64)
    terminated = th.zeros(B, T, dtype=th.float64)
    alive = th.ones(B, T + 1, N, dtype=th.bool)
    for b, length in enumerate(LENGTHS):
        mask[b, :length] = 1.0
    for b, step in TERMINAL.items():
        terminated[b, step] = 1.0
        alive[b, step + 1 :] = False  # nobody is left after a true terminal
    alive[0, 3:, 2] = False  # agent 2 leaves episode 0 after step 2
    alive[4, 2, 0] = False  # agent 0 is absent at one step of episode 4
    action_mask = th.rand(B, T + 1, N, n_actions, generator=g) < 0.6
    action_mask[..., 0] = True
    return EpisodeBatch(
        obs=th.randn(B, T + 1, N, obs_dim, generator=g, dtype=th.float64) * th.rand(B, T + 1, N, 1, generator=g),
        state=th.randn(B, T + 1, state_dim, generator=g, dtype=th.float64),
        actions=th.randint(0, n_actions, (B, T, N), generator=g),
        rewards=th.randn(B, T, generator=g, dtype=th.float64) + 20.0 * (1 - mask),  # padding holds garbage
        terminated=terminated,
        mask=mask,
        action_mask=action_mask,
        alive=alive,
    )


def model_for(surprise_update: str, n_target_mixers: int):
    """A float64 EMIX whose target networks all differ from the online ones."""
    model = toy_model(
        ToyEnv(n_agents=N, obs_dim=4, n_actions=3),
        beta=BETA,
        gamma=GAMMA,
        n_target_mixers=n_target_mixers,
        surprise_update=surprise_update,
        policy_kwargs=dict(surprise_hidden_dim=16, agent_hidden_dim=8, mixer_embed_dim=6, hypernet_dim=10),
    )
    policy = model.policy.double()
    th.manual_seed(1)
    with th.no_grad():
        for module in (policy.agent_target, policy.mixer_targets):
            for p in module.parameters():
                p.add_(0.3 * th.randn_like(p))
        # Untrained, both agents prefer action 0 everywhere; tilted, the target agent often prefers
        # another, so a' picked by the wrong agent changes the loss.
        policy.agent_target.fc2.bias.add_(th.tensor([-0.3, 0.0, 0.3], dtype=th.float64))
        # Spread V_surp so its logsumexp is far from a constant and the energy term matters.
        policy.surprise_mixer.main_net[2].weight.mul_(8.0)
    return model


def reference_loss(model, batch: EpisodeBatch) -> th.Tensor:
    """The loss of ALGORITHM.md for ``model.policy.surprise_update``, one scalar at a time."""
    policy = model.policy
    reading = policy.surprise_update
    agent, n_actions = policy.agent, policy.n_actions

    def unroll(net) -> list:
        """q[b][t][n]: the vector of Q-values, the GRU written out from its weights."""
        w_ih, w_hh, b_ih, b_hh = net.rnn.weight_ih_l0, net.rnn.weight_hh_l0, net.rnn.bias_ih_l0, net.rnn.bias_hh_l0
        hidden = net.hidden_dim
        out = []
        for b in range(B):
            per_step = [[None] * N for _ in range(T + 1)]
            for n in range(N):
                h = th.zeros(hidden, dtype=th.float64)
                for t in range(T + 1):
                    prev = th.zeros(n_actions, dtype=th.float64)
                    if t > 0:
                        prev[batch.actions[b, t - 1, n]] = 1.0
                    agent_id = th.zeros(N, dtype=th.float64)
                    agent_id[n] = 1.0
                    x = th.relu(net.fc1(th.cat([batch.obs[b, t, n], prev, agent_id])))
                    gi, gh = w_ih @ x + b_ih, w_hh @ h + b_hh
                    r = th.sigmoid(gi[:hidden] + gh[:hidden])
                    z = th.sigmoid(gi[hidden : 2 * hidden] + gh[hidden : 2 * hidden])
                    c = th.tanh(gi[2 * hidden :] + r * gh[2 * hidden :])
                    h = (1 - z) * c + z * h
                    per_step[t][n] = net.fc2(h)
            out.append(per_step)
        return out

    def mix(mixer, head: int, qs: list, s: th.Tensor) -> th.Tensor:
        if policy.mixer_kind == "vdn":
            return sum(qs)

        def lin(layer, x):
            return x @ layer.weight[head] + layer.bias[head, 0]

        w1 = lin(mixer.hyper_w1[1], th.relu(lin(mixer.hyper_w1[0], s))).abs().reshape(N, -1)
        w2 = lin(mixer.hyper_w2[1], th.relu(lin(mixer.hyper_w2[0], s))).abs()
        b1 = lin(mixer.hyper_b1, s)
        v = lin(mixer.value[1], th.relu(lin(mixer.value[0], s)))[0]
        q_vec = th.stack(qs)
        hidden = th.nn.functional.elu(q_vec @ w1 + b1)
        return (hidden * w2).sum() + v

    def sigma_of(obs: th.Tensor) -> th.Tensor:
        """Std (correction 0) over one agent's observation features."""
        return ((obs - obs.mean()) ** 2).mean().sqrt()

    def energy(net, s: th.Tensor, qs: list, sigmas: list) -> th.Tensor:
        """log sum_n exp V_n over all N agents (departed ones too), V from the dense layers."""
        terms = []
        for n in range(N):
            features = th.cat(
                [
                    th.relu(net.state_net[0](s)),
                    th.relu(net.q_net[0](qs[n].reshape(1))),
                    th.relu(net.surp_net[0](sigmas[n].reshape(1))),
                ]
            )
            terms.append(net.main_net[2](th.relu(net.main_net[0](features)))[0])
        return th.log(sum(th.exp(v) for v in terms))

    q_online, q_target = unroll(agent), unroll(policy.agent_target)
    steps = [(b, t) for b in range(B) for t in range(T) if batch.mask[b, t] != 0]
    taken, taken_target, chosen_next = {}, {}, {}
    for b, t in steps:
        taken[b, t] = [q_online[b][t][n][batch.actions[b, t, n]] for n in range(N)]
        taken_target[b, t] = [q_target[b][t][n][batch.actions[b, t, n]].detach() for n in range(N)]
        chosen = []
        for n in range(N):
            scores = [float(q_online[b][t + 1][n][a].detach()) for a in range(n_actions)]
            best = max((a for a in range(n_actions) if batch.action_mask[b, t + 1, n, a]), key=lambda a: scores[a])
            chosen.append(q_target[b][t + 1][n][best].detach())
        chosen_next[b, t] = chosen

    def identity(x: th.Tensor) -> th.Tensor:
        return x

    standard_state = standard_q = standard_sigma = identity
    if reading == "scaled":
        # A fresh model: its statistics are this batch's, over real steps (and every agent).
        def standardiser(samples: list[th.Tensor]):
            stacked = th.stack([x.detach() for x in samples])
            mean = stacked.mean(0)
            var = ((stacked - mean) ** 2).mean(0)
            return lambda x: th.clamp((x - mean) / th.sqrt(var + 1e-8), -10.0, 10.0)

        agent_steps = [(b, t, n) for b, t in steps for n in range(N)]
        standard_state = standardiser([batch.state[b, t] for b, t in steps])
        standard_q = standardiser([taken_target[b, t][n] for b, t, n in agent_steps])
        standard_sigma = standardiser([sigma_of(batch.obs[b, t, n]) for b, t, n in agent_steps])

    # E from one network, the target agent, at both steps; none at a true terminal.
    non_terminal = [(b, t) for b, t in steps if batch.terminated[b, t] == 0]
    energies = {}
    for b, t in non_terminal:
        lse = []
        for u, qs in ((t, taken_target[b, t]), (t + 1, chosen_next[b, t])):
            sigmas = [standard_sigma(sigma_of(batch.obs[b, u, n])) for n in range(N)]
            s = standard_state(batch.state[b, u])
            lse.append(energy(policy.surprise_mixer, s, [standard_q(x) for x in qs], sigmas))
        energies[b, t] = (lse[1] - lse[0]).detach()
    if reading == "scaled":
        rho_r = math.sqrt(sum(float(batch.rewards[b, t]) ** 2 for b, t in steps) / len(steps))
        mu_e = sum(float(e) for e in energies.values()) / len(energies)
        sigma_e = max(math.sqrt(sum((float(e) - mu_e) ** 2 for e in energies.values()) / len(energies)), 1e-6)

    total = th.zeros((), dtype=th.float64)
    for b, t in steps:
        s, s_next = batch.state[b, t], batch.state[b, t + 1]
        q_tot = mix(policy.mixer, 0, taken[b, t], s)
        q_tot_next = min(mix(policy.mixer_targets, i, chosen_next[b, t], s_next) for i in range(policy.n_target_mixers))
        alive_next = 1.0 - float(batch.terminated[b, t])
        y = batch.rewards[b, t] + GAMMA * alive_next * q_tot_next
        if (b, t) not in energies:
            pass
        elif reading == "frozen":
            y = y + BETA * energies[b, t]
        else:
            y = y + BETA * rho_r * min(max((float(energies[b, t]) - mu_e) / sigma_e, -3.0), 3.0)
        total = total + (q_tot - y.detach()) ** 2
    return total / len(steps)


def trainable(model) -> dict[str, list[th.nn.Parameter]]:
    policy = model.policy
    return {"agent": list(policy.agent.parameters()), "mixer": list(policy.mixer.parameters())}


@pytest.mark.parametrize("n_target_mixers", [1, 2, 3])
@pytest.mark.parametrize("surprise_update", SURPRISE_UPDATES)
def test_loss_and_gradients_equal_the_reference(surprise_update, n_target_mixers):
    model = model_for(surprise_update, n_target_mixers)
    policy = model.policy
    batch = synthetic_batch(policy.obs_dim, policy.state_dim, policy.n_actions)
    expected = reference_loss(model, batch)
    loss, stats = model.loss(batch)
    assert math.isfinite(expected.item()) and expected.item() > 0
    th.testing.assert_close(loss, expected, rtol=1e-7, atol=1e-7)
    assert not any(p.requires_grad for p in policy.surprise_mixer.parameters())
    for name, params in trainable(model).items():
        grads = th.autograd.grad(loss, params, retain_graph=True, allow_unused=True)
        expected_grads = th.autograd.grad(expected, params, retain_graph=True, allow_unused=True)
        for g, e in zip(grads, expected_grads):
            g = th.zeros_like(e) if g is None else g
            e = th.zeros_like(g) if e is None else e
            th.testing.assert_close(g, e, rtol=1e-5, atol=1e-7, msg=f"{surprise_update}: {name} gradient")
    assert set(stats) >= {"energy_ratio", "surprise_abs", "reward_abs"}


def test_the_reference_batch_has_online_and_target_agents_disagree_on_the_next_action():
    # Otherwise a double-Q break (a' from the target agent) would leave the loss unchanged.
    policy = model_for("scaled", 2).policy
    batch = synthetic_batch(policy.obs_dim, policy.state_dim, policy.n_actions)
    prev = th.cat([th.full_like(batch.actions[:, :1], -1), batch.actions], 1)
    with th.no_grad():
        online, _ = policy.agent(batch.obs, prev)
        target, _ = policy.agent_target(batch.obs, prev)
    mask = ~batch.action_mask[:, 1:]
    disagree = online[:, 1:].masked_fill(mask, -th.inf).argmax(-1) != target[:, 1:].masked_fill(mask, -th.inf).argmax(
        -1
    )
    real = batch.mask.bool().unsqueeze(-1).expand_as(disagree)
    assert 0.2 < disagree[real].float().mean() < 0.8


@pytest.mark.parametrize("surprise_update", SURPRISE_UPDATES)
def test_changing_only_the_alive_flags_leaves_the_energy_and_the_loss_unchanged(surprise_update):
    # The energy sums over all N agents, as the paper does: a death changes no input, so no term.
    batch = None
    results = []
    for alive in ("as given", "all present"):
        model = model_for(surprise_update, 2)
        policy = model.policy
        batch = synthetic_batch(policy.obs_dim, policy.state_dim, policy.n_actions)
        if alive == "all present":
            batch = batch._replace(alive=th.ones_like(batch.alive))
        loss, stats = model.loss(batch)
        results.append((loss.detach(), stats["energy_ratio"], policy.surprise_scale))
    (loss_a, energy_a, scale_a), (loss_b, energy_b, scale_b) = results
    assert not th.equal(synthetic_batch(4, 8, 3).alive, th.ones_like(batch.alive))  # the flags did change
    th.testing.assert_close(loss_a, loss_b, rtol=0, atol=0)
    th.testing.assert_close(energy_a, energy_b, rtol=0, atol=0)
    if scale_a is not None:
        for (name, a), b in zip(scale_a.named_buffers(), scale_b.buffers()):
            assert th.equal(a, b), name


@pytest.mark.parametrize("surprise_update", SURPRISE_UPDATES)
def test_the_surprise_mixer_keeps_its_weights_and_is_its_own_target(surprise_update):
    model = toy_model(beta=0.1, surprise_update=surprise_update, target_update_interval=2)
    initial = {k: v.clone() for k, v in model.policy.surprise_mixer.state_dict().items()}
    model.learn(200)
    assert model._n_updates > 0
    for key, value in model.policy.surprise_mixer.state_dict().items():
        assert th.equal(value, initial[key]), key
    assert not any(p is q for p in model.policy.surprise_mixer.parameters() for q in model.policy.online_parameters)
    assert not any(p is q for p in model.policy.surprise_mixer.parameters() for g in
                   model.policy.optimizer.param_groups for q in g["params"])  # fmt: skip


def test_surprise_to_reward_scale_is_logged():
    from stable_baselines3.common.logger import configure

    model = toy_model(beta=0.1)
    model.set_logger(configure(None, []))
    model.learn(150)
    values = model.logger.name_to_value
    assert values["train/surprise_to_reward"] > 0
    assert "train/energy_ratio" in values
    assert "train/reward_abs" not in values and "train/surprise_abs" in values
