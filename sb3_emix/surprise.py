"""EMIX's surprise term: the readings, the surprise mixer V_surp and the ``scaled`` reading's statistics.

See ``docs/algorithm.md`` ("Readings of the surprise term") for the equations.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import torch as th
import torch.nn.functional as F
from torch import nn

from sb3_emix.buffers import EpisodeBatch

# Readings of the paper's surprise term, the default last. In both, the surprise mixer keeps its
# initial weights, as in the paper's Algorithm 1.
SURPRISE_UPDATES = ("frozen", "scaled")


def scalar_relu_tables(layer: nn.Linear, weight: th.Tensor) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
    """
    Tables that evaluate ``F.linear(F.relu(layer(x[..., None])), weight)`` for scalar x in O(H).

    Unit j contributes ``weight[:, j] * (w_j x + b_j)`` exactly when ``w_j x + b_j > 0``, i.e. on
    one side of its threshold ``-b_j / w_j``. With the units sorted by threshold, the active set
    for any x is a prefix (w_j > 0) or a suffix (w_j < 0) of that order, so the result is
    ``x * A[k] + B[k]`` with cumulative-sum tables A, B and k the number of thresholds below x.
    This is the same function with the same gradients (almost everywhere, like ReLU itself),
    without an [M, H] x [H, H] product.

    :param layer: the ``Linear(1, H)`` before the ReLU
    :param weight: [O, H] the weight applied after the ReLU
    :return: the sorted thresholds [H] and the tables A and B, each [H + 1, O]
    """
    w, b = layer.weight[:, 0], layer.bias  # [H]
    sign = th.sign(w)
    threshold = th.where(w == 0, th.full_like(w, math.inf), -b / w.where(w != 0, th.ones_like(w)))
    order = th.argsort(threshold.detach())
    slope, intercept = weight * w, weight * b  # [O, H]: unit j contributes slope_j x + intercept_j
    # Units with w < 0 are active below their threshold, those with w = 0 always (if b > 0).
    always = ((sign < 0) | ((sign == 0) & (b > 0))).to(weight.dtype)
    steps = sign[order]
    zero = weight.new_zeros(weight.shape[0], 1)

    def table(unit: th.Tensor) -> th.Tensor:
        # Summed along the last dimension, as the weight is stored (faster than along rows), then
        # transposed once for the row lookups of SurpriseMixer._pre_activation.
        prefix = th.cumsum(unit.index_select(1, order) * steps, 1)
        return ((unit * always).sum(1, keepdim=True) + th.cat([zero, prefix], 1)).t().contiguous()

    table_a, table_b = table(slope), table(intercept)  # [H+1, O]
    return threshold.detach()[order].contiguous(), table_a, table_b


class SurpriseMixer(nn.Module):
    """
    EMIX's surprise value function V_surp, evaluated per agent with shared weights.

    Three branches (state, the agent's chosen Q-value, the agent's observation std), each
    Linear -> ReLU to ``hidden_dim``, concatenated into Linear -> ReLU -> Linear(1). The energy
    is the log-sum-exp of V over all N agents, as the paper sums it: a departed agent enters with
    the inputs the batch holds for it (PyMARL's convention), so a death removes no term.

    :param state_dim: state size S
    :param hidden_dim: width of every layer (256 in the paper)
    """

    def __init__(self, state_dim: int, hidden_dim: int = 256) -> None:
        super().__init__()
        # The paper's four blocks, so the weights read like its appendix; forward() applies
        # q_net, surp_net and main_net[0] in a fused form (_pre_activation).
        self.state_net = nn.Sequential(nn.Linear(state_dim, hidden_dim), nn.ReLU())
        self.q_net = nn.Sequential(nn.Linear(1, hidden_dim), nn.ReLU())
        self.surp_net = nn.Sequential(nn.Linear(1, hidden_dim), nn.ReLU())
        self.main_net = nn.Sequential(nn.Linear(3 * hidden_dim, hidden_dim), nn.ReLU(), nn.Linear(hidden_dim, 1))
        # The scalar branches' tables (see _tables), with the weights they were built from.
        self._table_cache: tuple[tuple[th.Tensor, ...], Any] | None = None

    def __getstate__(self) -> dict[str, Any]:
        # The tables are rebuilt from the weights wherever the module is unpickled (the learner process).
        return {**self.__dict__, "_table_cache": None}

    # main_net's first layer on cat([s, q, sigma]) is a sum of three products with slices of its
    # weight: the state's is computed once per step, the scalar branches' in O(H) (scalar_relu_tables).
    def _tables(self) -> tuple[Any, Any]:
        """
        The tables of the sigma and q branches (:func:`scalar_relu_tables`). Built once and kept
        while the weights they come from are unchanged (they are never trained), checked by value
        at every call: a version counter would miss a write made in another process (the learner
        process of ``overlap_learning`` shares them). Not kept while autograd records through them.
        """
        first, h = self.main_net[0], self.state_net[0].out_features
        sources = (*self.surp_net[0].parameters(), *self.q_net[0].parameters(), first.weight)
        tracked = th.is_grad_enabled() and any(p.requires_grad for p in sources)
        cache = self._table_cache
        if (
            not tracked
            and cache is not None
            and all(a.device == b.device and th.equal(a, b) for a, b in zip(cache[0], sources))
        ):
            return cache[1]
        tables = (
            scalar_relu_tables(self.surp_net[0], first.weight[:, 2 * h :]),
            scalar_relu_tables(self.q_net[0], first.weight[:, h : 2 * h]),
        )
        if not tracked:
            self._table_cache = (tuple(p.detach().clone() for p in sources), tables)
        return tables

    def _pre_activation(self, state: th.Tensor, steps: th.Tensor, sigma: th.Tensor, q: th.Tensor) -> th.Tensor:
        """
        main_net's first layer before its ReLU, for every agent-step: the state's share (one
        product per step, not per agent) plus the sigma and q branches' shares, each a table row
        times the input plus another row (:func:`scalar_relu_tables`). The five rows of an
        agent-step are gathered and summed in one ``F.embedding_bag`` call (a weighted sum of
        rows): one pass over the [..., N, H] result.

        :param state: [M, S] the states of M steps
        :param steps: [...] which of the M steps each row of ``sigma`` and ``q`` is at
        :param sigma: [..., N] observation stds
        :param q: [..., N] chosen Q-values
        :return: [..., N, H]
        """
        (sigma_thresholds, *sigma_tables), (q_thresholds, *q_tables) = self._tables()
        first, h = self.main_net[0], self.state_net[0].out_features
        state_share = F.linear(self.state_net(state), first.weight[:, :h], first.bias)  # [M, H]
        # One table: the steps' state shares, then each branch's slope and intercept rows.
        table = th.cat([state_share, *sigma_tables, *q_tables])
        sigma_at, q_at = len(state_share), len(state_share) + 2 * len(sigma_tables[0])
        sigma_rows = th.searchsorted(sigma_thresholds, sigma.detach().contiguous()) + sigma_at
        q_rows = th.searchsorted(q_thresholds, q.detach().contiguous()) + q_at
        rows = [steps.unsqueeze(-1).expand_as(q), sigma_rows, sigma_rows + len(sigma_tables[0])]
        rows += [q_rows, q_rows + len(q_tables[0])]
        one = th.ones_like(q)
        weights = th.stack([one, sigma, one, q, one], -1).reshape(-1, 5)
        pre = F.embedding_bag(th.stack(rows, -1).reshape(-1, 5), table, mode="sum", per_sample_weights=weights)
        return pre.reshape(*q.shape, h)

    def _energy(self, pre: th.Tensor) -> th.Tensor:
        """Log-sum-exp over the N agents of V, from the first layer's pre-activation [..., N, H]."""
        # In place: the pre-activation is a temporary here.
        v = self.main_net[2](F.relu(pre, inplace=True)).squeeze(-1)  # [..., N]
        return th.logsumexp(v, dim=-1)

    def forward(self, state: th.Tensor, q: th.Tensor, sigma: th.Tensor) -> th.Tensor:
        """
        :param state: [..., S] global states
        :param q: [..., N] each agent's Q-value of its action
        :param sigma: [..., N] std (correction 0) over each agent's observation features
        :return: [...] energy, logsumexp over the N agents of V[..., n]
        """
        lead = state.shape[:-1]
        steps = th.arange(lead.numel(), device=state.device).reshape(lead)
        pre = self._pre_activation(state.reshape(-1, state.shape[-1]), steps, sigma, q)
        return self._energy(pre)

    @th.no_grad()
    def energy_pair(
        self, state: th.Tensor, sigma: th.Tensor, q: th.Tensor, q_next: th.Tensor
    ) -> tuple[th.Tensor, th.Tensor]:
        """
        The energy at steps ``0..T-1`` with ``q`` and at steps ``1..T`` with ``q_next``, as two
        :meth:`forward` calls would give, without autograd (no reading differentiates V_surp):
        each step's state share is computed once, and the two energies in one pass.

        :param state: [B, T+1, S] global states of whole episodes
        :param sigma: [B, T+1, N] observation stds
        :param q: [B, T, N] Q-values at steps 0..T-1
        :param q_next: [B, T, N] Q-values at steps 1..T
        :return: the two energies, each [B, T]
        """
        b, t1, _ = sigma.shape
        steps = th.arange(b * t1, device=state.device).reshape(b, t1)

        def pair(x: th.Tensor) -> th.Tensor:  # [B, T+1, ...] -> [2, B, T, ...]: steps 0..T-1, then 1..T
            return th.stack([x[:, :-1], x[:, 1:]])

        pre = self._pre_activation(state.reshape(b * t1, -1), pair(steps), pair(sigma), th.stack([q, q_next]))
        energy = self._energy(pre)
        return energy[0], energy[1]


class RunningMoments(nn.Module):
    """
    Running mean and variance of weighted samples, kept as buffers: saved with the policy, moved
    into shared memory with it (the learner process updates the main process's copy), and never
    given a gradient. SB3's ``RunningMeanStd`` keeps numpy arrays outside the policy, so it could do
    neither.

    Each update averages one batch in with weight ``max(rate, 1 / updates)``: every batch counts
    equally over the first ``1 / rate`` updates, then the average forgets with rate ``rate``, so the
    statistics follow Q-values that grow during training.

    :param shape: shape of one sample
    :param rate: the weight of a new batch once ``1 / rate`` batches have been seen
    """

    def __init__(self, shape: tuple[int, ...] = (), rate: float = 0.01) -> None:
        super().__init__()
        self.rate = rate
        self.register_buffer("mean", th.zeros(shape))
        self.register_buffer("var", th.ones(shape))
        self.register_buffer("count", th.zeros(()))

    @staticmethod
    def moments(x: th.Tensor, weight: th.Tensor) -> tuple[th.Tensor, th.Tensor, th.Tensor] | None:
        """
        One batch's total weight, weighted mean and weighted variance over its sample dimensions.

        :param x: ``[..., *shape]`` samples
        :param weight: [...] each sample's weight (the padding mask)
        :return: ``(total, mean, var)``, or ``None`` for a batch of weight 0
        """
        total = weight.sum()
        if total <= 0:
            return None
        w = (weight / total).reshape(*weight.shape, *([1] * (x.dim() - weight.dim())))
        dims = tuple(range(weight.dim()))
        mean = (w * x).sum(dims)
        return total, mean, (w * (x - mean) ** 2).sum(dims)

    @staticmethod
    def combine(
        parts: list[tuple[th.Tensor, th.Tensor, th.Tensor] | None],
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor] | None:
        """
        The moments of several batches taken together, from each one's :meth:`moments` (Chan et
        al.'s pairwise update), for a batch that is processed in chunks.

        :param parts: each chunk's moments (``None`` for a chunk of weight 0)
        :return: the moments of the whole, or ``None`` if it has weight 0
        """
        kept = [part for part in parts if part is not None]
        if not kept:
            return None
        total, mean, var = kept[0]
        for other_total, other_mean, other_var in kept[1:]:
            both = total + other_total
            delta = other_mean - mean
            var = (total * var + other_total * other_var) / both + delta**2 * total * other_total / both**2
            mean = mean + delta * other_total / both
            total = both
        return total, mean, var

    @th.no_grad()
    def update(self, x: th.Tensor, weight: th.Tensor) -> None:
        """
        Average in one batch (in place, so a copy in shared memory sees it).

        :param x: ``[..., *shape]`` samples
        :param weight: [...] each sample's weight (the padding mask); a batch of weight 0 is skipped
        """
        self.update_with(self.moments(x, weight))

    @th.no_grad()
    def update_with(self, moments: tuple[th.Tensor, th.Tensor, th.Tensor] | None) -> None:
        """
        Average in one batch given by its :meth:`moments` (or :meth:`combine` of its chunks').

        :param moments: ``(total, mean, var)``; ``None`` (weight 0) is skipped
        """
        if moments is None:
            return
        _, batch_mean, batch_var = moments
        self.count.add_(1.0)
        k = th.clamp(1.0 / self.count, min=self.rate)
        delta = batch_mean - self.mean
        # The weighted combination of the two (mean, second moment) pairs, as variance around the new mean.
        self.var.copy_((1 - k) * self.var + k * batch_var + k * (1 - k) * delta**2)
        self.mean.add_(k * delta)

    def rms(self) -> th.Tensor:
        """The root mean square sqrt(mean^2 + var)."""
        return th.sqrt(self.mean**2 + self.var)

    def standardise(self, x: th.Tensor) -> th.Tensor:
        """
        ``(x - mean) / sqrt(var + 1e-8)``, clipped to +-10 (SB3's ``VecNormalize`` defaults).

        :param x: ``[..., *shape]``
        :return: the standardised samples
        """
        return ((x - self.mean) / th.sqrt(self.var + 1e-8)).clamp(-10.0, 10.0)


class SurpriseScale(nn.Module):
    """
    The running statistics of the ``scaled`` reading (docs/algorithm.md): the surprise mixer's
    inputs (state, q, sigma) standardised, and the term
    ``beta * rho_r * clip((E - mu_E) / sigma_E, -c, c)`` with rho_r a running RMS of the per-step
    team reward and mu_E, sigma_E a running mean and std of E (over non-terminal real steps).

    Each sampled batch is observed before it is used: first its inputs (:meth:`observe`), then
    its energy under the updated input statistics (:meth:`observe_energy`).

    :param state_dim: state size S
    """

    # (E - mu_E) / sigma_E has std 1 by construction: a clip at 3 leaves typical values alone and
    # bounds the term of an outlier at 3 * beta * rho_r.
    CLIP = 3.0
    # Only keeps (E - mu_E) / sigma_E defined when every energy seen was the same. rho_r needs no
    # floor: a zero reward RMS makes the term 0, and a floor in reward units would differ per task.
    ENERGY_STD_FLOOR = 1e-6

    def __init__(self, state_dim: int) -> None:
        super().__init__()
        self.state = RunningMoments((state_dim,))
        self.q = RunningMoments()
        self.sigma = RunningMoments()
        self.reward = RunningMoments()
        self.energy = RunningMoments()

    @th.no_grad()
    def observe(self, chunks: Sequence[EpisodeBatch], q: Sequence[th.Tensor], sigma: Sequence[th.Tensor]) -> None:
        """
        Average one sampled batch into the input statistics: the per-step team reward and the
        state over real steps, q and sigma over every agent of real steps (all N enter the energy).

        :param chunks: the batch, as one chunk or as its :meth:`~sb3_emix.buffers.EpisodeBatch.chunks`
            (the statistics are updated once, with the moments of the whole)
        :param q: each chunk's [B, T, N] target agent's Q-values of the actions taken
        :param sigma: each chunk's [B, T+1, N] observation stds
        """
        samples = [self._input_samples(*chunk) for chunk in zip(chunks, q, sigma)]
        for statistic, parts in zip((self.reward, self.state, self.q, self.sigma), zip(*samples)):
            statistic.update_with(RunningMoments.combine([RunningMoments.moments(x, w) for x, w in parts]))

    @staticmethod
    def _input_samples(batch: EpisodeBatch, q: th.Tensor, sigma: th.Tensor) -> tuple[tuple[th.Tensor, th.Tensor], ...]:
        """The samples and weights of the reward, state, q and sigma statistics in one batch."""
        t = batch.rewards.shape[1]
        agent_steps = batch.mask.unsqueeze(-1).expand_as(q)  # [B, T, N]
        return (
            (batch.rewards, batch.mask),
            (batch.state[:, :t], batch.mask),
            (q, agent_steps),
            (sigma[:, :t], agent_steps),
        )

    def standardise_inputs(
        self, state: th.Tensor, sigma: th.Tensor, q: th.Tensor, q_next: th.Tensor
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor, th.Tensor]:
        """
        The surprise mixer's inputs, standardised by the running statistics.

        :param state: [B, T+1, S] global states
        :param sigma: [B, T+1, N] observation stds
        :param q: [B, T, N] Q-values at steps 0..T-1
        :param q_next: [B, T, N] Q-values at steps 1..T
        :return: the four, standardised
        """
        state, sigma = self.state.standardise(state), self.sigma.standardise(sigma)
        return state, sigma, self.q.standardise(q), self.q.standardise(q_next)

    @th.no_grad()
    def observe_energy(self, chunks: Sequence[EpisodeBatch], energy: Sequence[th.Tensor]) -> None:
        """
        Average one sampled batch's energy into mu_E and sigma_E, over non-terminal real steps.

        :param chunks: the batch, as one chunk or as its chunks (as in :meth:`observe`)
        :param energy: each chunk's [B, T] E, from inputs standardised after :meth:`observe`
        """
        parts = [RunningMoments.moments(e, chunk.mask * (1.0 - chunk.terminated)) for e, chunk in zip(energy, chunks)]
        self.energy.update_with(RunningMoments.combine(parts))

    def term(self, energy: th.Tensor, beta: float) -> th.Tensor:
        """
        :param energy: [...] E = lse' - lse
        :param beta: the term's size relative to a typical per-step reward
        :return: [...] ``beta * rho_r * clip((E - mu_E) / sigma_E, -c, c)``
        """
        # Centred: the mean of an uncentred E is set by phi's random initial weights, which would
        # make the term a constant bonus or penalty per seed rather than a measure of surprise.
        sigma_e = self.energy.var.sqrt().clamp(min=self.ENERGY_STD_FLOOR)
        return beta * self.reward.rms() * ((energy - self.energy.mean) / sigma_e).clamp(-self.CLIP, self.CLIP)

    def snapshot(self) -> dict[str, th.Tensor]:
        """
        A copy of every statistic, for :meth:`restore`.

        :return: the statistics' buffers, cloned, by name
        """
        return {name: buffer.clone() for name, buffer in self.named_buffers()}

    @th.no_grad()
    def restore(self, snapshot: dict[str, th.Tensor]) -> None:
        """
        Put the statistics back as a :meth:`snapshot` holds them, in place (so that a copy in
        shared memory sees it).

        :param snapshot: what :meth:`snapshot` returned
        """
        for name, buffer in self.named_buffers():
            buffer.copy_(snapshot[name])
