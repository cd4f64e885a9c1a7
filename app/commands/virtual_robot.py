"""``microneuro virtual-robot``: the plant simulator behind the robot bridge protocol."""

from __future__ import annotations

import argparse
import time

from robot.params import load
from robot.plant import load_plant_config


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("virtual-robot", help="serve the simulated robot over the TCP bridge")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=9100)
    p.add_argument("--rate", type=float, default=100.0, help="state messages per second")
    p.add_argument("--params", help="device parameter TOML")
    p.add_argument("--plant", help="plant-effect TOML")
    p.add_argument(
        "--scenario",
        default="static",
        help="start where the console's simulation of this scenario starts, in its anatomy "
        "(default: %(default)s)",
    )
    p.add_argument(
        "--realtime-priority",
        type=int,
        default=45,
        help="SCHED_FIFO priority of the simulated robot's threads, as a real robot's "
        "controller runs on its own hardware: below the console loop's 50, above the web "
        "process's heartbeat at 40 (0: normal priority; default: %(default)s)",
    )
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    if not 0 <= args.realtime_priority <= 99:
        raise ValueError(f"--realtime-priority must be 0..99, not {args.realtime_priority}")
    from app.console.realtime import (
        lock_this_process_in_memory,
        prioritise_every_thread,
        shorten_gil_switch,
        single_threaded_native_libraries,
    )
    from robot.virtual_robot import VirtualRobot
    from servo.scenarios.runner import start_q
    from servo.scenarios.schema import load_scenario
    from servo.scenarios.world import walls_of

    params = load(args.params)
    scenario = load_scenario(args.scenario)
    q0, walls = start_q(scenario, params), walls_of(scenario, params)
    plant = load_plant_config(args.plant)
    # A real robot's controller does not share a CPU with the console; this one does, and at
    # normal priority two CPU-bound processes beside it delayed its state past the console's
    # 100 ms bound ("bridge silent for 115-124 ms": an E-STOP with no fault). Raised before
    # the server's threads start, so the session and reader threads inherit the policy.
    shorten_gil_switch()
    single_threaded_native_libraries()
    scheduling = prioritise_every_thread(args.realtime_priority)
    scheduling += ", " + lock_this_process_in_memory()  # its state is never late on the disk
    vr = VirtualRobot(params, plant, args.host, args.port, args.rate, q0=q0, walls=walls).start()
    print(
        f"virtual robot on tcp://{args.host}:{vr.port}, {scheduling} (Ctrl-C stops it)",
        flush=True,
    )
    try:
        while True:
            time.sleep(1.0)
    finally:
        vr.stop()
