"""The control loop's deadlines: how many it missed, and what each late tick was made of.

A tick that ends k periods past its deadline misses k of them (a late tick counts once however
late it is would hide a long stall). Each late tick is also kept, split into how late the loop
thread woke (the scheduler, the host or another thread holding the GIL kept it from running)
and how long its own work ran, so that a miss says where it came from.
"""

from __future__ import annotations

import collections
import threading
from dataclasses import asdict, dataclass, field


@dataclass(frozen=True)
class LateTick:
    tick: int  # the loop's tick count when it ended
    late_ms: float  # past its deadline
    woke_ms: float  # how late the thread woke for it
    ran_ms: float  # how long the tick's own work ran


@dataclass
class Deadlines:
    period_s: float
    keep: int = 8  # the newest late ticks kept
    missed: int = 0
    late_max_s: float = 0.0  # the latest any tick ended past its deadline (0: none was)
    _recent: collections.deque = field(init=False)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def __post_init__(self) -> None:
        self._recent = collections.deque(maxlen=self.keep)

    def late(self, tick: int, late_s: float, woke_s: float, ran_s: float) -> None:
        """A tick ended ``late_s`` > 0 past its deadline."""
        with self._lock:
            self.missed += int(late_s // self.period_s) + 1
            self.late_max_s = max(self.late_max_s, late_s)
            self._recent.append(LateTick(tick, late_s * 1e3, woke_s * 1e3, ran_s * 1e3))

    def recent(self) -> list[dict]:
        with self._lock:
            return [asdict(t) for t in self._recent]
