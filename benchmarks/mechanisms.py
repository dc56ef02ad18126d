"""Whether the paper's two mechanisms act on a task: how far apart the Maxmin's heads are, and what E tracks.

    python benchmarks/mechanisms.py --task smax-3m --timesteps 120000
    git worktree add /tmp/old <commit>
    python benchmarks/mechanisms.py --root /tmp/old --task smax-3m --timesteps 120000   # before

Trains EMIX (the task's preset, ``--model-kwargs`` merged over it) with one thread, records the
gradient step of every target update, then samples ``--batches`` batches of 32 episodes from the
final buffer and prints, over their real transitions:

- ``head gap``: mean of the target heads minus their min, as a share of |mean| (the Maxmin's
  reach), and ``oldest head is min``: how often the head holding the oldest snapshot is the min;
- ``steps between target updates``: the median number of gradient steps between two updates, as
  seen between env steps (so rounded to the rounds of gradient steps), and where the package
  records them, the gradient steps of the heads' snapshots;
- on non-terminal real steps, E = lse' - lse as the loss computes it, and the ally deaths of
  the step (agents alive at t and not at t+1): ``deaths' share of var(E)`` (the between-group
  variance of E grouped by the number of deaths, over var(E)), ``corr(E, deaths)``, and E's mean
  at steps with and without a death.

It imports the package under ``--root``, so one command measures any commit.
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from pathlib import Path

import numpy as np


def main(argv: list[str] | None = None) -> None:
    """
    Train, then print the heads' and the energy's statistics.

    :param argv: command-line arguments (default: ``sys.argv[1:]``)
    """
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", default=str(Path(__file__).resolve().parent.parent), help="repository to import")
    parser.add_argument("--task", default="smax-3m", help="preset name")
    parser.add_argument("--timesteps", type=int, default=120_000, help="joint env steps")
    parser.add_argument("--seed", type=int, default=0, help="seed")
    parser.add_argument("--batches", type=int, default=16, help="batches of 32 episodes sampled at the end")
    parser.add_argument("--model-kwargs", default="{}", help="JSON object of EMIX arguments merged over the preset's")
    args = parser.parse_args(argv)
    sys.path[:0] = [args.root]
    import torch as th
    from stable_baselines3.common.callbacks import BaseCallback

    import sb3_emix
    from sb3_emix.loss import agent_q_values, surprise_term
    from sb3_emix.zoo.presets import get_preset
    from sb3_emix.zoo.run import build_run

    if not sb3_emix.__file__.startswith(str(Path(args.root).resolve())):
        raise SystemExit(f"imported {sb3_emix.__file__}, not the package under {args.root}")
    th.set_num_threads(1)
    warnings.simplefilter("ignore")

    class TargetUpdates(BaseCallback):
        """The gradient-step count at every step where the target agent's weights changed."""

        def __init__(self) -> None:
            super().__init__()
            self.at: list[int] = []
            self._last: th.Tensor | None = None

        def _on_step(self) -> bool:
            weight = self.model.policy.agent_target.fc1.weight
            if self._last is not None and not th.equal(weight, self._last):
                self.at.append(self.model.n_updates)
            self._last = weight.detach().clone()
            return True

    preset = get_preset(args.task)
    overrides = json.loads(args.model_kwargs)
    if "train_freq" in overrides:  # JSON has no tuples
        overrides["train_freq"] = tuple(overrides["train_freq"])
    kwargs = {**preset["model_kwargs"], **overrides}
    run = build_run(args.task, {}, preset["team_kwargs"], kwargs, args.seed)
    model, updates = run.model, TargetUpdates()
    model.learn(args.timesteps, callback=updates, log_interval=None)
    policy, m = model.policy, model.policy.n_target_mixers
    if hasattr(policy, "target_snapshot_steps"):
        oldest = int(policy.target_snapshot_steps.argmin())
    else:  # a tree from before target_snapshot_steps: the head its round robin overwrites next
        oldest = model._n_target_updates % m

    gap, scale, oldest_min, n_real = 0.0, 0.0, 0.0, 0.0
    energies, deaths = [], []
    with th.no_grad():
        for _ in range(args.batches):
            batch = model.replay_buffer.sample(32)
            chosen = agent_q_values(policy, batch)
            heads = policy.mixer_targets(chosen.next, batch.state[:, 1:])  # [m, B, T]
            real = batch.mask.bool()
            mean = heads.mean(0)
            gap += float((mean - heads.min(0).values)[real].sum())
            scale += float(mean.abs()[real].sum())
            oldest_min += float((heads.argmin(0) == oldest)[real].sum())
            n_real += float(real.sum())
            energy, _ = surprise_term(policy, batch, chosen.target, chosen.next, model.beta, update_statistics=False)
            t = batch.rewards.shape[1]
            died = batch.alive[:, :t].sum(-1) - batch.alive[:, 1:].sum(-1)  # [B, T]
            kept = real & (batch.terminated == 0)
            energies.append(energy[kept].numpy())
            deaths.append(died[kept].numpy())
    e, d = np.concatenate(energies), np.concatenate(deaths)
    between = sum((d == k).sum() * (e[d == k].mean() - e.mean()) ** 2 for k in np.unique(d)) / len(e)
    print(f"task {args.task}, {args.timesteps:,} steps, seed {args.seed}, {model.n_updates} gradient steps")
    print(
        f"  steps between target updates (median): {np.median(np.diff(updates.at)) if len(updates.at) > 1 else 'n/a'}"
    )
    print(f"  target updates seen: {len(updates.at)}")
    if hasattr(policy, "target_snapshot_steps"):  # the exact steps (the callback sees updates between rounds)
        print(f"  heads' snapshots taken at gradient steps: {sorted(policy.target_snapshot_steps.tolist())}")
    if m > 1:
        print(f"  head gap (mean - min) / |mean|: {gap / scale:.4f}")
        print(f"  oldest head is min: {oldest_min / n_real:.3f}")
    print(f"  non-terminal real steps: {len(e)}, with an ally death: {(d > 0).mean():.3f}")
    if (d > 0).any():
        print(f"  deaths' share of var(E): {between / e.var():.3f}")
        print(f"  corr(E, deaths): {np.corrcoef(e, d)[0, 1]:.3f}")
        print(f"  E at death steps: {e[d > 0].mean():+.4f}, at other steps: {e[d == 0].mean():+.4f}")
    print(f"  E mean {e.mean():+.4f}, std {e.std():.4f}")


if __name__ == "__main__":
    main()
