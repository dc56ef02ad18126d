"""What the energy E holds, by which networks give its Q inputs, and which target head the Maxmin picks.

    python benchmarks/surprise_sources.py --timesteps 30000 --seed 0

Trains EMIX (the default ``scaled`` reading) on simple_spread and keeps the networks every
``--every`` joint steps. On one fixed probe batch (64 replayed episodes, sampled once at the
end), every snapshot's E is computed three ways, all with that snapshot's surprise mixer and
statistics, and only on non-terminal real steps:

- ``mixed``: q from the online agent at s, q_next from the target agent at s' (before this was fixed);
- ``target``: both from the target agent (what ``sb3_emix.loss`` computes);
- ``online``: both from the online agent, without gradient.

Per definition it prints: E's mean and std over the probe's transitions (averaged over
snapshots); ``lag``, the mean square of the part of E that is the difference between the two
networks at s (E minus E with q taken from the s' network too) over E's mean square; ``q part``,
the correlation with E of the part that moves with q (E minus E with both Q inputs held at the
statistics' mean); ``network share``, the share of E's variance over snapshots x transitions that
is the same transition's E changing between snapshots (what the networks' own change puts in
E, not the transition); and ``sawtooth``, the correlation of the probe's mean E with the
gradient steps since the last target update.

For the Maxmin it prints, per phase of the target updates, how often the head that is the
oldest snapshot gives the minimum, and the mean of (newest head - min) on the probe.
"""

from __future__ import annotations

import argparse
import copy
import warnings
from dataclasses import dataclass

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback

from sb3_emix import EMIX
from sb3_emix.loss import observation_std
from sb3_emix.zoo.presets import get_preset, make_env


@dataclass
class Snapshot:
    """The networks and statistics at one moment of training."""

    step: int
    steps_since_update: int
    n_target_updates: int
    snapshot_steps: th.Tensor
    agent: th.nn.Module
    agent_target: th.nn.Module
    mixer_targets: th.nn.Module
    scale: th.nn.Module


class KeepSnapshots(BaseCallback):
    """Keep a :class:`Snapshot` every ``every`` joint steps once training has begun."""

    def __init__(self, every: int) -> None:
        super().__init__()
        self.every, self.snapshots = every, []

    def _on_step(self) -> bool:
        model = self.model
        if model.num_timesteps % self.every == 0 and model.n_updates > 0:
            policy = model.policy
            self.snapshots.append(
                Snapshot(
                    model.num_timesteps,
                    model.n_updates % model.target_update_interval,
                    model.n_updates // model.target_update_interval,
                    policy.target_snapshot_steps.clone(),
                    *(copy.deepcopy(m) for m in (policy.agent, policy.agent_target, policy.mixer_targets)),
                    copy.deepcopy(policy.surprise_scale),
                )
            )
        return True


