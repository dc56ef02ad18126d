"""EMIX's loss and gradient steps, as functions of the policy, a batch and a settings record.

The loss body reads term by term like ``docs/algorithm.md`` (QRDQN keeps its
``quantile_huber_loss`` the same way). Everything it reads is in its arguments, so the learner
process of ``overlap_learning`` calls the same functions with nothing else to fill in.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import numpy as np
import torch as th

from sb3_emix.agents import PackedSequences
from sb3_emix.buffers import EpisodeBatch
from sb3_emix.policies import EMIXPolicy
from sb3_emix.utils import deferred_interrupt

# Real agent-steps per backward pass (sum over episodes of (length + 1) x N): bounds the learner's
# activation memory (about 8 kB an agent-step at the paper's sizes with EMIX's surprise term: 250 MB).
MAX_ROWS_PER_CHUNK = 32768


class LossSettings(NamedTuple):
    """
    The algorithm's settings that a gradient step reads (the policy holds the rest: its
    networks, the surprise reading, the running statistics).

    :param gamma: discount factor
    :param beta: weight of the surprise term
    :param max_grad_norm: clip of the global gradient norm
    :param target_update_interval: gradient steps between target updates
    """

    gamma: float
    beta: float
    max_grad_norm: float
    target_update_interval: int


def update_targets_if_due(policy: EMIXPolicy, n_updates: int, interval: int) -> None:
    """
    After gradient step ``n_updates``, refresh the targets every ``interval`` gradient steps:
    the agent, and the mixer into one target head in turn (the first refresh fills every head,
    so the untrained initial mixer never enters the min). The m heads then hold mixer snapshots
    ``interval`` gradient steps apart, whatever the env copies and the cadence.

    :param policy: the policy
    :param n_updates: gradient steps taken, this one included
    :param interval: gradient steps between target updates
    """
    if n_updates % interval:
        return
    k, m = n_updates // interval, policy.n_target_mixers
    policy.update_targets(range(m) if k == 1 else [(k - 1) % m], n_updates)


def observation_std(obs: th.Tensor) -> th.Tensor:
    """
    The std (correction 0) within each agent's observation; written out, as ``Tensor.std`` is
    slow over a last dimension this short.

    :param obs: [..., O] observations
    :return: [...] their stds
    """
    centred = obs - obs.mean(-1, keepdim=True)
    return centred.square().mean(-1).sqrt()


def surprise_term(
    policy: EMIXPolicy,
    batch: EpisodeBatch,
    q: th.Tensor,
    q_next: th.Tensor,
    beta: float,
    update_statistics: bool = True,
) -> tuple[th.Tensor, th.Tensor]:
    """
    The energy E = lse' - lse of the fixed surprise mixer and the term the TD target adds, 0 at
    a true terminal (like the bootstrap; there every agent has departed and E would be -lse).

    ``q`` and ``q_next`` come from one network, the target agent, so that E measures the change
    along the transition and not the lag between the online and target agents.

    ``frozen``: ``beta * E`` on the raw inputs. ``scaled``: the inputs standardised by running
    statistics and ``beta * rho_r * clip((E - mu_E) / sigma_E, -c, c)``; this batch updates the
    statistics first (:class:`~sb3_emix.surprise.SurpriseScale`), unless the caller already did.

    :param policy: the policy (its surprise mixer, and its running statistics for ``scaled``)
    :param batch: sampled episodes
    :param q: [B, T, N] the target agent's Q-values of the actions taken
    :param q_next: [B, T, N] the target agent's Q-values of the next actions
    :param beta: weight of the term
    :param update_statistics: average this batch into the ``scaled`` statistics (``False`` for
        the chunks of a batch whose statistics :func:`update_scale_over_chunks` updated)
    :return: E and the term, each [B, T], both 0 at true terminals
    """
    sigma = observation_std(batch.obs)  # [B, T+1, N]
    state = batch.state  # [B, T+1, S]
    scale = policy.surprise_scale
    if scale is not None:
        if update_statistics:
            scale.observe([batch], [q], [sigma])
        state, sigma, q, q_next = scale.standardise_inputs(state, sigma, q, q_next)
    lse, lse_next = policy.surprise_mixer.energy_pair(state, sigma, q, q_next)  # [B, T] each, over all N agents
    non_terminal = 1.0 - batch.terminated  # [B, T]
    energy = (lse_next - lse) * non_terminal
    if scale is None:
        return energy, beta * energy
    if update_statistics:
        scale.observe_energy([batch], [energy])
    return energy, scale.term(energy, beta) * non_terminal


@th.no_grad()
def update_scale_over_chunks(policy: EMIXPolicy, chunks: list[EpisodeBatch]) -> list[ChunkTargets]:
    """
    Update the ``scaled`` statistics once with a whole batch that goes through the loss in
    chunks, as :func:`surprise_term` would with the whole batch: the inputs' statistics from
    every chunk together, then the energy's from every chunk's energy under them. What that
    computes of each chunk is handed to its loss, which then runs the online agent alone.

    :param policy: the policy (``surprise_update="scaled"``)
    :param chunks: the batch's chunks (:meth:`~sb3_emix.buffers.EpisodeBatch.chunks`)
    :return: each chunk's target side and energy
    """
    scale = policy.surprise_scale
    chosen = [agent_q_values(policy, chunk) for chunk in chunks]
    laid = [chunk.end_to_end(*q) for chunk, q in zip(chunks, chosen)]  # as emix_loss lays them out
    flats, flat_q = [flat for flat, _ in laid], [ChosenQ(*q) for _, q in laid]
    scale.observe(flats, [q.target for q in flat_q], [observation_std(flat.obs) for flat in flats])
    energies = [surprise_term(policy, f, q.target, q.next, 0.0, False)[0] for f, q in zip(flats, flat_q)]
    scale.observe_energy(flats, energies)
    return [ChunkTargets(q, energy) for q, energy in zip(chosen, energies)]


class ChosenQ(NamedTuple):
    """
    The agents' Q-values of one batch that the loss reads.

    :param taken: [B, T, N] the online agent's of the actions taken (with gradient)
    :param target: [B, T, N] the target agent's of the actions taken (no gradient; the energy's)
    :param next: [B, T, N] the target agent's of the next actions, picked by the online agent
        among the available ones (double Q; no gradient)
    """

    taken: th.Tensor
    target: th.Tensor
    next: th.Tensor


class ChunkTargets(NamedTuple):
    """
    What :func:`update_scale_over_chunks` computed of one chunk of a batch, for its loss.

    :param chosen: the chunk's Q-values (its ``target`` and ``next`` are read)
    :param energy: the chunk's E, laid out as :meth:`~sb3_emix.buffers.EpisodeBatch.end_to_end` lays
        out the chunk
    """

    chosen: ChosenQ
    energy: th.Tensor


def agent_q_values(policy: EMIXPolicy, batch: EpisodeBatch, known: ChosenQ | None = None) -> ChosenQ:
    """
    The agents' Q-values of the actions taken and of the next actions (:class:`ChosenQ`).

    :param policy: the policy
    :param batch: sampled episodes
    :param known: this batch's Q-values computed before with the same weights: the target
        agent's are taken from it, not computed again
    :return: the chosen Q-values
    """
    t = batch.rewards.shape[1]
    no_action = th.full_like(batch.actions[:, :1], -1)
    prev_actions = th.cat([no_action, batch.actions], dim=1)  # [B, T+1, N]
    # The episodes' real steps: each has its length + 1 observation rows.
    packed = PackedSequences.of(batch.mask.sum(1).long().cpu() + 1, t + 1, batch.obs.shape[2])
    q_all = policy.agent.q_values(batch.obs, prev_actions, packed)  # [B, T+1, N, A]
    q = q_all[:, :t].gather(-1, batch.actions.unsqueeze(-1)).squeeze(-1)  # [B, T, N]
    if known is not None:
        return ChosenQ(q, known.target, known.next)
    with th.no_grad():
        target_q_all = policy.agent_target.q_values(batch.obs, prev_actions, packed)  # [B, T+1, N, A]
        next_action_mask = batch.action_mask[:, 1:]
        a_next = q_all[:, 1:].detach().masked_fill(~next_action_mask, -th.inf).argmax(-1, keepdim=True)
        q_next = target_q_all[:, 1:].gather(-1, a_next).squeeze(-1)  # [B, T, N]
        q_target = target_q_all[:, :t].gather(-1, batch.actions.unsqueeze(-1)).squeeze(-1)  # [B, T, N]
    return ChosenQ(q, q_target, q_next)


@th.no_grad()
def head_statistics(
    heads: th.Tensor, snapshot_steps: th.Tensor, mask: th.Tensor, n_real: th.Tensor
) -> dict[str, th.Tensor]:
    """
    How far apart the Maxmin's target heads are, as sums over real transitions divided by
    ``n_real`` (so that a batch's chunks add up): ``head_gap_abs`` (mean of the heads minus their
    min), ``q_next_abs`` (``|mean of the heads|``; :func:`batch_statistics` logs their ratio as
    ``head_gap``) and ``oldest_head_min`` (share of transitions where the head with the oldest
    snapshot is the min; NaN while every head holds the same snapshot).

    :param heads: [m, B, T] the target mixers' Q_tot of the next step
    :param snapshot_steps: [m] the gradient step of each head's snapshot
    :param mask: [B, T] real transitions
    :param n_real: real transitions of the whole batch
    :return: the three sums
    """
    mean = heads.mean(0)
    oldest = snapshot_steps.argmin()
    if bool((snapshot_steps == snapshot_steps[oldest]).all()):
        oldest_min = heads.new_tensor(math.nan)
    else:
        oldest_min = ((heads.argmin(0) == oldest) * mask).sum() / n_real
    return {
        "head_gap_abs": ((mean - heads.min(0).values) * mask).sum() / n_real,
        "q_next_abs": (mean.abs() * mask).sum() / n_real,
        "oldest_head_min": oldest_min,
    }


def emix_loss(
    policy: EMIXPolicy,
    batch: EpisodeBatch,
    settings: LossSettings,
    n_real: th.Tensor | None = None,
    update_statistics: bool = True,
    known: ChunkTargets | None = None,
) -> tuple[th.Tensor, dict[str, th.Tensor]]:
    """
    The EMIX loss of ``docs/algorithm.md``, term by term.

    :param policy: the policy whose networks are trained
    :param batch: sampled episodes
    :param settings: gamma, beta and the gradient clip
    :param n_real: real transitions of the whole batch when ``batch`` is one chunk of it
        (sums over chunks then add up to the whole batch's loss); default: this batch's
    :param update_statistics: average this batch into the ``scaled`` reading's statistics
    :param known: for a chunk of a batch whose statistics were updated before its chunks, what
        that computed of this chunk (:func:`update_scale_over_chunks`; the statistics are then
        not updated again)
    :return: the loss and detached statistics for the logger
    """
    n_real = batch.mask.sum() if n_real is None else n_real
    # The agents run on whole episodes; everything after them on the real transitions alone.
    batch, chosen = batch.end_to_end(*agent_q_values(policy, batch, None if known is None else known.chosen))
    chosen = ChosenQ(*chosen)  # [1, T, N] each on the row of transitions ([B, T, N] without padding)
    t = batch.rewards.shape[1]
    mask = batch.mask  # [1, T] (or [B, T])
    q_tot = policy.mixer(chosen.taken, batch.state[:, :t]).squeeze(0)  # [B, T]
    with th.no_grad():
        # Maxmin: the smallest of the m target mixers (the m latest mixer snapshots).
        heads = policy.mixer_targets(chosen.next, batch.state[:, 1:])  # [m, B, T]
        q_tot_next = heads.min(0).values  # [B, T]
        # Only a true terminal stops bootstrapping; a time limit (truncation) bootstraps.
        target = batch.rewards + settings.gamma * (1.0 - batch.terminated) * q_tot_next  # [B, T]

    stats = head_statistics(heads, policy.target_snapshot_steps, mask, n_real) if len(heads) > 1 else {}
    if policy.use_surprise:
        with th.no_grad():
            # Algorithm 1: only theta is updated; E is a stop-gradient term of the target, and
            # the surprise mixer, never trained, is its own target.
            if known is None:
                q, q_next, beta = chosen.target, chosen.next, settings.beta
                energy, term = surprise_term(policy, batch, q, q_next, beta, update_statistics)
            else:  # the whole batch's statistics, and this chunk's energy under them
                energy = known.energy
                term = policy.surprise_scale.term(energy, settings.beta) * (1.0 - batch.terminated)
        target = target + term
        stats.update(
            energy_ratio=(energy * mask).sum() / n_real,
            surprise_abs=(term.abs() * mask).sum() / n_real,
            reward_abs=(batch.rewards.abs() * mask).sum() / n_real,
        )

    td = (q_tot - target) * mask
    loss = (td**2).sum() / n_real
    stats.update(
        loss=loss.detach(),
        td_error_abs=td.detach().abs().sum() / n_real,
        q_taken_mean=(q_tot.detach() * mask).sum() / n_real,
        target_mean=(target * mask).sum() / n_real,
    )
    return loss, stats


def gradient_step(
    policy: EMIXPolicy,
    batch: EpisodeBatch,
    settings: LossSettings,
    n_updates: int,
    on_update: Callable[[], None],
) -> dict[str, float]:
    """
    One gradient step on one batch; a step that does not reach the optimizer (refused, or any
    exception or Ctrl-C before it) leaves the model as it was, the scaled statistics included.

    :param policy: the policy to train (its optimizer steps)
    :param batch: sampled episodes
    :param settings: gamma, beta and the gradient clip
    :param n_updates: gradient steps taken before this one (the target updates count them)
    :param on_update: called right after the optimizer step, as part of it: a Ctrl-C lands
        before both or after both, so the caller's update count always matches the weights
    :return: the step's statistics
    """
    scale = policy.surprise_scale if policy.use_surprise else None
    saved = None if scale is None else scale.snapshot()
    try:
        policy.optimizer.zero_grad(set_to_none=True)
        n_real = batch.mask.sum()
        totals: dict[str, th.Tensor] = {}
        # Long episodes go through in chunks of whole episodes, each loss divided by the whole
        # batch's n_real: the gradients add up to the whole batch's, memory stays bounded.
        chunks = list(batch.chunks(MAX_ROWS_PER_CHUNK))
        # The scaled statistics are the whole batch's, updated once per step.
        whole = len(chunks) == 1 or scale is None
        known = [None] * len(chunks) if whole else update_scale_over_chunks(policy, chunks)
        for chunk, chunk_known in zip(chunks, known):
            loss, stats = emix_loss(policy, chunk, settings, n_real, known=chunk_known)
            loss.backward()
            for key, value in stats.items():
                totals[key] = totals.get(key, 0.0) + value
        values = batch_statistics(totals)
        grad_norm = th.nn.utils.clip_grad_norm_(policy.online_parameters, settings.max_grad_norm)
        raise_if_non_finite(values, grad_norm, n_updates)
        with deferred_interrupt():
            saved = None  # from here the step is taken whole: the statistics belong to it
            policy.optimizer.step()
            update_targets_if_due(policy, n_updates + 1, settings.target_update_interval)
            on_update()
    except BaseException:
        if saved is not None:
            scale.restore(saved)
        raise
    return {**values, "grad_norm": float(grad_norm)}


def batch_statistics(totals: dict[str, th.Tensor]) -> dict[str, float]:
    """
    The logged statistics of one gradient step, from the sums over its chunks.

    :param totals: each statistic of :func:`emix_loss`, summed over the batch's chunks
    :return: floats, with ``surprise_to_reward`` (``mean|term| / mean|r|``, NaN without
        reward) in place of ``reward_abs`` and ``head_gap`` (``head_gap_abs / q_next_abs``) in
        place of those two
    """
    values = dict(zip(totals, th.stack(list(totals.values())).tolist()))
    if "head_gap_abs" in values:
        gap, q_abs = values.pop("head_gap_abs"), values.pop("q_next_abs")
        values["head_gap"] = gap / q_abs if q_abs > 0 else math.nan
    if "reward_abs" in values:
        reward_abs = values.pop("reward_abs")
        values["surprise_to_reward"] = values["surprise_abs"] / reward_abs if reward_abs > 0 else math.nan
    return values


def mean_statistics(logs: list[dict[str, float]]) -> dict[str, float]:
    """
    The logged statistics of a round of gradient steps: each one's mean over the steps where it
    is defined (``surprise_to_reward`` is NaN on batches without reward).

    :param logs: each step's statistics (:func:`gradient_step`)
    :return: the means, in the steps' key order (empty for no steps)
    """
    means = {}
    for key in logs[0] if logs else ():
        finite = [log[key] for log in logs if not math.isnan(log[key])]
        if finite:
            means[key] = float(np.mean(finite))
    return means


def raise_if_non_finite(values: dict[str, float], grad_norm: th.Tensor, n_updates: int) -> None:
    """
    Refuse a gradient step whose loss or gradient norm is not finite, naming the term (before the
    optimizer step, so the model is left unchanged).

    :param values: the step's statistics (:func:`batch_statistics`)
    :param grad_norm: the global gradient norm before clipping
    :param n_updates: gradient steps taken so far, for the message
    """
    if not math.isfinite(values["loss"]):
        td_broken = not math.isfinite(values["q_taken_mean"])
        term = "energy" if not td_broken and not math.isfinite(values.get("energy_ratio", 0.0)) else "TD"
        raise FloatingPointError(
            f"EMIX's loss became non-finite at update {n_updates} (the {term} term). The model was not changed "
            "by this step. Lower the learning rate, scale the rewards, or lower beta."
        )
    if not th.isfinite(grad_norm):
        raise FloatingPointError(
            f"EMIX's gradient became non-finite at update {n_updates} although the loss is finite. The model "
            "was not changed by this step. Lower the learning rate or beta."
        )
