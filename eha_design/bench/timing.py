"""A timing record of repeated runs; benchmarks print these, nothing asserts them."""

from __future__ import annotations

import statistics
import time
from dataclasses import dataclass
from typing import Callable


@dataclass(frozen=True)
class Timing:
    """Wall-clock times of repeated runs of one task [s]."""

    name: str
    runs: tuple[float, ...]
    note: str = ""

    @property
    def median(self) -> float:
        return statistics.median(self.runs)

    def line(self) -> str:
        r = ", ".join(f"{t:.3f}" for t in self.runs)
        return f"{self.name}: median {self.median:.3f} s over {len(self.runs)} runs ({r}){'; ' + self.note if self.note else ''}"


def time_runs(name: str, fn: Callable[[], object], repeat: int, setup: Callable[[], None] | None = None,
              note: str = "") -> Timing:
    """Run ``fn`` ``repeat`` times (``setup`` before each, untimed)."""
    runs = []
    for _ in range(repeat):
        if setup is not None:
            setup()
        t0 = time.perf_counter()
        fn()
        runs.append(time.perf_counter() - t0)
    return Timing(name, tuple(runs), note)
