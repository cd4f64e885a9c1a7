"""The control loop's deadlines: how many it missed, and what each late tick was made of.

A tick that ends k periods past its deadline misses k of them (a late tick counts once however
late it is would hide a long stall). Each late tick is also kept, split into how late the loop
thread woke (the scheduler, the host or another thread holding the GIL kept it from running)
and how long its own work ran, and with what the host (a virtual machine's hypervisor) took
from the machine meanwhile, so that a miss says where it came from.
"""

from __future__ import annotations

import collections
import threading
from dataclasses import asdict, dataclass, field

import numpy as np

from app.console.tick_usage import ThreadUsage

TICK_WINDOW = 900  # ticks over which the tick time is summarised (30 s at 30 Hz)


@dataclass(frozen=True)
class LateTick:
    tick: int  # the loop's tick count when it ended
    late_ms: float  # past its deadline
    woke_ms: float  # how late the thread woke for it
    ran_ms: float  # how long the tick's own work ran
    stolen_ms: float  # the machine's CPU time its host took since the tick before, all cores
    # of ran_ms: the loop thread's own CPU time (the rest it waited: for the GIL, a lock,
    # the scheduler) and the simulator's part (the plant's step, a simulated frame rendered inline)
    cpu_ms: float | None = None
    simulator_ms: float | None = None
    # of cpu_ms, the kernel's (page faults, reclaim, system calls), and the faults it took
    system_ms: float | None = None
    faults: int | None = None
    # the garbage collector's time during the tick, in any thread (it holds the GIL), and how
    # many of its collections were full ones
    collector_ms: float | None = None
    full_collections: int | None = None


