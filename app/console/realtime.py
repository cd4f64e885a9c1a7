"""Scheduling the control loop's thread ahead of everything else on the machine.

Nice values alone do not do it: Linux's autogroup scheduler shares the CPU fairly between
sessions first, and a browser (its own session) then takes its share whatever the loop's nice
value. So, as ros2_control does for its controller thread, the loop asks for a real-time
policy (``SCHED_FIFO``) and falls back to a raised nice value when it may not (not root, no
CAP_SYS_NICE, not Linux). The kernel's real-time throttling (95 % by default) and the loop's
sleep after an overrun keep a runaway loop from starving the machine.
"""

from __future__ import annotations

import ctypes
import faulthandler
import gc
import os
import sys

import cv2
from threadpoolctl import threadpool_limits


def prioritise_this_process(nice: int) -> str:
    """Give this process's session (its autogroup) ``nice`` against the other sessions on
    the machine, the browsers included. A thread that holds the GIL and is preempted by a
    browser stalls the real-time loop thread too (priority inversion); with the console ahead
    of the browsers that is rare. ``serve`` starts the controller and the web process each in
    a session of its own, so this lifts them alone: in the terminal's session it lifted
    whatever else ran there too (two CPU-bound processes beside ``serve`` then starved the
    browser's pages of the CPU for minutes). Best effort: Linux only, lowering needs root or
    CAP_SYS_NICE."""
    try:
        with open("/proc/self/autogroup", "w") as f:
            f.write(str(nice))
        return f"autogroup nice {nice}"
    except OSError:
        return "autogroup unchanged"


# the GIL switch interval (5 ms by default): a thread waiting for the GIL (the control loop,
# the web process's receive thread and event loop) gets it back within this, not 5 ms later
GIL_SWITCH_S = 0.0005


def shorten_gil_switch() -> None:
    sys.setswitchinterval(min(sys.getswitchinterval(), GIL_SWITCH_S))


def freeze_startup_heap() -> None:
    """Move everything built at start-up (the libraries, meshes, solvers: ~80,000 objects in
    the controller) out of the garbage collector's reach, once, before the loop runs. A full
    collection walked all of them while holding the GIL: 25 ms in the controller on an idle
    machine, most of a 33 ms period; after the freeze the same collection takes 0.1 ms.
    Objects made later are collected as ever."""
    gc.collect()
    gc.freeze()


# <sys/mman.h>: the pages mapped now, and those mapped later
MCL_CURRENT, MCL_FUTURE = 1, 2


def lock_this_process_in_memory() -> str:
    """Keep every page of this process in RAM (``mlockall``), as the ROS 2 real-time examples
    (``minimal_memory_lock``) and the Linux real-time guides do for a control process. Why: a
    priority does not help a thread that waits on the disk. This machine's kernel evicts file
    pages (the libraries' code) with 22 GB free, and a tick that touched an evicted page
    waited for it: the loop woke 50 ms late on an idle machine, and the robot bridge's state,
    waiting unread meanwhile, aged past its 100 ms bound (an E-STOP with no fault). Locking
    costs the pages the process maps, ~0.5-1 GB here, shared libraries counted once for all
    processes. Best effort: it needs root, CAP_IPC_LOCK or a large enough RLIMIT_MEMLOCK;
    returns what was applied, in words. Not inherited by child processes."""
    if not sys.platform.startswith("linux"):
        return "memory not locked (Linux only)"
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
        return f"memory not locked ({os.strerror(ctypes.get_errno())})"
    return "memory locked"


def prioritise_this_thread(fifo_priority: int, nice: int) -> str:
    """Raise the calling thread's priority; returns what was applied, in words."""
    if fifo_priority > 0 and hasattr(os, "sched_setscheduler"):
        try:  # pid 0: the calling thread on Linux
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(fifo_priority))
            return f"SCHED_FIFO priority {fifo_priority}"
        except OSError:  # PermissionError included
            pass
    try:
        os.setpriority(os.PRIO_PROCESS, 0, nice)
        return f"nice {nice} (no real-time scheduling allowed)"
    except (OSError, AttributeError):
        return "normal priority (neither real-time scheduling nor a raised nice value allowed)"


def prioritise_every_thread(fifo_priority: int) -> str:
    """Put every thread of this process still at the normal policy at ``fifo_priority``;
    threads started later inherit their creator's policy (glibc's default), so those the
    main thread starts get it too. Why: under the GIL a thread that holds it is on the loop's
    critical path. A normal-priority thread (the link's request reader, the tag overlay, the
    recorder, ZMQ's I/O thread) preempted by an ordinary process while it holds the GIL, or
    a lock the loop takes, stalls the real-time loop until the scheduler runs it again:
    priority inversion. Real-time below the loop, such a thread is never preempted by
    anything but the controller's own higher threads. Best effort, like the loop's."""
    if fifo_priority <= 0 or not hasattr(os, "sched_setscheduler"):
        return "other threads at normal priority"
    raised = 0
    for tid in map(int, os.listdir("/proc/self/task")):
        try:
            if os.sched_getscheduler(tid) == os.SCHED_OTHER:
                os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(fifo_priority))
                raised += 1
        except OSError:  # gone meanwhile, or real-time not allowed
            return "other threads at normal priority (no real-time scheduling allowed)"
    return f"other threads SCHED_FIFO priority {fifo_priority} ({raised} at start)"


def single_threaded_native_libraries() -> None:
    """OpenBLAS (numpy) and OpenCV compute on the calling thread only. Their worker pools
    would be threads outside the priority scheme above (a real-time thread then waits on a
    worker an ordinary process preempted), and both pools spin while they wait for work,
    which at a real-time priority takes a core from everything else. On two cores shared
    with the loop a second worker buys nothing anyway."""
    cv2.setNumThreads(0)  # 0: OpenCV's functions run sequentially, no pool
    threadpool_limits(1)


def report_if_stopping_takes(seconds: float) -> None:
    """Called when a process begins to stop: if it is still stopping ``seconds`` later, every
    thread's stack goes to stderr, so a shutdown that hangs says where (``serve`` kills it
    when its own wait runs out)."""
    faulthandler.dump_traceback_later(seconds, exit=False, file=sys.stderr)
