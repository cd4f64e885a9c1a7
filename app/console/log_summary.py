"""Repeated log lines are counted, not printed each: a flood (20,000 refused connections, a
file-handle storm) must not fill the disk or bury the one line that matters.

``RepeatSummary`` lets the first of a repeated message through; the same message (logger,
level and template) within ``window_s`` is only counted; the first one after the window
passes with "(and N more like it in the last W s)".
"""

from __future__ import annotations

import logging
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

# the loggers a flood reaches: uvicorn's, asyncio's (accept() errors), websockets' (viser)
FLOODED_LOGGERS = ("uvicorn", "uvicorn.error", "asyncio", "websockets", "websockets.server")


@dataclass
class _Seen:
    since_s: float
    suppressed: int = 0


class RepeatSummary(logging.Filter):
    def __init__(
        self,
        window_s: float = 10.0,
        max_kinds: int = 256,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        super().__init__()
        self.window_s, self.max_kinds, self.clock = window_s, max_kinds, clock
        self._seen: OrderedDict[tuple[str, int, str], _Seen] = OrderedDict()

    def filter(self, record: logging.LogRecord) -> bool:
        key = (record.name, record.levelno, str(record.msg))
        now, seen = self.clock(), self._seen.get(key)
        if seen is not None and now - seen.since_s < self.window_s:
            seen.suppressed += 1
            return False
        self._seen[key] = _Seen(now)
        self._seen.move_to_end(key)
        while len(self._seen) > self.max_kinds:  # bounded, whatever the flood's variety
            self._seen.popitem(last=False)
        if seen is not None and seen.suppressed:
            note = f" (and {seen.suppressed} more like it in the last {self.window_s:.0f} s)"
            record.msg = str(record.msg) + note.replace("%", "%%")
        return True


# what a client sent wrong, which uvicorn logs with the exception's traceback although the
# line says it all (the connection is closed 1007 either way): the line stays, the trace goes
CLIENT_FAULTS = frozenset({"Invalid UTF-8 sequence received from client."})


class ClientFaultWithoutTraceback(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        if str(record.msg) in CLIENT_FAULTS:
            record.exc_info, record.exc_text = None, None
        return True


def summarise_repeats(window_s: float = 10.0) -> RepeatSummary:
    """Install one ``RepeatSummary`` on the loggers floods reach (after uvicorn configured
    its logging: filters on a logger see the records logged to it), after the filter that
    keeps a client's fault to its one line."""
    summary = RepeatSummary(window_s)
    for name in FLOODED_LOGGERS:
        logging.getLogger(name).addFilter(ClientFaultWithoutTraceback())
        logging.getLogger(name).addFilter(summary)
    return summary
