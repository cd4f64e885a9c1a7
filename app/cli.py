"""The ``microneuro`` command line. Each subcommand lives in app/commands/ and registers
itself with ``add_parser(subparsers)``; its handler returns the process exit code."""

from __future__ import annotations

import argparse
import importlib
import importlib.metadata
import sys
from collections.abc import Sequence

from robot.bridge import BridgeError
from servo.camera import CameraError

# one module per subcommand in app/commands/, each with add_parser(subparsers): the command's
# name -> its module. Only the command being run is imported (`serve` starts in a fraction of
# the time it takes to import every command's dependencies); --help imports them all.
COMMAND_MODULES = {
    "bench": "bench",
    "calibrate": "calibrate",
    "controller": "controller",
    "demo": "demo",
    "params": "params_cmd",
    "perf": "perf",
    "serve": "serve",
    "sessions": "sessions_cmd",
    "virtual-robot": "virtual_robot",
    "web": "web",
}


def version() -> str:
    try:
        return importlib.metadata.version("microneuro-console")
    except importlib.metadata.PackageNotFoundError:  # run from a source tree, not installed
        return "(not installed)"


def build_parser(argv: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """The parser with every command, or with only the one ``argv`` names (its first word)."""
    parser = argparse.ArgumentParser(
        prog="microneuro",
        description="MicroNeuro Console: teleoperation and visual servoing of a dual-segment "
        "flexible neuro-endoscope, in simulation or on the real robot.",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    words = list(sys.argv[1:] if argv is None else argv)
    first = words[0] if words else None
    names = [first] if first in COMMAND_MODULES else list(COMMAND_MODULES)
    for name in names:
        importlib.import_module(f"app.commands.{COMMAND_MODULES[name]}").add_parser(sub)
    for command in sub.choices.values():  # every --help shows the defaults
        command.formatter_class = argparse.ArgumentDefaultsHelpFormatter
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser(argv)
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
