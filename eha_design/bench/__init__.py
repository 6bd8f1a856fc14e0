"""Benchmarks: timings printed by ``eha-design bench``; they assert nothing about time.

:mod:`.timing` (the record), :mod:`.suite` (one benchmark per pipeline step, the table the
CLI runs), :mod:`.export_step` (the exported controller's step, C and Python).
"""

from .suite import BENCHMARKS, DEFAULT_BENCHMARKS
from .timing import Timing, time_runs

__all__ = ["BENCHMARKS", "DEFAULT_BENCHMARKS", "Timing", "time_runs"]
