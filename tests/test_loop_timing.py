"""The control loop's timing: real-time scheduling, the tick's parts (the simulator's,
the controller's own), deadlines missed counted by lateness, a late tick's CPU time split
(the collector, the kernel, the host's steal), and /api/health's tick figures."""

from __future__ import annotations

import time

import numpy as np
import pytest
from helpers import wait_for

from app.console.factory import build_console
from robot.params import RobotParams
from servo.scenarios.schema import load_scenario


def test_the_loop_thread_asks_for_real_time_scheduling(params: RobotParams) -> None:
    console = build_console(params, load_scenario("static"))  # its thread: the real clock
    console.loop.start()
    try:
        time.sleep(0.2)
    finally:
        console.loop.stop()
    assert console.loop.scheduling.startswith(("SCHED_FIFO", "nice", "normal"))
    texts = [e.text for e in console.loop.audit.entries()]
    assert f"control loop scheduling: {console.loop.scheduling}" in texts


def test_the_tick_s_simulator_part_is_told_apart(params: RobotParams) -> None:
    """With a simulated robot and camera, each tick's time holds the plant's step and the wait
    for the rendered frame: the controller's own compute (``TickTimes.controller_tick_ms``, and its
    pair in /api/health) is the tick's less those, never more."""
    from app.console.link import health_of

    console = build_console(params, load_scenario("static"))  # its thread: the real clock
    loop = console.loop
    loop.start()
    try:
        assert wait_for(lambda: loop.ticks >= 30, timeout=60.0)
    finally:
        loop.stop()
    total, own = loop.tick_times.tick_ms(), loop.tick_times.controller_tick_ms()
    assert np.all(np.isfinite(total + own))
    assert 0.0 < own[0] < total[0]  # the plant's step alone is a millisecond
    health = health_of(loop)
    assert (health["controller_tick_median_ms"], health["tick_median_ms"]) == (own[0], total[0])


def test_a_late_tick_misses_one_deadline_per_period_and_is_named_with_its_parts() -> None:
    from app.console.deadlines import Deadlines
    from app.console.tick_usage import ThreadUsage

    d = Deadlines(period_s=0.1, keep=2)
    d.ended(4, -0.02, woke_s=0.0, ran_s=0.01)  # in time: nothing missed
    d.ended(5, 0.05, woke_s=0.04, ran_s=0.02)  # within one period late: one deadline
    d.ended(9, 0.25, woke_s=0.0, ran_s=0.3)  # two and a half periods: three
    used = ThreadUsage(0.004, 0.001, 12, collector_s=0.0005, full_collections=0)
    d.ended(12, 0.01, woke_s=0.0, ran_s=0.11, used=used, simulator_s=0.002)
    assert d.missed == 5 and d.late_max_s == 0.25
    assert [t["tick"] for t in d.recent()] == [9, 12]  # the newest two kept
    late = d.recent()[0]
    assert (late["late_ms"], late["woke_ms"], late["ran_ms"]) == (250.0, 0.0, 300.0)
    assert late["stolen_ms"] >= 0.0
    assert late["cpu_ms"] is None  # not told: not made up
    # of its 110 ms the loop thread computed 4, the simulator took 2: it waited the rest
    newest = d.recent()[1]
    assert (newest["cpu_ms"], newest["simulator_ms"]) == pytest.approx((4.0, 2.0))
    assert (newest["system_ms"], newest["collector_ms"]) == pytest.approx((1.0, 0.5))
    assert (newest["faults"], newest["full_collections"]) == (12, 0)


def test_a_tick_s_usage_names_the_collector_and_the_kernel() -> None:
    """What a late tick's record splits its CPU time by: a full collection is seen however
    short, fresh memory shows as page faults and kernel time (where the platform tells them
    per thread), and the collector's clock leaves gc.callbacks when detached."""
    import gc

    from app.console.tick_usage import CollectorClock, ThreadUsage

    clock = CollectorClock()
    clock.attach()
    try:
        before = ThreadUsage.now(clock)
        gc.collect()
        pages = np.ones(64 * 2**20 // 8)  # 64 MiB, touched: 16,384 fresh pages
        used = ThreadUsage.now(clock).since(before)
    finally:
        clock.detach()
    assert clock not in gc.callbacks
    assert used.full_collections == 1 and used.collector_s > 0.0
    # the kernel's part is the scheduler tick's sampled split of the same total: equal to
    # it, when every sample fell in the kernel, but for rounding
    assert used.cpu_s + 1e-9 >= (used.system_s or 0.0) >= 0.0
    if used.faults is not None:  # Linux: at least one fault per 2 MiB (huge pages), as a floor
        assert used.faults >= 32 and used.system_s > 0.0
    del pages
    gc.collect()
    assert ThreadUsage.now(clock).since(before).full_collections == 1  # detached: not counted


def test_a_miss_the_host_s_steal_explains_is_told_apart(monkeypatch) -> None:
    """A tick late by less than the CPU time the hypervisor took meanwhile is the host's
    (``missed_host``); one late by more is counted as the loop's own."""
    from app.console import deadlines

    steal = iter([0.0, 0.03, 0.031, 0.231])  # read at start-up, then once a tick
    monkeypatch.setattr(deadlines, "host_cpu", lambda: deadlines.HostCpu(0.0, next(steal)))
    d = deadlines.Deadlines(period_s=0.1)
    d.ended(1, 0.02, woke_s=0.0, ran_s=0.12)  # 20 ms late, 30 ms stolen: the host's
    d.ended(2, 0.05, woke_s=0.0, ran_s=0.15)  # 50 ms late, 1 ms stolen: the loop's
    d.ended(3, 0.15, woke_s=0.0, ran_s=0.25)  # two periods late, 200 ms stolen: the host's
    assert d.missed == 4 and d.missed_host == 3


def test_the_hosts_steal_is_read_from_proc_stat(tmp_path) -> None:
    from app.console.deadlines import host_cpu

    stat = tmp_path / "stat"
    stat.write_text("cpu  100 0 50 800 10 0 5 35 0 0\ncpu0 50 0 25 400 5 0 2 18 0 0\n")
    cpu = host_cpu(str(stat))
    assert cpu is not None and cpu.total_s == 10.0 and cpu.steal_s == 0.35
    stat.write_text("cpu  100 0 50\n")  # too few fields: unknown, not a wrong figure
    assert host_cpu(str(stat)) is None and host_cpu(str(tmp_path / "none")) is None


@pytest.mark.parametrize("n", [1, 2, 3, 7, 100, 900])
def test_the_tick_figures_read_as_numpy_s_median_and_99th_percentile(n: int) -> None:
    """/api/health's tick median and p99 come from one sort (the link publishes them at the
    loop's rate): the same numbers np.median and np.percentile give."""
    from app.console.deadlines import _median_p99_ms

    seconds = np.random.default_rng(n).random(n) * 0.01
    expected = (np.median(seconds) * 1e3, np.percentile(seconds, 99) * 1e3)
    assert np.allclose(_median_p99_ms(seconds), expected, rtol=0, atol=1e-12)