def chosen_q(agent: th.nn.Module, batch, actions_next: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
    """``agent``'s Q-values of the actions taken at s and of ``actions_next`` at s'."""
    t = batch.rewards.shape[1]
    prev = th.cat([th.full_like(batch.actions[:, :1], -1), batch.actions], 1)
    q_all, _ = agent(batch.obs, prev)
    return q_all[:, :t].gather(-1, batch.actions[..., None])[..., 0], q_all[:, 1:].gather(-1, actions_next)[..., 0]


def energy(policy, scale, batch, q: th.Tensor, q_next: th.Tensor) -> th.Tensor:
    """E = lse' - lse with the given Q inputs and statistics (the loss's standardisation)."""
    state, sigma = scale.state.standardise(batch.state), scale.sigma.standardise(observation_std(batch.obs))
    lse, lse_next = policy.surprise_mixer.energy_pair(
        state, sigma, batch.alive, scale.q.standardise(q), scale.q.standardise(q_next)
    )
    return lse_next - lse


@th.no_grad()
def measure(model: EMIX, snapshots: list[Snapshot], batch) -> None:
    """Print the energy's sources and the Maxmin's choices over the snapshots."""
    real = (batch.mask * (1.0 - batch.terminated)).bool()
    per_definition: dict[str, list[np.ndarray]] = {"mixed": [], "target": [], "online": []}
    lag: dict[str, list[float]] = {k: [] for k in per_definition}
    q_corr: dict[str, list[float]] = {k: [] for k in per_definition}
    heads: list[tuple[int, float, float]] = []
    for snap in snapshots:
        prev = th.cat([th.full_like(batch.actions[:, :1], -1), batch.actions], 1)
        online_all, _ = snap.agent(batch.obs, prev)
        a_next = online_all[:, 1:].masked_fill(~batch.action_mask[:, 1:], -th.inf).argmax(-1, keepdim=True)
        q_on, q_on_next = chosen_q(snap.agent, batch, a_next)
        q_tg, q_tg_next = chosen_q(snap.agent_target, batch, a_next)
        inputs = {"mixed": (q_on, q_tg_next), "target": (q_tg, q_tg_next), "online": (q_on, q_on_next)}
        # The s side evaluated by the s' side's network: what is left when nothing lags.
        same = {"mixed": (q_tg, q_tg_next), "target": (q_tg, q_tg_next), "online": (q_on, q_on_next)}
        held = th.full_like(q_on, float(snap.scale.q.mean))
        for name, (q, q_next) in inputs.items():
            e = energy(model.policy, snap.scale, batch, q, q_next)[real]
            per_definition[name].append(e.numpy())
            e_same = energy(model.policy, snap.scale, batch, *same[name])[real]
            lag[name].append(float(((e - e_same) ** 2).mean() / (e**2).mean()))
            q_part = e - energy(model.policy, snap.scale, batch, held, held)[real]
            q_corr[name].append(float(np.corrcoef(q_part.numpy(), e.numpy())[0, 1]))
        values = snap.mixer_targets(q_tg_next, batch.state[:, 1:])  # [m, B, T]
        # Heads that are all one snapshot (before the second target update) have no older one.
        if model.n_target_mixers > 1 and not (values == values[:1]).all():
            oldest, newest = snap.snapshot_steps.argmin(), snap.snapshot_steps.argmax()
            picked = values.argmin(0)[batch.mask.bool()]
            gap = (values[newest] - values.min(0).values)[batch.mask.bool()]
            heads.append((snap.n_target_updates, float((picked == oldest).float().mean()), float(gap.mean())))

    print(f"{len(snapshots)} snapshots, {int(real.sum())} non-terminal real transitions in the probe")
    print(
        f"{'definition':<10} {'mean E':>9} {'std E':>9} {'lag':>7} {'q part':>7} {'network share':>14} {'sawtooth':>9}"
    )
    since = np.array([s.steps_since_update for s in snapshots], dtype=float)
    for name, values in per_definition.items():
        e = np.stack(values)  # [snapshots, transitions]
        network_share = e.var(0).mean() / e.var()
        sawtooth = np.corrcoef(e.mean(1), since)[0, 1]
        print(
            f"{name:<10} {e.mean():9.4f} {e.std(1).mean():9.4f} {np.mean(lag[name]):7.3f} "
            f"{np.nanmean(q_corr[name]):7.3f} {network_share:14.3f} {sawtooth:9.3f}"
        )
    if heads:
        print("Maxmin over the target heads, by target updates so far (phase):")
        print(f"{'updates':>7} {'snapshots':>9} {'oldest head is min':>19} {'newest - min':>13}")
        for updates in sorted({h[0] for h in heads}):
            rows = [h for h in heads if h[0] == updates]
            print(
                f"{updates:>7} {len(rows):>9} {np.mean([r[1] for r in rows]):>19.3f} "
                f"{np.mean([r[2] for r in rows]):>13.4f}"
            )


def main() -> None:
    """Train, keep snapshots, measure."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="simple_spread", help="preset name")
    parser.add_argument("--timesteps", type=int, default=30_000, help="joint env steps of training")
    parser.add_argument("--every", type=int, default=500, help="joint steps between snapshots")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    th.set_num_threads(1)
    warnings.simplefilter("ignore")
    model = EMIX(
        "MlpPolicy", make_env(args.task), seed=args.seed, device="cpu", **get_preset(args.task)["model_kwargs"]
    )
    keep = KeepSnapshots(args.every)
    model.learn(args.timesteps, callback=keep, log_interval=None)
    model.replay_buffer.seed(12345)
    measure(model, keep.snapshots, model.replay_buffer.sample(64))


if __name__ == "__main__":
    main()
