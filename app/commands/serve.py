"""``microneuro serve``: the console as two supervised processes.

- ``microneuro controller``: the robot driver, cameras, vision, servoing, safety, watchdogs,
  lease and recorder, at real-time priority; nothing a browser sends runs on its time.
- ``microneuro web``: the backend, the page and the 3-D scene (no robot state).

``serve`` starts the controller and the web process together (the web process waits for the
controller's answer), prints the page's address once both answer, and watches both: a web
process that dies is restarted (at most ``[link] web_restarts_per_minute``), and its pages
reconnect; the robot holds meanwhile (the controller's web-link watchdog). A controller that
dies is reported and not restarted: the pages show "controller down", and a bridged robot's
own 200 ms hold applies. Ctrl-C or SIGTERM stops the web process, then the controller (which
closes the session file).
"""

from __future__ import annotations

import argparse

from app.commands import console_args
from app.commands.web import WEB_ARGS


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("serve", help="start the console (simulated robot by default)")
    console_args.add(p, console_args.WORLD_ARGS + console_args.CONTROLLER_ARGS + WEB_ARGS[:-1])
    p.add_argument("--ipc", help="the IPC directory (default: a new private temporary one)")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from app.console.supervisor import Supervisor

    return Supervisor(args).run()
