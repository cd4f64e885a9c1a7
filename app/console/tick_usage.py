"""What a tick of the control loop used: the loop thread's CPU time, how much of it the kernel
ran on its behalf, the page faults it took, and the garbage collector's time meanwhile.

A late tick whose thread computed most of its time is told apart by these: the collector
(a full collection holds the GIL, in whichever thread made the allocation that set it off),
the kernel (page faults, memory reclaim: system time) or the tick's own Python (user time,
no faults, no collection).
"""

from __future__ import annotations

import gc
import resource
import time
from dataclasses import dataclass

# Linux's per-thread getrusage (absent elsewhere: then only the thread's CPU time is known)
_RUSAGE_THREAD: int | None = getattr(resource, "RUSAGE_THREAD", None)


class CollectorClock:
    """The garbage collector's running time and its full collections so far, in every thread
    of the process (a ``gc.callbacks`` entry; each collection costs it two clock readings).
    Totals only grow, so a reader takes differences and never resets what another reads."""

    def __init__(self) -> None:
        self.total_s = 0.0
        self.full_collections = 0
        self._started_at = 0.0

    def __call__(self, phase: str, info: dict) -> None:
        if phase == "start":
            self._started_at = time.perf_counter()
            return
        self.total_s += time.perf_counter() - self._started_at
        self.full_collections += info.get("generation") == 2

    def attach(self) -> None:
        if self not in gc.callbacks:
            gc.callbacks.append(self)

    def detach(self) -> None:
        if self in gc.callbacks:
            gc.callbacks.remove(self)


@dataclass(frozen=True)
class ThreadUsage:
    """The calling thread's use of the machine so far, or between two readings (``since``).
    ``system_s`` and ``faults`` are None where the platform does not tell them per thread."""

    cpu_s: float  # user and system time together
    # of cpu_s, the kernel's: page faults, reclaim, system calls. Linux splits a thread's
    # exact run time by how the scheduler's ticks (every 1-10 ms) found it, so this part is
    # sampled: telling for a tick of tens of milliseconds, noise for one of one
    system_s: float | None
    faults: int | None  # page faults, minor and major
    collector_s: float  # the garbage collector's time, any thread's (it holds the GIL)
    full_collections: int

    @staticmethod
    def now(collector: CollectorClock) -> ThreadUsage:
        """One system call: about a microsecond."""
        if _RUSAGE_THREAD is None:
            cpu, system, faults = time.thread_time(), None, None
        else:
            r = resource.getrusage(_RUSAGE_THREAD)
            cpu, system, faults = r.ru_utime + r.ru_stime, r.ru_stime, r.ru_minflt + r.ru_majflt
        return ThreadUsage(cpu, system, faults, collector.total_s, collector.full_collections)

    def since(self, before: ThreadUsage) -> ThreadUsage:
        return ThreadUsage(
            self.cpu_s - before.cpu_s,
            None if self.system_s is None else self.system_s - before.system_s,
            None if self.faults is None else self.faults - before.faults,
            self.collector_s - before.collector_s,
            self.full_collections - before.full_collections,
        )
