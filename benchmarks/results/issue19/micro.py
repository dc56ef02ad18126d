"""The micro-measurements that issue 19's second pass quotes, on simple_spread's shapes.

    python benchmarks/results/issue19/micro.py

Prints, each as a median of repeated calls: the agent's acting step in torch and in numpy
(``AgentSnapshot``) and the snapshot's construction; the previous-action lookup of 2,496 rows in
a transposed view and in a contiguous table; RMSprop's step on the policy's parameters with and
without ``foreach``; numpy's [rows, 64] x [64, 192] product's CPU time against its wall time
(OpenBLAS's second thread, in a process without thread settings); the surprise mixer's
[832, 256] x [256, 256] product; and the surprise term's time inside EMIX's training loop.
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import time
import warnings
from collections.abc import Callable

import torch as th
import torch.nn.functional as F

BLAS = """
import time
import numpy as np
weight = np.random.default_rng(0).random((64, 192), dtype=np.float32)  # AgentSnapshot's layout
for n_rows in (3, 24, 48, 96):
    x = np.random.default_rng(1).random((n_rows, 64), dtype=np.float32)
    for _ in range(200):
        x @ weight
    wall, cpu = time.perf_counter(), time.process_time()
    for _ in range(5000):
        x @ weight
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    print(f"numpy [{n_rows}, 64] x [64, 192]: wall {wall / 5e-3:.1f} us, CPU {cpu / 5e-3:.1f} us")
"""


def median_us(call: Callable[[], object], repeats: int = 2000) -> float:
    """Median microseconds of ``call`` over ``repeats`` calls, after a warm-up."""
    for _ in range(min(200, repeats)):
        call()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        call()
        times.append(time.perf_counter() - start)
    return 1e6 * statistics.median(times)


def main() -> None:
    """Print every figure."""
    th.set_num_threads(1)
    warnings.simplefilter("ignore")
    import sb3_emix.loss as loss
    from sb3_emix import EMIX
    from sb3_emix.policies import AgentSnapshot
    from sb3_emix.presets import make_env

    model = EMIX("MlpPolicy", make_env("simple_spread"), seed=0, device="cpu", learning_starts=10**9)
    agent = model.policy.agent
    obs, prev, hidden = th.randn(1, 3, 18), th.tensor([[0, 1, -1]]), th.zeros(1, 3, agent.hidden_dim)
    snapshot = AgentSnapshot(agent)
    with th.no_grad():
        print(f"acting step, torch: {median_us(lambda: agent.step(obs, prev, hidden)):.0f} us")
    print(f"acting step, numpy snapshot: {median_us(lambda: snapshot.step(obs, prev, hidden)):.0f} us")
    print(f"snapshot construction: {median_us(lambda: AgentSnapshot(agent)):.0f} us")

    weight = agent.fc1.weight.detach()
    table = F.pad(weight[:, 18:23], (1, 0)).t()
    rows = th.randint(0, 6, (32, 26, 3))
    print(f"lookup of 2,496 rows, transposed view: {median_us(lambda: F.embedding(rows, table), 300):.0f} us")
    contiguous = table.contiguous()
    print(f"lookup of 2,496 rows, contiguous: {median_us(lambda: F.embedding(rows, contiguous), 300):.0f} us")

    params = model.policy.online_parameters
    for param in params:
        param.grad = th.randn_like(param)
    for foreach in (False, True):
        optimizer = th.optim.RMSprop(params, lr=5e-4, alpha=0.99, eps=1e-5, foreach=foreach)
        n = sum(p.numel() for p in params)
        print(f"RMSprop step on {n} parameters, foreach={foreach}: {median_us(optimizer.step, 300) / 1000:.2f} ms")

    # In a process without OMP_NUM_THREADS or OPENBLAS_NUM_THREADS, as a user's would run: with
    # either set to 1, OpenBLAS never takes a second thread.
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS")}
    subprocess.run([sys.executable, "-c", BLAS], env=env, check=True)

    a, b = th.randn(832, 256), th.randn(256, 256)
    gemm = median_us(lambda: a @ b, 300)
    print(f"[832, 256] x [256, 256]: {gemm / 1000:.2f} ms, {2 * 832 * 256 * 256 / gemm / 1e3:.0f} GFLOP/s")

    # The surprise term inside the training loop (EMIX's defaults), timed by a shim.
    model.learn(1000)
    surprise_term, spent = loss.surprise_term, []

    def timed(*args: object, **kwargs: object) -> object:
        start = time.perf_counter()
        result = surprise_term(*args, **kwargs)
        spent.append(time.perf_counter() - start)
        return result

    loss.surprise_term = timed
    try:
        steps = []
        for _ in range(40):
            start = time.perf_counter()
            model.train(1, 32)
            steps.append(time.perf_counter() - start)
    finally:
        loss.surprise_term = surprise_term
    print(
        f"EMIX gradient step {1000 * statistics.median(steps):.1f} ms, "
        f"of which the surprise term {1000 * statistics.median(spent):.1f} ms"
    )


if __name__ == "__main__":
    main()
