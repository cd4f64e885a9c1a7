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
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from tqdm import tqdm

from app.console.config import load_console_config
from robot.params import load
from servo.config import ServoConfig
from servo.scenarios.bench import ScenarioResult, over_seeds, run_scenario
from servo.scenarios.metrics import PAPER
from servo.scenarios.robustness import HEADLINE
from servo.scenarios.schema import Calibration, Scenario, load_scenario, shipped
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
    p.add_argument(
        "--seeds",
        type=parse_seeds,
        help="plant seeds: N (the first N: 0..N-1), A-B (A to B), or a,b,c (default: each "
        "scenario's own 'seeds' list)",
    )
    p.add_argument(
        "--robustness",
        action="store_true",
        help="each plant effect at both ends of its range (servo/scenarios/robustness.toml), "
        "then all at their worst, against the MPC's floors (default: the paper's four); a "
        "sweep: --ray and --out apply, an interrupted run resumes",
    )
    p.add_argument(
        "--ranges", type=Path, help="with --robustness: the effects' ranges (TOML, as shipped)"
    )
    p.add_argument(
        "--sweep",
        type=Path,
        metavar="FILE",
        help="instead: the runs of a sweep file (a grid or a random sample over scenario keys, "
        "controllers and seeds), resumable (docs/servoing.md, Sweeps)",
    )
    p.add_argument(
        "--ray",
        metavar="auto|local|ADDRESS",
        help="with --sweep or --robustness: run on Ray (auto: the running cluster; local: "
        "start one here; ray://HOST:PORT) instead of the local process pool "
        "(pip install -e '.[cluster]')",
    )
    p.add_argument(
        "--out",
        type=Path,
        help="with --sweep or --robustness: a result file per run, the CSV and the plots "
        "(default sweep-NAME, sweep-robustness); runs already there are not run again",
    )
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
        "--console-config",
        type=Path,
        metavar="FILE",
        help="the console's overrides (serve --console-config): the bench runs the servo tick "
        "with its [servo.tick], [servo.watchdogs] and [servo.anatomy] (e.g. rate_hz = 60 for "
        "a 60 Hz camera)",
    )
    p.add_argument(
        "--identify-play",
        action="store_true",
        help="before each trial, identify the sheath cables' play on its plant (a marker taken "
        "around a diamond on a still board) and compensate that instead of the device file's "
        "(every scenario's [calibration] play = 'identified')",
    )
    p.add_argument(
        "--jobs",
        type=int,
        default=min(2, os.cpu_count() or 1),
        help="worker processes (runs are deterministic per seed either way)",
    )
    p.set_defaults(handler=run)


def _servo_config(path: Path | None) -> ServoConfig | None:
    """The servo tick's settings from a console override file (None: servo.toml's)."""
    return None if path is None else load_console_config(path).servo


def identified_play(scenario: Scenario) -> Scenario:
    """``--identify-play``: the scenario with its play identified before each trial."""
    calibration = Calibration(play="identified")
    return scenario.model_copy(update={"calibration": calibration})


def _task(args: tuple) -> ScenarioResult:
    name, ctrl, seed, jacobian, short, params_path, record, wall_clock, config, identify = args
    scenario, params = load_scenario(name), load(params_path)
    if identify:
        scenario = identified_play(scenario)
    recorders = None
    if record is not None:
        from sessions.bench_record import recorders_in

        update = jacobian or scenario.jacobian.update
        recorders = recorders_in(record, params, scenario, ctrl, update, seed)
    return run_scenario(
        scenario,
        params,
        ctrl,
        seed,
        jacobian,
        short,
        recorders=recorders,
        wall_clock=wall_clock,
        config=config,
    )


def run_tasks(fn: Callable[[tuple], ScenarioResult], tasks: list, jobs: int) -> list:
    """``fn`` over ``tasks`` on ``jobs`` worker processes, in order, with a progress bar on
    stderr (the table or the JSON stay alone on stdout; off when piped); ``run`` has checked
    that ``jobs`` is at least 1."""
    progress = tqdm(
        total=len(tasks), desc="bench", unit="run", file=sys.stderr, leave=False, disable=None
    )
    results = []
    with progress:
        if jobs == 1:
            for t in tasks:
                results.append(fn(t))
                progress.update()
        else:
            with ProcessPoolExecutor(jobs) as pool:
                for r in pool.map(fn, tasks):
                    results.append(r)
                    progress.update()
    return results


SEEDS_MAX = 1000


def parse_seeds(text: str) -> list[int]:
    """``--seeds``: ``5`` -> 0..4, ``100-104`` -> 100..104, ``3,7,11`` -> those."""
    try:
        if "," in text:
            seeds = [int(s) for s in text.split(",") if s.strip()]
        elif "-" in text.strip()[1:]:
            a, b = (int(s) for s in text.split("-", 1))
            seeds = list(range(a, b + 1)) if b - a < SEEDS_MAX else []
        else:
            seeds = list(range(int(text))) if int(text) <= SEEDS_MAX else []
    except ValueError:
        raise argparse.ArgumentTypeError(f"not N, A-B or a,b,c: {text!r}") from None
    if not seeds or min(seeds) < 0 or len(seeds) > SEEDS_MAX or len(set(seeds)) < len(seeds):
        raise argparse.ArgumentTypeError(
            f"{text!r}: 1 to {SEEDS_MAX} different seeds, none negative"
        )
    return seeds


# the paper's figure that each of our metrics compares with
PAPER_KEY = {
    "rmse_C_px": "rmse_px",
    "rmse_A_px": "rmse_px",
    "rmse_I_px": "rmse_px",
    "rmse_R_px": "rmse_px",
}


