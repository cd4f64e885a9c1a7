"""Is a local process still running? Its state in ``/proc/<pid>/status`` (Linux).

The controller's web-link watchdog (watchdogs.py) asks this only once the web process's
heartbeat is late: a web process that was killed or frozen is not running, and the robot holds
at once; one that runs but whose heartbeat thread waits for the interpreter (starved on a busy
machine) is given longer, since busy is not dead.

A killed process is not a zombie at once: it must be scheduled to act on the signal and tear
itself down, which beside two CPU-bound processes took 8-20 ms here (a 400 MB Python process;
0.4 ms idle), and all that while its state reads "R". The signal itself is pending from the
moment ``kill`` returns, so a process with SIGKILL or SIGSTOP pending counts as not running.
"""

from __future__ import annotations

import signal

# the states of a process that will not send again: stopped (SIGSTOP), stopped by a
# debugger, a zombie (killed, not yet reaped), dead
NOT_RUNNING_STATES = frozenset("TtZXx")
# ... and the signals that, pending, make it one of those the next time it runs
_ENDING_SIGNALS_MASK = (1 << (signal.SIGKILL - 1)) | (1 << (signal.SIGSTOP - 1))


def process_running(pid: int | None) -> bool:
    """True if ``pid`` is a process that is scheduled (running or sleeping) with no SIGKILL
    or SIGSTOP pending. False if it is gone, stopped, a zombie, about to be one of those,
    unknown (None) or cannot be read (no /proc): the caller then takes the silence for
    death, the safe side."""
    if pid is None or pid <= 0:
        return False
    try:
        with open(f"/proc/{pid}/status", encoding="ascii", errors="replace") as f:
            status = f.read(8192)
    except OSError:
        return False
    fields = dict(line.partition(":")[::2] for line in status.splitlines())
    try:
        state = fields["State"].strip()[0]
        pending = int(fields["ShdPnd"], 16) | int(fields["SigPnd"], 16)
    except (KeyError, IndexError, ValueError):  # not the format this was written for
        return False
    return state not in NOT_RUNNING_STATES and not pending & _ENDING_SIGNALS_MASK
