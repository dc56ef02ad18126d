"""What bounds QMIX's learner step: the agent's GRU, measured beside the whole step, in turns.

    python benchmarks/results/issue19/gru_bound.py

In one process, 60 rounds, each timing once (rotating order): QMIX's gradient step on simple_spread
(B=32, T=25, N=3, sampling included), the agent's nn.GRU alone on the same shapes ([96, 26, 64]):
forward with autograd and backward (the online agent) plus forward without autograd (the target
agent), and the product [96, 64] x [64, 192] that each GRU step runs. Prints medians, the GRU's
share of the step, and whether oneDNN's fused RNN layer (``aten::mkldnn_rnn_layer``, the kernel
behind torch's CPU LSTM) takes a GRU on this build.
"""

from __future__ import annotations

import statistics
import time
import warnings
from collections.abc import Callable

import torch as th


def median_ms_in_turns(parts: dict[str, Callable[[], object]], rounds: int = 60) -> dict[str, float]:
    """
    Time each part once a round, the order rotating from round to round (after 10 warm-up calls
    each), so that the machine's drift falls alike on all of them.

    :param parts: name -> the call to time
    :param rounds: rounds
    :return: name -> median milliseconds
    """
    for part in parts.values():
        for _ in range(10):
            part()
    times: dict[str, list[float]] = {name: [] for name in parts}
    names = list(parts)
    for round_ in range(rounds):
        for name in names[round_ % len(names) :] + names[: round_ % len(names)]:
            start = time.perf_counter()
            parts[name]()
            times[name].append(time.perf_counter() - start)
    return {name: 1000 * statistics.median(values) for name, values in times.items()}


def main() -> None:
    """Print every figure."""
    th.set_num_threads(1)
    warnings.simplefilter("ignore")
    from sb3_emix import EMIX
    from sb3_emix.presets import make_env

    model = EMIX(
        "MlpPolicy", make_env("simple_spread"), seed=0, device="cpu", learning_starts=32, beta=0.0, n_target_mixers=1
    )
    model.learn(2000)
    gru = th.nn.GRU(64, 64, batch_first=True)
    x = th.randn(96, 26, 64, requires_grad=True)
    h = th.randn(96, 64)
    w = th.randn(192, 64)

    def online_and_target() -> None:
        out, _ = gru(x)
        out.sum().backward()
        with th.no_grad():
            gru(x)

    def step_product() -> None:
        for _ in range(26):
            h @ w.t()

    parts: dict[str, Callable[[], object]] = {
        "QMIX gradient step": lambda: model.train(1, 32),
        "GRU: online forward + backward, target forward": online_and_target,
        "the GRU's 26 step products, forward only": step_product,
    }
    medians = median_ms_in_turns(parts)
    for name, value in medians.items():
        print(f"{name}: {value:.2f} ms")
    product = medians["the GRU's 26 step products, forward only"] / 26
    gflops = 2 * 96 * 64 * 192 / product / 1e6
    print(f"one step product [96, 64] x [64, 192]: {1000 * product:.0f} us, {gflops:.0f} GFLOP/s")
    share = medians["GRU: online forward + backward, target forward"] / medians["QMIX gradient step"]
    print(f"the GRU's share of QMIX's step: {share:.0%}")

    try:
        th.ops.aten.mkldnn_rnn_layer(
            x.detach().transpose(0, 1).contiguous(),
            gru.weight_ih_l0,
            gru.weight_hh_l0,
            gru.bias_ih_l0,
            gru.bias_hh_l0,
            th.zeros(1, 96, 64),
            th.zeros(1, 96, 64),
            False,
            [],
            3,  # ideep::rnn_kind::GRU
            64,
            1,
            True,
            False,
            False,
            False,
        )
        print("oneDNN's fused RNN layer took a GRU")
    except RuntimeError as error:
        print(f"oneDNN's fused RNN layer refused a GRU: {str(error).splitlines()[0]}")


if __name__ == "__main__":
    main()
