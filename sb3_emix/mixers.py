"""Mixers: Q_tot from the agents' Q-values and the state (QMIX, VDN), and the registry by name.

The m target mixers are one mixer with ``n_heads=m``: each parameter has a leading head
dimension, so all targets are evaluated in one batched matrix product instead of a Python loop.
"""

from __future__ import annotations

import math

import torch as th
import torch.nn.functional as F
from torch import nn


class HeadLinear(nn.Module):
    """
    ``n_heads`` independent linear layers applied in one batched matmul.

    Initialised like ``nn.Linear`` (uniform in +-1/sqrt(in_features)).

    :param n_heads: number of independent layers
    :param in_features: input size
    :param out_features: output size
    """

    def __init__(self, n_heads: int, in_features: int, out_features: int) -> None:
        super().__init__()
        bound = 1.0 / math.sqrt(in_features)
        self.weight = nn.Parameter(th.empty(n_heads, in_features, out_features).uniform_(-bound, bound))
        self.bias = nn.Parameter(th.empty(n_heads, 1, out_features).uniform_(-bound, bound))

    def forward(self, x: th.Tensor) -> th.Tensor:
        """
        :param x: [n_heads or 1, M, in_features]
        :return: [n_heads, M, out_features]
        """
        return th.baddbmm(self.bias, x.expand(self.weight.shape[0], -1, -1), self.weight)


class Mixer(nn.Module):
    """
    Base class of the mixers: ``n_heads`` independent mixers of the agents' Q-values, evaluated
    together. The online mixer has one head, the target mixers ``n_target_mixers``.

    A new mixer is a subclass (constructed as ``cls(n_agents, state_dim, n_heads, **mixer_kwargs)``)
    plus one line in :data:`MIXERS`, or passed as ``policy_kwargs=dict(mixer_class=...)``.

    :param n_agents: number of agents N
    :param state_dim: state size S
    :param n_heads: number of independent mixers held
    """

    def __init__(self, n_agents: int, state_dim: int, n_heads: int = 1) -> None:
        super().__init__()
        self.n_agents, self.state_dim, self.n_heads = n_agents, state_dim, n_heads

    def forward(self, q: th.Tensor, state: th.Tensor) -> th.Tensor:
        """
        :param q: [..., N] chosen agent Q-values, or [n_heads, ..., N] one set per head
        :param state: [..., S] global states
        :return: [n_heads, ...] Q_tot of each head
        """
        raise NotImplementedError

    def copy_head_from(self, source: Mixer, head: int) -> None:
        """
        Copy the single-head mixer ``source`` into head ``head`` of this one. The default copies
        each parameter's slice ``[head]``, which fits mixers whose parameters all have a leading
        head dimension (as :class:`HeadLinear`'s).

        :param source: a mixer of the same class with ``n_heads == 1``
        :param head: which head to overwrite
        """
        with th.no_grad():
            for target_param, param in zip(self.parameters(), source.parameters()):
                target_param[head].copy_(param[0])


class QMixer(Mixer):
    """
    QMIX's monotonic mixer: ``Q_tot = ELU(q @ |W1(s)| + b1(s)) @ |W2(s)| + V(s)``.

    Hypernetworks (hidden ``hypernet_dim``) map the state to the weights. With ``n_heads > 1``
    this holds that many independent mixers (the target mixers), evaluated together.

    :param n_agents: number of agents N
    :param state_dim: state size S
    :param n_heads: number of independent mixers held
    :param embed_dim: mixing embedding size
    :param hypernet_dim: hypernetwork hidden size
    """

    def __init__(
        self, n_agents: int, state_dim: int, n_heads: int = 1, embed_dim: int = 32, hypernet_dim: int = 64
    ) -> None:
        super().__init__(n_agents, state_dim, n_heads)
        self.embed_dim = embed_dim
        self.hyper_w1 = nn.ModuleList(
            [HeadLinear(n_heads, state_dim, hypernet_dim), HeadLinear(n_heads, hypernet_dim, n_agents * embed_dim)]
        )
        self.hyper_w2 = nn.ModuleList(
            [HeadLinear(n_heads, state_dim, hypernet_dim), HeadLinear(n_heads, hypernet_dim, embed_dim)]
        )
        self.hyper_b1 = HeadLinear(n_heads, state_dim, embed_dim)
        self.value = nn.ModuleList([HeadLinear(n_heads, state_dim, embed_dim), HeadLinear(n_heads, embed_dim, 1)])

    @staticmethod
    def _mlp(layers: nn.ModuleList, x: th.Tensor) -> th.Tensor:
        return layers[1](F.relu(layers[0](x)))

    def forward(self, q: th.Tensor, state: th.Tensor) -> th.Tensor:
        """
        :param q: [..., N] chosen agent Q-values, or [n_heads, ..., N] one set per head
        :param state: [..., S] global states
        :return: [n_heads, ...] Q_tot of each head
        """
        lead = state.shape[:-1]
        s = state.reshape(1, -1, state.shape[-1])  # [1, M, S]
        m = s.shape[1]
        w1 = self._mlp(self.hyper_w1, s).abs().reshape(self.n_heads, m, self.n_agents, self.embed_dim)
        w2 = self._mlp(self.hyper_w2, s).abs()  # [n_heads, M, embed]
        b1 = self.hyper_b1(s)  # [n_heads, M, embed]
        v = self._mlp(self.value, s).reshape(self.n_heads, m)
        q = q.reshape(-1, m, self.n_agents, 1)  # [n_heads or 1, M, N, 1]
        # Products summed over the agents, not bmm: faster for many tiny [1, N] x [N, embed] products.
        hidden = F.elu((q * w1).sum(-2) + b1)
        q_tot = (hidden * w2).sum(-1) + v
        return q_tot.reshape(self.n_heads, *lead)


class VDNMixer(Mixer):
    """
    VDN: Q_tot is the sum of the agents' Q-values. It has no parameters, so its heads are all
    the same function (a Maxmin over VDN targets is VDN itself; the policy refuses ``m > 1``).

    :param n_agents: number of agents N
    :param state_dim: state size S (unused)
    :param n_heads: number of heads
    """

    def forward(self, q: th.Tensor, state: th.Tensor) -> th.Tensor:
        """
        :param q: [..., N] or [n_heads, ..., N] agent Q-values
        :param state: [..., S] global states (unused)
        :return: [n_heads, ...] Q_tot of each head
        """
        q_tot = q.sum(-1)
        return q_tot.expand(self.n_heads, *state.shape[:-1]) if q_tot.dim() < state.dim() else q_tot


# Mixers selectable by name (``EMIX(mixer=...)``, the CLI's ``--mixer``).
MIXERS: dict[str, type[Mixer]] = {"qmix": QMixer, "vdn": VDNMixer}
