"""Is a local process still running? Its state in ``/proc/<pid>/stat`` (Linux).

The controller's web-link watchdog (watchdogs.py) asks this only once the web process's
heartbeat is late: a web process that was killed or frozen is not running, and the robot holds
at once; one that runs but whose heartbeat thread waits for the interpreter (starved on a busy
machine) is given longer, since busy is not dead.
"""

from __future__ import annotations

# the states of a process that will not send again: stopped (SIGSTOP), stopped by a
# debugger, a zombie (killed, not yet reaped), dead
NOT_RUNNING_STATES = frozenset(b"TtZXx")


def process_running(pid: int | None) -> bool:
    """True if ``pid`` is a process that is scheduled (running or sleeping). False if it is
    gone, stopped, a zombie, unknown (None) or cannot be read (no /proc): the caller then
    takes the silence for death, the safe side."""
    if pid is None or pid <= 0:
        return False
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            stat = f.read(4096)
    except OSError:
        return False
    # "pid (comm) S ...": the command name may hold spaces and parentheses, the state is
    # the field after its last ')'
    end = stat.rfind(b")")
    if end < 0 or end + 2 >= len(stat):
        return False
    return stat[end + 2] not in NOT_RUNNING_STATES
