"""``microneuro controller``: the controller process (robot driver, cameras, vision, servoing,
safety, watchdogs, lease, recorder), headless, driven over its IPC directory (ipc.py).
``microneuro serve`` starts and supervises one; it can also run alone."""

from __future__ import annotations

import argparse

from app.commands import console_args


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("controller", help="the controller process alone (headless, over IPC)")
    p.add_argument("--ipc", required=True, help="directory for the IPC sockets (created 0700)")
    console_args.add(p, console_args.WORLD_ARGS + console_args.CONTROLLER_ARGS)
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from app.console.controller_main import run_controller

    return run_controller(args)
