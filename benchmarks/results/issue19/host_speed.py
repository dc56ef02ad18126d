"""How steady this guest's own speed is: a fixed GEMM and a fixed Python loop, timed 8 times
0.5 s apart on an otherwise idle machine.

    python benchmarks/results/issue19/host_speed.py
"""

from __future__ import annotations

import time

import torch as th


def main() -> None:
    """Print the 8 timings of each."""
    th.set_num_threads(1)
    a, b = th.randn(832, 256), th.randn(256, 256)  # the surprise mixer's state-share product
    gemm, loop = [], []
    for _ in range(8):
        start = time.perf_counter()
        for _ in range(300):
            a @ b
        gemm.append(round(1000 * (time.perf_counter() - start) / 300, 3))
        start = time.perf_counter()
        total = 0
        for i in range(300_000):
            total += i
        loop.append(round(time.perf_counter() - start, 3))
        time.sleep(0.5)
    print(f"GEMM [832, 256] x [256, 256], ms: {gemm}")
    print(f"Python loop of 300,000 additions, s: {loop}")


if __name__ == "__main__":
    main()
