"""Timing helpers: run a callable many times and summarise the samples."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np


@dataclass(frozen=True)
class Timing:
    name: str
    n: int
    median_ms: float
    p99_ms: float
    mean_ms: float

    def row(self) -> str:
        return f"{self.name:38s} {self.n:6d} {self.median_ms:10.4f} {self.p99_ms:10.4f}"

    def as_dict(self) -> dict[str, float | int | str]:
        return asdict(self)


def time_call(name: str, fn: Callable[[], object], n: int = 1000, warmup: int = 20) -> Timing:
    for _ in range(warmup):
        fn()
    samples = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter()
        fn()
        samples[i] = time.perf_counter() - t0
    ms = samples * 1e3
    return Timing(name, n, float(np.median(ms)), float(np.percentile(ms, 99)), float(ms.mean()))
