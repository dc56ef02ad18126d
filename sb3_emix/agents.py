"""The agent network shared by all agents, and its numpy copy for acting."""

from __future__ import annotations

import numpy as np
import torch as th
import torch.nn.functional as F
from torch import nn

# RNNAgent.for_acting acts in numpy up to this many agents in all (env copies x agents). Above it,
# numpy's OpenBLAS takes a second thread for the GRU's products (unless OMP_NUM_THREADS or
# OPENBLAS_NUM_THREADS says otherwise), which would compete with the learner process for a core.
NUMPY_STEP_MAX_ROWS = 24


class RNNAgent(nn.Module):
    """
    The agent network shared by all agents: Linear -> ReLU -> GRU -> Linear.

    Its input is the agent's observation, its previous action one-hot (zeros at the first
    step) and its agent-id one-hot.

    :param obs_dim: observation size O
    :param n_actions: number of actions A
    :param n_agents: number of agents N
    :param hidden_dim: GRU hidden size
    """

    def __init__(self, obs_dim: int, n_actions: int, n_agents: int, hidden_dim: int = 64) -> None:
        super().__init__()
        self.n_actions, self.n_agents, self.hidden_dim = n_actions, n_agents, hidden_dim
        self.fc1 = nn.Linear(obs_dim + n_actions + n_agents, hidden_dim)
        self.rnn = nn.GRU(hidden_dim, hidden_dim, batch_first=True)
        self.fc2 = nn.Linear(hidden_dim, n_actions)

    def _embed(self, obs: th.Tensor, prev_actions: th.Tensor) -> th.Tensor:
        """
        ``ReLU(fc1(cat[obs, one_hot(prev_action), one_hot(agent_id)]))`` without building the
        one-hots: the product with a one-hot is a column of fc1's weight, so the action and id
        parts are looked up (the "no previous action" index has a zero column).

        :param obs: [..., N, O] observations
        :param prev_actions: [..., N] previous actions, -1 where there is none (episode start)
        :return: [..., N, H]
        """
        o, a = obs.shape[-1], self.n_actions
        weight = self.fc1.weight  # [H, O + A + N]
        # [A + 1, H], row 0 = no action; contiguous, as lookups in the transposed view are slow.
        action_columns = F.pad(weight[:, o : o + a], (1, 0)).t().contiguous()
        x = F.linear(obs, weight[:, :o], self.fc1.bias) + F.embedding(prev_actions + 1, action_columns)
        return F.relu(x + weight[:, o + a :].t())  # agent-id column n for agent n

    def forward(
        self, obs: th.Tensor, prev_actions: th.Tensor, hidden: th.Tensor | None = None
    ) -> tuple[th.Tensor, th.Tensor]:
        """
        Run whole sequences (one GRU call, no Python loop over time).

        :param obs: [B, T, N, O] observations
        :param prev_actions: [B, T, N] previous actions (-1 at an episode start)
        :param hidden: [B, N, H] hidden state before the first step, or ``None`` for zeros
        :return: Q-values [B, T, N, A] and the hidden state after the last step [B, N, H]
        """
        b, t, n, _ = obs.shape
        x = self._embed(obs, prev_actions).transpose(1, 2).reshape(b * n, t, self.hidden_dim)
        h0 = None if hidden is None else hidden.reshape(1, b * n, self.hidden_dim).contiguous()
        out, h = self.rnn(x, h0)
        q = self.fc2(out).reshape(b, n, t, self.n_actions).transpose(1, 2)
        return q, h.reshape(b, n, self.hidden_dim)

    def step(self, obs: th.Tensor, prev_actions: th.Tensor, hidden: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """
        One time step for acting (a GRU cell call is cheaper than a length-1 sequence).

        :param obs: [E, N, O] observations
        :param prev_actions: [E, N] previous actions (-1 at an episode start)
        :param hidden: [E, N, H] hidden state
        :return: Q-values [E, N, A] and the new hidden state [E, N, H]
        """
        e, n, _ = obs.shape
        rnn = self.rnn
        x = self._embed(obs, prev_actions).reshape(e * n, self.hidden_dim)
        h = th.gru_cell(
            x,
            hidden.reshape(e * n, self.hidden_dim),
            rnn.weight_ih_l0,
            rnn.weight_hh_l0,
            rnn.bias_ih_l0,
            rnn.bias_hh_l0,
        )
        return self.fc2(h).reshape(e, n, self.n_actions), h.reshape(e, n, self.hidden_dim)

    def for_acting(self, n_envs: int) -> RNNAgent | AgentSnapshot:
        """
        What to act with for a while in which the weights do not change (one rollout, one
        ``predict`` call): an :class:`AgentSnapshot` on the CPU for up to
        ``NUMPY_STEP_MAX_ROWS`` agents in all, else the agent itself.

        :param n_envs: env copies acted for at each step
        :return: an object whose ``step`` is :meth:`step`'s
        """
        if self.fc1.weight.device.type == "cpu" and n_envs * self.n_agents <= NUMPY_STEP_MAX_ROWS:
            return AgentSnapshot(self)
        return self


class AgentSnapshot:
    """
    :meth:`RNNAgent.step` in numpy, on a copy of the agent's weights taken at construction.

    For a few agents, torch's per-op overhead is most of an acting step; numpy has less. It
    computes nn.GRU's equations (gates r, z, n); the Q-values agree with the torch step to
    float32 rounding.

    :param agent: the agent whose weights it copies (on the CPU)
    """

    def __init__(self, agent: RNNAgent) -> None:
        def array(param: th.Tensor) -> np.ndarray:
            return param.detach().numpy()

        weight, bias, rnn = array(agent.fc1.weight), array(agent.fc1.bias), agent.rnn
        o, a = weight.shape[1] - agent.n_actions - agent.n_agents, agent.n_actions
        self.obs_weight = np.ascontiguousarray(weight[:, :o].T)  # [O, H]
        # Row 0: no previous action (an episode start); row a + 1: action a's column of fc1.
        self.action_rows = np.vstack([np.zeros_like(bias), weight[:, o : o + a].T])
        self.agent_rows = weight[:, o + a :].T + bias  # [N, H], fc1's bias included
        self.input_weight = np.ascontiguousarray(array(rnn.weight_ih_l0).T)  # [H, 3H]
        self.hidden_weight = np.ascontiguousarray(array(rnn.weight_hh_l0).T)
        self.input_bias, self.hidden_bias = array(rnn.bias_ih_l0).copy(), array(rnn.bias_hh_l0).copy()
        self.q_weight, self.q_bias = np.ascontiguousarray(array(agent.fc2.weight).T), array(agent.fc2.bias).copy()

    def step(self, obs: th.Tensor, prev_actions: th.Tensor, hidden: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """
        One time step, as :meth:`RNNAgent.step`.

        :param obs: [E, N, O] observations (CPU)
        :param prev_actions: [E, N] previous actions (-1 at an episode start)
        :param hidden: [E, N, H] hidden state
        :return: Q-values [E, N, A] and the new hidden state [E, N, H]
        """
        e, n, o = obs.shape
        size = self.hidden_weight.shape[0]
        x = obs.numpy().reshape(e * n, o).astype(self.obs_weight.dtype, copy=False) @ self.obs_weight
        x += np.tile(self.agent_rows, (e, 1))
        x += self.action_rows[prev_actions.numpy().reshape(e * n) + 1]
        np.maximum(x, 0.0, out=x)
        h = hidden.numpy().reshape(e * n, size)
        gates_x = x @ self.input_weight
        gates_x += self.input_bias
        gates_h = h @ self.hidden_weight
        gates_h += self.hidden_bias
        reset_update = gates_x[:, : 2 * size] + gates_h[:, : 2 * size]
        reset_update = 1.0 / (1.0 + np.exp(-reset_update))
        new = np.tanh(gates_x[:, 2 * size :] + reset_update[:, :size] * gates_h[:, 2 * size :])
        h = new + reset_update[:, size:] * (h - new)
        q = h @ self.q_weight
        q += self.q_bias
        return th.from_numpy(q.reshape(e, n, -1)), th.from_numpy(h.reshape(e, n, size))