def _cell(row: dict | None, key: str) -> str:
    """``median (worst)`` over the seeds; the value alone for one seed."""
    if row is None or key not in row["median"]:
        return f"{'-':>26s}"
    median, worst = row["median"][key], row["worst"][key]
    if len(row["seeds"]) == 1:
        return f"{median:26.2f}"
    text = f"{median:.2f} ({worst:.2f} s{row['worst_seed'][key]})"
    return f"{text:>26s}"


def print_table(report: list[dict]) -> None:
    """One row per metric, the controllers (and Jacobian updates) side by side, the paper's
    reported number last. Each cell: the median over seeds, then the worst seed's value and
    which seed that was."""
    columns = [(r["controller"], r["jacobian"]) for r in report]
    columns = list(dict.fromkeys(columns))
    head = "".join(f"{c + ' (' + j + ')':>26s}" for c, j in columns)
    names = list(dict.fromkeys(r["scenario"] for r in report))
    w = max(9, *(len(n) + 1 for n in names))  # a scenario's own file may have a long name
    print(f"{'scenario':{w}s}{'metric: median (worst seed)':30s}{head}{'paper':>10s}")
    for name in names:
        rows = {(r["controller"], r["jacobian"]): r for r in report if r["scenario"] == name}
        keys = sorted({k for r in rows.values() for k in r["median"]})
        for k in keys:
            cells = "".join(_cell(rows.get(c), k) for c in columns)
            paper = next(iter(rows.values()))["paper"].get(PAPER_KEY.get(k, k))
            print(f"{name:{w}s}{k:30s}{cells}{'' if paper is None else f'{paper:10.2f}'}")
        for line in alarm_lines(rows.values()):
            print(f"{name:{w}s}{line}")


ALARM_LINES_MAX = 6  # per scenario: the rest are counted


def alarm_lines(rows: Iterable[dict]) -> list[str]:
    """What paused SERVO in a scenario's runs, each trial and watchdog once with the seeds
    it happened on: a NaN in the table (a target never seen, a path not followed) says
    why here."""
    seen: dict[tuple[str, str, str], list[int]] = {}
    for row in rows:
        for run in row["per_seed"]:
            for alarm in run["alarms"]:
                key = (row["controller"], alarm["trial"], alarm["text"])
                seen.setdefault(key, []).append(run["seed"])
    lines = [
        f"alarm ({ctrl}, seed {', '.join(map(str, dict.fromkeys(seeds)))}): {trial}: {text}"
        for (ctrl, trial, text), seeds in seen.items()
    ]
    if len(lines) > ALARM_LINES_MAX:
        rest = len(lines) - ALARM_LINES_MAX
        lines = [*lines[:ALARM_LINES_MAX], f"alarm: (and {rest} more trials and watchdogs)"]
    return lines


def run(args: argparse.Namespace) -> int:
    if (args.ray or args.out) and not (args.sweep or args.robustness):
        raise ValueError("--ray and --out go with --sweep or --robustness")
    if args.jobs < 1:
        raise ValueError("--jobs must be at least 1")
    if args.sweep and args.robustness:
        raise ValueError("--sweep and --robustness: one or the other (--robustness is a sweep)")
    if args.console_config is not None and (args.sweep or args.robustness):
        raise ValueError("--console-config goes with a plain bench run (not --sweep, --robustness)")
    if args.identify_play and args.sweep:
        raise ValueError("--identify-play: a sweep file sets calibration.play itself")
    config = _servo_config(args.console_config)  # read once: a bad file fails before any work
    if args.sweep:
        from app.commands.bench_sweep import run_from_args

        return run_from_args(args)
    names = args.scenarios or shipped()
    controllers = [c.strip() for c in args.controller.split(",") if c.strip()]
    for c in controllers:
        if c not in ("mpc", "ibvs"):
            raise ValueError(f"--controller: unknown controller {c!r} (mpc or ibvs)")
    params = load(args.params)
    for name in names:  # a bad scenario fails before any work starts
        check_targets(load_scenario(name), params)
    if args.ranges is not None and not args.robustness:
        raise ValueError("--ranges goes with --robustness")
    if args.robustness:
        from app.commands.bench_robustness import run_robustness

        unused = [
            f
            for f, v in (
                ("--jacobian", args.jacobian),
                ("--plots", args.plots),
                ("--record", args.record),
            )
            if v
        ]
        if unused:
            raise ValueError(f"--robustness runs each scenario's own setup: drop {unused[0]}")

        return run_robustness(args, args.scenarios or list(HEADLINE), controllers)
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
        (
            n,
            c,
            seed,
            u,
            args.short,
            args.params,
            args.record,
            args.wall_clock,
            config,
            args.identify_play,
        )
        for n in names
        for c in controllers
        for u in updates
        for seed in (args.seeds or load_scenario(n).seeds)
    ]
    t0 = time.perf_counter()
    results = run_tasks(_task, tasks, args.jobs)
    wall = time.perf_counter() - t0
    simulated = sum(len(tr.t) * tr.period_s for r in results for tr in r.traces.values())
    report = []
    for name in names:
        sc = load_scenario(name)
        for ctrl, upd in [(c, u) for c in controllers for u in updates]:
            mine = [
                r
                for r, t in zip(results, tasks, strict=True)
                if t[0] == name and t[1] == ctrl and t[3] == upd
            ]
            seeds = over_seeds(mine)
            row = {
                "scenario": sc.name,
                "controller": ctrl,
                "jacobian": mine[0].jacobian,
                "seeds": [r.seed for r in mine],
                "median": seeds.median,
                "worst": seeds.worst,
                "worst_seed": seeds.worst_seed,
                "per_seed": [
                    {
                        "seed": r.seed,
                        "metrics": r.metrics,
                        "alarms": r.alarm_records(),
                    }
                    for r in mine
                ],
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
