"""``microneuro serve``: the console in one process (loop, backend, 3-D scene)."""

from __future__ import annotations

import argparse

from robot.params import load
from servo.scenarios.schema import load_scenario
from sessions.library import DEFAULT_DIR


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("serve", help="start the console (simulated robot by default)")
    p.add_argument("--scenario", default="biopsy", help="scenario name or TOML (the world)")
    p.add_argument("--params", help="device parameter TOML")
    p.add_argument("--robot", default="sim", help="sim, or tcp://HOST:PORT (the robot bridge)")
    p.add_argument(
        "--camera",
        action="append",
        default=[],
        metavar="NAME=SOURCE",
        help="inner=sim|INDEX|FILE|URL, sheath=... (default sim)",
    )
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--viser-port", type=int, default=8080)
    p.add_argument("--seed", type=int, default=0, help="plant seed of the simulated robot")
    p.add_argument(
        "--sessions-dir",
        default=str(DEFAULT_DIR),
        help="where session recordings go (default: ./recordings)",
    )
    p.add_argument("--record", action="store_true", help="record a session from start-up")
    p.add_argument("--token", help="the access token (default: a random one, printed)")
    p.add_argument(
        "--allow-origin",
        action="append",
        default=[],
        metavar="ORIGIN",
        help="another browser origin allowed to open the WebSocket (e.g. https://host:port)",
    )
    p.add_argument("--console-config", help="TOML overriding console.toml (watchdogs, access)")
    p.add_argument(
        "--viser-proxy",
        action="store_true",
        help="serve the 3-D scene through the backend under /viser (on by default when "
        "--host is not loopback; viser itself always binds to 127.0.0.1)",
    )
    p.set_defaults(handler=run)


def _cameras(specs: list[str]) -> dict[str, str]:
    out = {}
    for spec in specs:
        name, _, src = spec.partition("=")
        if name not in ("inner", "sheath") or not src:
            raise ValueError(f"--camera {spec!r}: expected inner=SOURCE or sheath=SOURCE")
        out[name] = src
    return out


def run(args: argparse.Namespace) -> int:
    import signal
    from pathlib import Path

    import uvicorn

    from app.console.access import default_origins, make_token
    from app.console.config import load_console_config
    from app.console.factory import build_console
    from app.console.scene3d import Scene3D
    from app.console.server import UVICORN_OPTIONS, create_app
    from app.console.sessions_api import SessionControl
    from app.console.streams import StreamMonitor
    from sessions.library import SessionLibrary, session_metadata

    params = load(args.params)
    scenario = load_scenario(args.scenario)
    config = load_console_config(args.console_config)
    cameras = _cameras(args.camera)
    console = build_console(params, scenario, cameras, args.seed, args.robot, config)
    models = {name: cam.model for name, cam in console.loop.cameras.items()}
    sessions = SessionControl(
        console.loop,
        SessionLibrary(Path(args.sessions_dir)),
        lambda note: session_metadata(
            params, scenario, models, f"console {args.robot}", note, args.seed
        ),
        label=scenario.name,
    )
    plant = console.robot.plant if console.robot is not None else None
    scene = Scene3D(console.loop, params, plant, console.world, "127.0.0.1", args.viser_port)
    scene.replay_source = sessions.active_replay
    viser_url = f"http://127.0.0.1:{scene.port}"
    proxied = args.viser_proxy or args.host not in ("127.0.0.1", "localhost")
    token = args.token or make_token(config.access.token_bytes)
    origins = default_origins(args.host, args.port) | set(args.allow_origin)
    app = create_app(
        console.loop,
        token,
        viser_url,
        sessions,
        origins,
        scene.port if proxied else None,
        scene_rate=lambda: scene.rate_hz,
    )
    dispatcher = app.state.dispatcher
    scene.keeping_up = StreamMonitor(console.loop, dispatcher).keeping_up
    # patient images stay out of the unauthenticated 3-D scene with a real camera, unless
    # the operator turns them on
    dispatcher.scene_images["on"] = all(v == "sim" for v in cameras.values())
    scene.images_on = lambda: dispatcher.scene_images["on"]
    console.loop.start()
    scene.start()
    if args.record:
        print(f"recording to {sessions.start()}", flush=True)
    # SIGTERM closes the session file properly, as Ctrl-C does
    signal.signal(signal.SIGTERM, lambda *_: signal.raise_signal(signal.SIGINT))
    print(
        f"MicroNeuro Console: open http://{args.host}:{args.port}/?token={token}  "
        f"(3-D scene {'/viser/ through the backend' if proxied else viser_url})",
        flush=True,
    )
    try:
        uvicorn.run(app, host=args.host, port=args.port, **UVICORN_OPTIONS)
    finally:  # Ctrl-C: uvicorn returns, then the loop holds the robot and everything stops
        console.loop.stop()
        sessions.close()
        scene.stop()
    return 0
