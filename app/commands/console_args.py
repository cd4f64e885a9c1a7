"""The arguments ``serve`` shares with the two processes it starts (``controller``, ``web``),
so that each is defined once and forwarded as given."""

from __future__ import annotations

import argparse

from sessions import DEFAULT_DIR

# (flags, options): the world and the robot, for the controller (and the web's 3-D scene)
WORLD_ARGS: list[tuple[tuple[str, ...], dict]] = [
    (("--scenario",), {"default": "biopsy", "help": "scenario name or TOML (the world)"}),
    (("--params",), {"help": "device parameter TOML"}),
    (("--console-config",), {"help": "TOML overriding console.toml (watchdogs, access, link)"}),
    (
        ("--sessions-dir",),
        {"default": str(DEFAULT_DIR), "help": "session recordings (default: ./recordings)"},
    ),
]
CONTROLLER_ARGS: list[tuple[tuple[str, ...], dict]] = [
    (("--robot",), {"default": "sim", "help": "sim, or tcp://HOST:PORT (the robot bridge)"}),
    (
        ("--camera",),
        {
            "action": "append",
            "default": [],
            "metavar": "NAME=SOURCE",
            "help": "inner=sim|INDEX|FILE|URL, sheath=... (default sim)",
        },
    ),
    (("--seed",), {"type": int, "default": 0, "help": "plant seed of the simulated robot"}),
    (("--record",), {"action": "store_true", "help": "record a session from start-up"}),
]


def add(p: argparse.ArgumentParser, specs: list[tuple[tuple[str, ...], dict]]) -> None:
    for flags, options in specs:
        p.add_argument(*flags, **options)


def forward(args: argparse.Namespace, specs: list[tuple[tuple[str, ...], dict]]) -> list[str]:
    """The command-line words that give another process the same values."""
    out: list[str] = []
    for flags, options in specs:
        name = flags[0]
        value = getattr(args, name[2:].replace("-", "_"))
        if options.get("action") == "store_true":
            out += [name] if value else []
        elif options.get("action") == "append":  # NAME=VALUE: a value may start with "-"
            out += [f"{name}={v}" for v in value]
        elif value is not None:
            out += [f"{name}={value}"]
    return out


def cameras(specs: list[str]) -> dict[str, str]:
    out = {}
    for spec in specs:
        name, _, src = spec.partition("=")
        if name not in ("inner", "sheath") or not src:
            raise ValueError(f"--camera {spec!r}: expected inner=SOURCE or sheath=SOURCE")
        out[name] = src
    return out
