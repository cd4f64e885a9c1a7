"""``microneuro web``: the web process (FastAPI backend, the surgeon's page, the 3-D scene)
attached to a running controller over its IPC directory. ``microneuro serve`` starts it; a
web process started by hand reattaches to the controller the same way."""

from __future__ import annotations

import argparse

from app.commands import console_args

WEB_ARGS: list[tuple[tuple[str, ...], dict]] = [
    (("--host",), {"default": "127.0.0.1"}),
    (("--port",), {"type": int, "default": 8000}),
    (("--viser-port",), {"type": int, "default": 8080}),
    (("--token",), {"help": "the access token (default: a random one, printed)"}),
    (
        ("--allow-origin",),
        {
            "action": "append",
            "default": [],
            "metavar": "ORIGIN",
            "help": "another browser origin allowed to open the WebSocket (e.g. https://host:port)",
        },
    ),
    (("--scene-images",), {"choices": ["on", "off"], "default": "on"}),
]


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("web", help="the web process alone, attached to a running controller")
    p.add_argument("--ipc", required=True, help="the controller's IPC directory")
    console_args.add(p, console_args.WORLD_ARGS + WEB_ARGS)
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from app.console.web_main import run_web

    return run_web(args)