@dataclass
class Deadlines:
    period_s: float
    keep: int = 8  # the newest late ticks kept
    missed: int = 0
    # of those, the ones missed in a tick during which the host (a virtual machine's
    # hypervisor) took at least the tick's lateness from the machine: time nothing inside the
    # machine, no priority or process layout, could have won back
    missed_host: int = 0
    late_max_s: float = 0.0  # the latest any tick ended past its deadline (0: none was)
    _recent: collections.deque = field(init=False)
    _recent_dicts: list[dict] | None = field(default=None, init=False)  # recent(), until one more
    _lock: threading.Lock = field(default_factory=threading.Lock)
    _steal_s: float = field(init=False)  # the host's steal when the last tick ended

    def __post_init__(self) -> None:
        self._recent = collections.deque(maxlen=self.keep)
        cpu = host_cpu()
        self._steal_s = 0.0 if cpu is None else cpu.steal_s

    def ended(
        self,
        tick: int,
        late_s: float,
        woke_s: float,
        ran_s: float,
        used: ThreadUsage | None = None,
        simulator_s: float | None = None,
    ) -> None:
        """A tick ended, ``late_s`` past its deadline (<= 0: in time). Reads /proc/stat (a
        few microseconds, no disk): a late tick says what the host took meanwhile; what the
        loop thread used itself (``used``: its CPU time, the kernel's part, the collector's)
        and the simulator's part (``simulator_s``), where known, say whether it worked or
        waited, and on what."""
        cpu = host_cpu()
        steal_s = self._steal_s if cpu is None else cpu.steal_s
        stolen_s, self._steal_s = steal_s - self._steal_s, steal_s
        if late_s <= 0:
            return
        with self._lock:
            missed = int(late_s // self.period_s) + 1
            self.missed += missed
            if stolen_s >= late_s:
                self.missed_host += missed
            self.late_max_s = max(self.late_max_s, late_s)
            ms = [v * 1e3 for v in (late_s, woke_s, ran_s, stolen_s)]
            self._recent.append(LateTick(tick, *ms, **_parts_ms(used, simulator_s)))
            self._recent_dicts = None

    def recent(self) -> list[dict]:
        """The newest late ticks, as dicts (built once per late tick: the link publishes them
        at the loop's rate, and dataclasses.asdict took a tenth of its time)."""
        with self._lock:
            if self._recent_dicts is None:
                self._recent_dicts = [asdict(t) for t in self._recent]
            return [dict(t) for t in self._recent_dicts]


def _parts_ms(used: ThreadUsage | None, simulator_s: float | None) -> dict:
    """A late tick's parts, in LateTick's fields (None: not known, not made up)."""
    parts: dict = {"simulator_ms": None if simulator_s is None else simulator_s * 1e3}
    if used is not None:
        parts["cpu_ms"] = used.cpu_s * 1e3
        parts["system_ms"] = None if used.system_s is None else used.system_s * 1e3
        parts["faults"] = used.faults
        parts["collector_ms"] = used.collector_s * 1e3
        parts["full_collections"] = used.full_collections
    return parts


class TickTimes:
    """The last ticks' compute times (a ring of ``TICK_WINDOW``; the sleep excluded), and of
    each the simulator's part (the plant's step and a simulated frame rendered inline, what a
    real robot and camera do on their own hardware) and the loop thread's own CPU time (the
    rest of a tick it waited: for the GIL, a lock, the scheduler, a simulated frame)."""

    def __init__(self, window: int = TICK_WINDOW) -> None:
        self._compute_s = np.zeros(window)
        self._simulator_s = np.zeros(window)
        self._cpu_s = np.zeros(window)
        self._n = 0

    def add(self, compute_s: float, simulator_s: float, cpu_s: float) -> None:
        k = self._n % len(self._compute_s)
        self._compute_s[k], self._simulator_s[k], self._cpu_s[k] = compute_s, simulator_s, cpu_s
        self._n += 1

    def tick_ms(self) -> tuple[float, float]:
        """Median and p99 of the ticks' compute times [ms] (read, update, write, publish)."""
        return _median_p99_ms(self._compute_s[: self._filled()])

    def controller_tick_ms(self) -> tuple[float, float]:
        """``tick_ms`` less the simulator's part of each tick: the controller's own compute."""
        n = self._filled()
        return _median_p99_ms(self._compute_s[:n] - self._simulator_s[:n])

    def cpu_ms(self) -> tuple[float, float]:
        """Median and p99 of the loop thread's CPU time per tick [ms] (the simulator's
        included): a p99 of ``tick_ms`` far above this one is waiting, not computing."""
        return _median_p99_ms(self._cpu_s[: self._filled()])

    def _filled(self) -> int:
        return min(self._n, len(self._compute_s))


def _median_p99_ms(seconds: np.ndarray) -> tuple[float, float]:
    if not len(seconds):
        return float("nan"), float("nan")
    # one sort for both, read as np.percentile's linear method reads it: the link's
    # publisher asks at the loop's rate, and np.median with np.percentile took 0.43 ms for
    # the two windows, most of it their overhead on 900 numbers
    ordered = np.sort(seconds)
    at = np.array([0.50, 0.99]) * (len(ordered) - 1)
    below = np.floor(at).astype(int)
    above = np.minimum(below + 1, len(ordered) - 1)
    median_s, p99_s = ordered[below] + (ordered[above] - ordered[below]) * (at - below)
    return float(median_s) * 1e3, float(p99_s) * 1e3


USER_HZ = 100  # /proc/stat's unit: 1/100 s on every Linux architecture the console runs on


@dataclass(frozen=True)
class HostCpu:
    """The machine's CPU time so far, all cores, from /proc/stat: ``steal_s`` is what a
    hypervisor ran elsewhere while this machine's cores had work (a virtual machine's
    lost time: no priority inside the machine wins it back)."""

    total_s: float
    steal_s: float


def host_cpu(stat: str = "/proc/stat") -> HostCpu | None:
    """None where there is no /proc/stat (not Linux)."""
    try:
        with open(stat, "rb") as f:
            fields = f.readline().split()[1:]  # the first line: "cpu", then the sums
    except OSError:
        return None
    ticks = [int(v) for v in fields[:8]]  # user nice system idle iowait irq softirq steal
    if len(ticks) < 8:
        return None
    return HostCpu(sum(ticks) / USER_HZ, ticks[7] / USER_HZ)
