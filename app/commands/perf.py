"""``microneuro perf``: medians and p99 of each pipeline stage, measured in one run."""

from __future__ import annotations

import argparse
import json
import platform

from app.perf.robot_sections import robot_sections
from app.perf.servo_sections import servo_sections
from app.perf.session_section import session_section
from app.perf.vision_sections import vision_sections
from robot.params import load


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("perf", help="time each pipeline stage (median and p99)")
    p.add_argument("--cycles", type=int, default=1000, help="timed cycles per stage")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.add_argument("--params", help="device parameter TOML")
    p.add_argument(
        "--serve",
        action="store_true",
        help="instead: the console with 3 browser clients (chromium + Playwright)",
    )
    p.add_argument("--seconds", type=float, default=20.0, help="--serve: measured duration")
    p.add_argument("--no-scene", action="store_true", help="--serve: without the 3-D scene (viser)")
    p.add_argument("--clients", type=int, default=3, help="--serve: browser pages")
    p.add_argument(
        "--ws-clients",
        type=int,
        help="--serve: this many page-like WebSocket clients instead of browsers (e.g. 200)",
    )
    p.add_argument("--console-config", help="--serve: console.toml overrides for serve")
    p.add_argument(
        "--idle-connections",
        type=int,
        help="--serve: this many token-less idle connections held open while the token "
        "holder's page, /api/health and E-STOP are timed (e.g. 20000)",
    )
    p.add_argument(
        "--ipc",
        action="store_true",
        help="the controller -> web link candidates (zmq, pipe, shared memory) measured",
    )
    p.add_argument(
        "--soak",
        action="store_true",
        help="instead: minutes of mixed teleop and servo, 3 clients, injected faults",
    )
    p.add_argument("--minutes", type=float, default=10.0, help="--soak: duration")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    if args.cycles < 1:
        raise ValueError("--cycles must be at least 1")
    params = load(args.params)
    if args.ipc:
        from app.perf.ipc_section import ipc_benchmark

        res = ipc_benchmark()
        if args.json:
            print(json.dumps(res, indent=2))
        else:
            for kind, row in res.items():
                print(f"{kind:5s} " + ", ".join(f"{k} {v:.3f}" for k, v in row.items()))
        return 0
    if args.soak:
        from app.perf.soak import soak_benchmark

        res = soak_benchmark(params, args.minutes)
        if args.json:
            print(json.dumps(res, indent=2))
        else:
            for k, v in res.items():
                print(f"{k:28s} {v:.3f}" if isinstance(v, float) else f"{k:28s} {v}")
        return 0
    if args.serve:
        from app.perf.serve_section import serve_benchmark
        from app.perf.ws_clients import ws_clients_benchmark

        extra = ("--params", args.params) if args.params else ()
        if args.console_config:
            extra += ("--console-config", args.console_config)
        counts = (args.ws_clients, args.idle_connections)
        if args.clients < 1 or any(n is not None and n < 1 for n in counts):
            raise ValueError("--clients, --ws-clients and --idle-connections must be at least 1")
        if args.idle_connections is not None:
            from app.perf.idle_flood import idle_flood_benchmark

            res = idle_flood_benchmark(args.idle_connections, args.seconds, extra)
        elif args.ws_clients is not None:
            res = ws_clients_benchmark(args.ws_clients, args.seconds, extra)
        else:
            res = serve_benchmark(args.seconds, args.clients, not args.no_scene, extra)
        if args.json:
            print(json.dumps(res, indent=2))
        else:
            for k, v in res.items():
                print(f"{k:20s} {v:.2f}" if isinstance(v, float) else f"{k:20s} {v}")
        return 0
    recording, recording_figures = session_section(params, args.cycles)
    timings = (
        robot_sections(params, args.cycles)
        + vision_sections(params, args.cycles)
        + servo_sections(params, args.cycles)
        + recording
    )
    by_name = {t.name: t for t in timings}
    fast, naive = (
        by_name["mpc: solve (numpy QP + DAQP)"],
        by_name["mpc: naive (Opti rebuilt each step)"],
    )
    ratio = naive.median_ms / fast.median_ms
    before = by_name["mpc: before (CasADi + conic)"]
    from app.perf.servo_sections import mpc_same_qp

    same = mpc_same_qp(params)
    if args.json:
        print(
            json.dumps(
                {
                    "machine": platform.platform(),
                    "timings": [t.as_dict() for t in timings],
                    "recording": recording_figures,
                    "mpc": {
                        "naive_ratio": ratio,
                        "before_ratio": before.median_ms / fast.median_ms,
                        **same,
                    },
                },
                indent=2,
            )
        )
        return 0
    print(f"{'stage':38s} {'n':>6s} {'median ms':>10s} {'p99 ms':>10s}")
    for t in timings:
        print(t.row())
    print(f"naive MPC (rebuilt every step) / built once: {ratio:.1f}x (medians, same run)")
    print(f"MPC before (CasADi + conic) / now: {before.median_ms / fast.median_ms:.1f}x")
    for k, v in same.items():
        print(f"{k}: {v:.2e}")
    for k, v in recording_figures.items():
        print(f"{k}: {v:.3f}")
    return 0
