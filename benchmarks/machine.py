"""This machine's yardstick for the benchmarks' tables: the 10880-point real FFT.

Our 2-core machines ran it 2.5x apart, so every table that reports a time names this
rate beside it, measured in the same run (``../shared/PERFORMANCE.md``).
"""
import time

import numpy as np
import torch


def fft_us_per_row(rows: int, repeats: int = 300) -> float:
    """Median microseconds per row of a 10880-point ``torch.fft.rfft`` over ``rows``
    rows in one call, on one thread (the thread count is restored after)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        x = torch.randn(rows, 10880)
        for _ in range(20):
            torch.fft.rfft(x)
        t = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            torch.fft.rfft(x)
            t.append(time.perf_counter() - t0)
    finally:
        torch.set_num_threads(threads)
    return float(np.median(t)) / rows * 1e6
