"""``microneuro bench``: the paper's four experiments in simulation, controllers side by side.

Each scenario runs headless (image pipeline included) for every controller and seed; the table
gives medians over seeds next to the paper's reported numbers.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from tqdm import tqdm

from robot.params import load
from servo.scenarios.bench import ScenarioResult, run_scenario
from servo.scenarios.metrics import PAPER
from servo.scenarios.runner import FRAME_S
from servo.scenarios.schema import load_scenario, shipped
from servo.scenarios.world import check_targets


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="run the paper's experiments in simulation")
    p.add_argument("scenarios", nargs="*", help=f"names ({', '.join(shipped())}) or TOML files")
    p.add_argument("--controller", default="mpc,ibvs", help="mpc, ibvs or both (comma list)")
    p.add_argument(
        "--jacobian",
        help="Jacobian update: analytic, blend, broyden, a comma list, or all (default: each "
        "scenario's own)",
    )
    p.add_argument("--seeds", type=int, default=1, help="plant seeds per scenario")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.add_argument("--plots", type=Path, help="write PNG figures here")
    p.add_argument("--short", type=float, help="cut every trial to this many seconds")
    p.add_argument("--params", help="device parameter TOML")
    p.add_argument(
        "--record",
        type=Path,
        metavar="DIR",
        help="record each trial as a session file in DIR (replay it with 'serve --sessions-dir')",
    )
    p.add_argument(
        "--wall-clock",
        action="store_true",
        help="judge a solve late by its measured time (default: a simulated compute time, "
        "so results do not depend on the machine's load)",
    )
    p.add_argument(
        "--jobs",
        type=int,
        default=min(2, os.cpu_count() or 1),
        help="worker processes (runs are deterministic per seed either way)",
    )
    p.set_defaults(handler=run)


def _task(args: tuple) -> ScenarioResult:
    name, ctrl, seed, jacobian, short, params_path, record, wall_clock = args
    scenario, params = load_scenario(name), load(params_path)
    recorders = None
    if record is not None:
        from sessions.bench_record import recorders_in

        update = jacobian or scenario.jacobian.update
        recorders = recorders_in(record, params, scenario, ctrl, update, seed)
    return run_scenario(
        scenario, params, ctrl, seed, jacobian, short, recorders=recorders, wall_clock=wall_clock
    )


def _median(results: list[ScenarioResult]) -> dict[str, float]:
    """Median over seeds of each metric (NaN where no seed has a value)."""
    keys = sorted({k for r in results for k in r.metrics})
    out = {}
    for k in keys:
        vals = np.array([r.metrics.get(k, np.nan) for r in results], float)
        out[k] = float(np.median(vals[np.isfinite(vals)])) if np.isfinite(vals).any() else np.nan
    return out


# the paper's figure that each of our metrics compares with
PAPER_KEY = {
    "rmse_C_px": "rmse_px",
    "rmse_A_px": "rmse_px",
    "rmse_I_px": "rmse_px",
    "rmse_R_px": "rmse_px",
}


def print_table(report: list[dict]) -> None:
    """One row per metric, the controllers (and Jacobian updates) side by side, the paper's
    reported number last."""
    columns = [(r["controller"], r["jacobian"]) for r in report]
    columns = list(dict.fromkeys(columns))
    head = "".join(f"{c + ' (' + j + ')':>22s}" for c, j in columns)
    print(f"{'scenario':9s}{'metric (median over seeds)':30s}{head}{'paper':>10s}")
    for name in dict.fromkeys(r["scenario"] for r in report):
        rows = {(r["controller"], r["jacobian"]): r for r in report if r["scenario"] == name}
        keys = sorted({k for r in rows.values() for k in r["median"]})
        for k in keys:
            cells = "".join(
                f"{rows[c]['median'].get(k, float('nan')) if c in rows else float('nan'):22.2f}"
                for c in columns
            )
            paper = next(iter(rows.values()))["paper"].get(PAPER_KEY.get(k, k))
            print(f"{name:9s}{k:30s}{cells}{'' if paper is None else f'{paper:10.2f}'}")


def run(args: argparse.Namespace) -> int:
    if args.seeds < 1:
        raise ValueError("--seeds must be at least 1")
    names = args.scenarios or shipped()
    controllers = [c.strip() for c in args.controller.split(",") if c.strip()]
    for c in controllers:
        if c not in ("mpc", "ibvs"):
            raise ValueError(f"--controller: unknown controller {c!r} (mpc or ibvs)")
    params = load(args.params)
    for name in names:  # a bad scenario fails before any work starts
        check_targets(load_scenario(name), params)
    updates: list[str | None] = [None]  # None: each scenario's own
    if args.jacobian:
        updates = (
            ["analytic", "blend", "broyden"]
            if args.jacobian == "all"
            else [u.strip() for u in args.jacobian.split(",")]
        )
        for u in updates:
            if u not in ("analytic", "blend", "broyden"):
                raise ValueError(f"--jacobian: unknown update {u!r} (analytic, blend, broyden)")
    tasks = [
        (n, c, seed, u, args.short, args.params, args.record, args.wall_clock)
        for n in names
        for c in controllers
        for u in updates
        for seed in range(args.seeds)
    ]
    if args.jobs < 1:
        raise ValueError("--jobs must be at least 1")
    t0 = time.perf_counter()
    # a progress bar on stderr (the table or the JSON stay alone on stdout); off when piped
    progress = tqdm(
        total=len(tasks), desc="bench", unit="run", file=sys.stderr, leave=False, disable=None
    )
    with progress:
        if args.jobs == 1:
            results = []
            for t in tasks:
                results.append(_task(t))
                progress.update()
        else:
            with ProcessPoolExecutor(args.jobs) as pool:
                results = []
                for r in pool.map(_task, tasks):
                    results.append(r)
                    progress.update()
    wall = time.perf_counter() - t0
    simulated = sum(len(tr.t) for r in results for tr in r.traces.values()) * FRAME_S
    report = []
    for name in names:
        sc = load_scenario(name)
        for ctrl, upd in [(c, u) for c in controllers for u in updates]:
            mine = [
                r
                for r, t in zip(results, tasks, strict=True)
                if t[0] == name and t[1] == ctrl and t[3] == upd
            ]
            row = {
                "scenario": sc.name,
                "controller": ctrl,
                "jacobian": mine[0].jacobian,
                "seeds": args.seeds,
                "median": _median(mine),
                "paper": PAPER.get(sc.name, {}),
            }
            report.append(row)
            if args.plots:
                from app.commands.bench_plots import plot_result

                plot_result(mine[0], sc, args.plots)
    if not args.json:
        print_table(report)
        print(
            f"simulated {simulated:.0f} s in {wall:.0f} s of wall time "
            f"({simulated / wall:.1f}x real time, {args.jobs} job(s))"
        )
    if args.json:
        print(
            json.dumps(
                {"simulated_s": simulated, "wall_s": wall, "jobs": args.jobs, "results": report},
                indent=2,
            )
        )
    return 0
