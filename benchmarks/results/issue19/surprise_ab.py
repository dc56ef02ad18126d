"""EMIX's gradient step with the surprise mixer's first layer as before (separate lookups,
multiply-adds and additions, a699f9c) and now (one ``F.embedding_bag`` gather), and QMIX's, in
turns in one process.

    python benchmarks/results/issue19/surprise_ab.py [--task simple_spread] [--rounds 80]

The "before" model's surprise mixer gets a699f9c's ``energy_pair`` (copied below) as an instance
method; everything else is today's code, so the difference is the first layer alone. One step of
each model per round, the order rotating (``throughput.learner_times``' protocol). Prints the
largest difference between the two layers' energies on one sampled batch, then the medians and
the paired median ratios with bootstrap 95% intervals.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
import types
import warnings
from pathlib import Path
from typing import Any

import torch as th
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # benchmarks/
from throughput import fill_buffer, model_for, paired_ratio  # noqa: E402

from sb3_emix.loss import agent_q_values, observation_std  # noqa: E402


def apply_tables(x: th.Tensor, tables: Any) -> th.Tensor:
    """a699f9c's ``scalar_relu_apply``: ``x * A[k] + B[k]`` by two row lookups and a multiply-add."""
    thresholds, table_a, table_b = tables
    k = th.searchsorted(thresholds, x.detach().reshape(-1).contiguous())
    out = th.addcmul(table_b.index_select(0, k), x.reshape(-1, 1), table_a.index_select(0, k))
    return out.reshape(*x.shape, table_a.shape[1])


@th.no_grad()
def energy_pair_before(
    self: Any, state: th.Tensor, sigma: th.Tensor, alive: th.Tensor, q: th.Tensor, q_next: th.Tensor
) -> tuple[th.Tensor, th.Tensor]:
    """a699f9c's ``SurpriseMixer.energy_pair`` (with its ``_step_inputs`` and out-of-place ReLU)."""
    sigma_tables, q_tables = self._tables()
    first, h = self.main_net[0], self.state_net[0].out_features
    state_share = F.linear(self.state_net(state), first.weight[:, :h], first.bias).unsqueeze(-2)
    steps = state_share + apply_tables(sigma, sigma_tables)  # [B, T+1, N, H]
    pre = apply_tables(th.stack([q, q_next]), q_tables)  # [2, B, T, N, H]
    pre[0] += steps[:, :-1]
    pre[1] += steps[:, 1:]
    pair_alive = th.stack([alive[:, :-1], alive[:, 1:]])
    v = self.main_net[2](F.relu(pre)).squeeze(-1)
    any_alive = pair_alive.any(-1, keepdim=True)
    v = v.masked_fill(~pair_alive, -float("inf")).masked_fill(~any_alive, 0.0)
    energy = th.logsumexp(v, dim=-1) * any_alive.squeeze(-1)
    return energy[0], energy[1]


def main() -> None:
    """Measure in turns and print the figures."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="simple_spread")
    parser.add_argument("--rounds", type=int, default=80)
    args = parser.parse_args()
    th.set_num_threads(1)
    warnings.simplefilter("ignore")
    settings = {"EMIX, layer before": {}, "EMIX, layer now": {}, "QMIX": {"beta": 0.0, "n_target_mixers": 1}}
    models = {}
    for name, kwargs in settings.items():
        models[name] = model = model_for(args.task, learning_starts=10**9, **kwargs)
        fill_buffer(model, 200)
    mixer = models["EMIX, layer before"].policy.surprise_mixer
    mixer.energy_pair = types.MethodType(energy_pair_before, mixer)
    now = models["EMIX, layer now"]
    batch = now.replay_buffer.sample(now.batch_size)
    with th.no_grad():
        _, q, q_next = agent_q_values(now.policy, batch)
    inputs = (batch.state, observation_std(batch.obs), batch.alive, q, q_next)
    before = th.stack(energy_pair_before(now.policy.surprise_mixer, *inputs))
    after = th.stack(now.policy.surprise_mixer.energy_pair(*inputs))
    print(
        f"{args.task} energies, largest |now - before| {(after - before).abs().max().item():.2g} "
        f"(largest |E| {before.abs().max().item():.2g}, one batch of {now.batch_size} episodes)"
    )
    for model in models.values():
        for _ in range(3):
            model.train(1, model.batch_size)
    times: dict[str, list[float]] = {name: [] for name in models}
    names = list(models)
    for round_ in range(args.rounds):
        shift = round_ % len(names)
        for name in names[shift:] + names[:shift]:
            start = time.perf_counter()
            models[name].train(1, models[name].batch_size)
            times[name].append(1000 * (time.perf_counter() - start))
    for name, values in times.items():
        print(f"{args.task} {name}: {statistics.median(values):.2f} ms (median of {len(values)})")
    for numerator, denominator in (
        ("EMIX, layer before", "QMIX"),
        ("EMIX, layer now", "QMIX"),
        ("EMIX, layer now", "EMIX, layer before"),
    ):
        ratio = paired_ratio(times[numerator], times[denominator])
        print(f"{args.task} {numerator} / {denominator}: {ratio}")


if __name__ == "__main__":
    main()
