"""The ``microneuro`` command line. Each subcommand lives in app/commands/ and registers
itself with ``add_parser(subparsers)``; its handler returns the process exit code."""

from __future__ import annotations

import argparse
import importlib
import importlib.metadata
import sys
from collections.abc import Sequence

from robot.bridge import BridgeError
from servo.camera.sources import CameraError

# one module per subcommand in app/commands/, each with add_parser(subparsers)
COMMAND_MODULES = (
    "bench",
    "calibrate",
    "controller",
    "demo",
    "params_cmd",
    "perf",
    "serve",
    "sessions_cmd",
    "virtual_robot",
    "web",
)
COMMANDS = tuple(importlib.import_module(f"app.commands.{m}") for m in COMMAND_MODULES)


def version() -> str:
    try:
        return importlib.metadata.version("microneuro-console")
    except importlib.metadata.PackageNotFoundError:  # run from a source tree, not installed
        return "(not installed)"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="microneuro",
        description="MicroNeuro Console: teleoperation and visual servoing of a dual-segment "
        "flexible neuro-endoscope, in simulation or on the real robot.",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module in COMMANDS:
        module.add_parser(sub)
    for command in sub.choices.values():  # every --help shows the defaults
        command.formatter_class = argparse.ArgumentDefaultsHelpFormatter
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.handler(args) or 0)
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # output piped into head & co.
        sys.stderr.close()
        return 0
    except (ValueError, CameraError, BridgeError, OSError) as err:
        # bad files and inputs, a camera or robot that is not there, a busy port: one line
        print(f"microneuro {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
