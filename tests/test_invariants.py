"""Invariants of training that the loss tests cannot see: target copies, recurrent resets, clipping.

Each is checked through ``learn()`` (or the gradient step ``learn()`` takes), so a break in the
rollout or in the target update shows here even when the loss is right.
"""

from __future__ import annotations

import numpy as np
import torch as th
from conftest import toy_model, train_on
from toy_env import ToyEnv


def test_after_each_target_update_the_targets_hold_the_agent_and_the_latest_mixer_snapshots():
    model = toy_model(n_target_mixers=3, target_update_interval=3)
    policy, update = model.policy, model.policy.update_targets
    snapshots: list[dict[str, th.Tensor]] = []
    checks = []

    writers: dict[int, int] = {}  # head -> the update whose snapshot it holds

    def checked_update(mixer_heads, n_updates) -> None:
        heads = list(mixer_heads)
        update(heads, n_updates)
        assert n_updates == model._n_updates + 1  # counted in gradient steps, this one included
        snapshots.append({k: v.clone() for k, v in policy.mixer.state_dict().items()})
        writers.update({head: len(snapshots) - 1 for head in heads})
        for key, value in policy.agent.state_dict().items():
            assert th.equal(policy.agent_target.state_dict()[key], value), key
        # Every head holds the snapshot of the last update that wrote it.
        for head, writer in writers.items():
            for key, value in policy.mixer_targets.state_dict().items():
                assert th.equal(value[head], snapshots[writer][key][0]), (head, key)
        checks.append(heads)

    policy.update_targets = checked_update
    model.learn(300)  # 50 episodes, one gradient step each once 4 are stored: 15 target updates
    assert model._n_updates == 47
    assert len(checks) == 15 and checks[:5] == [[0, 1, 2], [1], [2], [0], [1]]
    assert policy.target_snapshot_steps.tolist() == [39, 42, 45]
    # The online networks moved, so equality above is not the trivial one of untrained copies.
    first = snapshots[0]
    assert any(not th.equal(first[k], v) for k, v in policy.mixer.state_dict().items())


def test_every_collected_episode_starts_from_a_zero_hidden_state_and_no_previous_action():
    model = toy_model(ToyEnv(max_steps=7, random_length=True), n_envs=3)
    policy, act = model.policy, model.policy.act
    seen = {"starts": 0, "middles": 0}

    def checked_act(obs, action_mask, hidden, prev_actions, epsilon=0.0, agent=None, rng=None):
        starts = th.as_tensor(np.asarray(model._last_episode_starts, dtype=bool))
        assert (hidden[starts] == 0).all() and (prev_actions[starts] == -1).all()
        # Mid-episode the agent carries its state: a previous action and a non-zero hidden state.
        assert (prev_actions[~starts] >= 0).all() and (hidden[~starts].abs().sum((-1, -2)) > 0).all()
        seen["starts"] += int(starts.sum())
        seen["middles"] += int((~starts).sum())
        return act(obs, action_mask, hidden, prev_actions, epsilon, agent, rng)

    policy.act = checked_act
    model.learn(240)
    ends = model.replay_buffer.lengths[: model.replay_buffer.size()]
    assert len(set(ends.tolist())) > 2  # the copies' episodes ended at different steps
    assert seen["starts"] >= model._episode_num and seen["middles"] > seen["starts"]


def test_a_step_whose_gradient_exceeds_max_grad_norm_moves_by_the_clipped_gradient():
    model = toy_model(max_grad_norm=1e-3, policy_kwargs=dict(optimizer_class=th.optim.SGD), learning_rate=0.1)
    model.learn(60)
    policy = model.policy
    batch = model.replay_buffer.sample(4)
    before = [p.detach().clone() for p in policy.online_parameters]
    policy.optimizer.zero_grad(set_to_none=True)
    loss, _ = model.loss(batch)
    grads = th.autograd.grad(loss, policy.online_parameters, allow_unused=True)
    grads = [th.zeros_like(p) if g is None else g for g, p in zip(grads, policy.online_parameters)]
    norm = th.sqrt(sum((g**2).sum() for g in grads))
    assert norm > 10 * model.max_grad_norm
    train_on(model, batch)
    scale = model.max_grad_norm / (norm + 1e-6)  # torch's clip_grad_norm_ divides by norm + 1e-6
    for p, b, g in zip(policy.online_parameters, before, grads):
        th.testing.assert_close(p.detach(), b - 0.1 * scale * g, rtol=1e-5, atol=1e-8)
