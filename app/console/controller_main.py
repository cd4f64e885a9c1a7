"""The controller process: builds the console's robot side, serves the link, runs until
SIGTERM or Ctrl-C (which close the session file properly)."""

from __future__ import annotations

import argparse
import os
import signal
import threading
from pathlib import Path

from app.commands.console_args import cameras
from app.console.config import load_console_config
from app.console.factory import build_console
from app.console.gate import CommandGate
from app.console.ipc import Endpoints
from app.console.ipc_server import ControllerServer
from app.console.link import controller_info
from app.console.realtime import (
    freeze_startup_heap,
    lock_this_process_in_memory,
    prioritise_every_thread,
    report_if_stopping_takes,
)
from app.console.sessions_api import Recording
from app.console.supervisor import READY
from robot.params import load
from servo.scenarios.schema import load_scenario
from sessions.library import SessionLibrary, session_metadata


def prepare_ipc_dir(path: str) -> Path:
    directory = Path(path)
    directory.mkdir(mode=0o700, parents=True, exist_ok=True)
    os.chmod(directory, 0o700)  # the sockets command the robot: this user only
    for name in ("state", "command", "heartbeat"):
        (directory / name).unlink(missing_ok=True)  # a previous controller's sockets
    return directory


def run_controller(args: argparse.Namespace) -> int:
    params = load(args.params)
    scenario = load_scenario(args.scenario)
    config = load_console_config(args.console_config)
    specs = cameras(args.camera)
    console = build_console(params, scenario, specs, args.seed, args.robot, config)
    loop = console.loop
    models = {name: cam.model for name, cam in loop.cameras.items()}
    recording = Recording(
        loop,
        SessionLibrary(Path(args.sessions_dir)),
        lambda note: session_metadata(
            params, scenario, models, f"console {args.robot}", note, args.seed
        ),
        label=scenario.name,
    )
    gate = CommandGate(loop, recording)
    server = ControllerServer(
        loop,
        gate,
        recording,
        controller_info(loop, args.scenario),
        config.link,
        Endpoints(prepare_ipc_dir(args.ipc)),
    )
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    freeze_startup_heap()  # before the loop's first tick
    # after the build, whose pages it locks (the libraries, meshes, solvers), and before the
    # loop; refused (not root, no CAP_IPC_LOCK), the controller runs and the trail says so
    memory = "memory not locked (console.toml [loop] lock_memory)"
    if config.loop.lock_memory:
        memory = lock_this_process_in_memory()
    loop.event("info", f"controller: {memory}")
    # after the build (its seconds of start-up work stay at normal priority), before the
    # loop's and the link's threads, which inherit it and raise their own
    background = prioritise_every_thread(config.loop.background_priority)
    loop.start()
    server.start()
    if args.record:
        print(f"recording to {recording.start()}", flush=True)
    print(f"{READY} ({args.ipc}; {loop.scheduling}; {background}; {memory})", flush=True)
    try:
        while not stop.wait(0.5):
            pass
    finally:  # the loop stops the driver (hold), the session file is closed properly
        report_if_stopping_takes(config.link.stop_report_s)
        server.stop()
        recording.close()
        loop.stop()
    return 0
