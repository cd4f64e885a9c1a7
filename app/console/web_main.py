"""The web process: the backend, the page and the 3-D scene, over a ``RemoteLink`` to the
controller. It holds no robot state: killed or restarted, it changes nothing in the robot but
what the controller's watchdogs decide (HOLD)."""

from __future__ import annotations

import argparse
import os
import signal
from pathlib import Path

from app.console.access import check_port_free, default_origins, make_token
from app.console.config import load_console_config
from app.console.ipc import Endpoints
from app.console.ipc_client import ControllerUnavailable, RemoteLink
from app.console.log_summary import summarise_repeats
from app.console.realtime import (
    freeze_startup_heap,
    prioritise_this_process,
    report_if_stopping_takes,
    shorten_gil_switch,
)
from app.console.scene3d import Scene3D
from app.console.server import create_app, uvicorn_options
from app.console.sessions_api import Replays
from app.console.streams import StreamMonitor
from app.console.supervisor import CONTROLLER_WAIT_ENV, TOKEN_ENV
from app.console.viser_proxy import SceneUpstream
from robot.params import load
from servo.scenarios.schema import load_scenario
from servo.scenarios.world import World
from sessions.library import SessionLibrary


def run_web(args: argparse.Namespace) -> int:
    import uvicorn

    class _StoppingServer(uvicorn.Server):
        def handle_exit(self, sig: int, frame: object) -> None:  # Ctrl-C, SIGTERM
            report_if_stopping_takes(config.link.stop_report_s)
            super().handle_exit(sig, frame)  # type: ignore[arg-type]

    check_port_free(args.host, args.port, "the console", "--port")
    params = load(args.params)
    scenario = load_scenario(args.scenario)
    config = load_console_config(args.console_config)
    try:
        wait_s = float(os.environ.get(CONTROLLER_WAIT_ENV, "30"))
        link = RemoteLink(Endpoints(Path(args.ipc)), config.link, connect_timeout_s=wait_s)
    except ControllerUnavailable as err:
        raise ValueError(str(err)) from None
    replays = Replays(SessionLibrary(Path(args.sessions_dir)))
    scene = Scene3D(
        link, params, World.build(scenario, params), config.scene, "127.0.0.1", args.viser_port
    )
    scene.replay_source = replays.active_replay
    anatomy = config.servo.anatomy
    scene.wall_bounds_mm = (
        anatomy.wall_margin_mm,
        anatomy.wall_slow_mm,
        link.info.sheath_press_mm,  # the controller's, as the page's
    )
    token = args.token or os.environ.get(TOKEN_ENV) or make_token(config.access.token_bytes)
    origins = default_origins(args.host, args.port) | set(args.allow_origin)
    app = create_app(
        link,
        token,
        config,
        SceneUpstream(scene.port, scene.proxy_key),
        replays,
        origins,
        scene_rate=lambda: scene.rate_hz,
        event_loop_beat_s=config.link.heartbeat_period_s,
        hosts={args.host},
    )
    dispatcher = app.state.dispatcher
    scene.refused = lambda text: dispatcher.refusals.audit(link.audit, "?", "scene", text)
    scene.keeping_up = StreamMonitor(link, dispatcher).keeping_up
    # patient images stay out of the 3-D scene with a real camera, unless the operator asks
    dispatcher.scene_images["on"] = args.scene_images == "on"
    scene.images_on = lambda: dispatcher.scene_images["on"]

    shorten_gil_switch()  # the scene's thread must not hold the frames back for 5 ms
    prioritise_this_process(config.loop.process_nice)  # ahead of the browsers, as the controller
    scene.start()
    signal.signal(signal.SIGTERM, lambda *_: signal.raise_signal(signal.SIGINT))
    if not args.token and TOKEN_ENV not in os.environ:
        print(f"MicroNeuro Console: open http://{args.host}:{args.port}/?token={token}", flush=True)
    try:
        server = _StoppingServer(
            uvicorn.Config(app, host=args.host, port=args.port, **uvicorn_options(config))
        )
        summarise_repeats()  # after uvicorn's Config has set its loggers up
        freeze_startup_heap()  # the flood's garbage is collected without walking the libraries
        try:
            server.run()
        except KeyboardInterrupt:  # SIGINT/SIGTERM: uvicorn re-raises it after shutting down
            pass
        if not server.started:
            return 3  # uvicorn's start-up failure (it printed why)
    finally:
        scene.stop()
        link.close()
    return 0
