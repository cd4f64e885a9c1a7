"""``microneuro bench --sweep FILE [--ray auto|local|ADDRESS] [--out DIR]``: a sweep's runs on the
local process pool or on a Ray cluster, one result file per run (``DIR/runs/<run id>.json``,
written as each run ends: an interrupted sweep resumes where it stopped), then a summary table
(median and worst seed per scenario, point and controller), ``DIR/runs.csv`` (a row per run)
and ``DIR/plots`` (each scenario's headline figure against the first swept key).

Ray is an optional extra (``pip install -e .[cluster]``): ``--ray auto`` joins the cluster this
machine belongs to (an error if there is none), ``--ray local`` starts one here for the sweep,
``--ray ray://HOST:PORT`` joins a remote one. Every run
is deterministic per seed (simulated compute time), so the pool and Ray give the same numbers.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import json
import sys
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

from tqdm import tqdm

from app.commands.bench import alarm_lines
from servo.scenarios.bench import ScenarioResult, over_seeds
from servo.scenarios.robustness import HEADLINE
from servo.scenarios.sweep import Run, RunResult, expand, load_sweep, run_one, with_params

# each scenario's headline figure in the summary and the plots: the robustness floors' four
# experiments', and the clicked patch's terminal error (where it really is)
SUMMARY_FIGURE = {**HEADLINE, "markerless": "patch_terminal_error_px"}


def _run(task: tuple[Run, str | None]) -> tuple[Run, RunResult]:
    run, params_path = task
    return run, run_one(run, params_path)


def _on_pool(tasks: list[tuple[Run, str | None]], jobs: int) -> Iterator[tuple[Run, RunResult]]:
    if jobs == 1:
        yield from map(_run, tasks)
        return
    with ProcessPoolExecutor(jobs) as pool:
        for done in as_completed([pool.submit(_run, t) for t in tasks]):
            yield done.result()


@contextlib.contextmanager
def ray_connected(address: str | None) -> Iterator[None]:
    """Connected to Ray at ``address`` (local: a cluster started here) for the block, unless
    already connected, or ``address`` is None (the process pool)."""
    if address is None:
        yield
        return
    try:
        import ray
    except ImportError:
        raise ValueError("--ray needs Ray: pip install -e '.[cluster]'") from None
    if ray.is_initialized():
        yield
        return
    try:
        ray.init(
            address=None if address == "local" else address,
            include_dashboard=False,
            log_to_driver=False,
        )
    except (ConnectionError, RuntimeError, ValueError) as err:  # no cluster there
        raise ValueError(f"--ray {address}: {str(err).splitlines()[0]}") from None
    try:
        yield
    finally:
        ray.shutdown()


def _on_ray(tasks: list[tuple[Run, str | None]], address: str) -> Iterator[tuple[Run, RunResult]]:
    with ray_connected(address):  # first: without Ray installed, it says how to install it
        import ray

        remote = ray.remote(_run)
        pending = [remote.remote(t) for t in tasks]
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            yield ray.get(ready[0])


def execute(
    runs: list[Run],
    out: Path,
    jobs: int,
    ray_address: str | None,
    params_path: str | None,
    desc: str,
) -> tuple[int, dict[str, dict[str, float]], dict[str, list[dict]]]:
    """Run those of ``runs`` whose result is not yet in ``out/runs``, writing each one's as it
    ends; (how many ran now, run id -> metrics, run id -> alarms, of every one of ``runs``,
    each result file read once)."""
    (out / "runs").mkdir(parents=True, exist_ok=True)
    todo = [(r, params_path) for r in runs if not (out / "runs" / f"{r.run_id}.json").exists()]
    results = _on_ray(todo, ray_address) if ray_address else _on_pool(todo, jobs)
    progress = tqdm(
        total=len(runs),
        initial=len(runs) - len(todo),
        desc=desc,
        unit="run",
        file=sys.stderr,
        leave=False,
        disable=None,
    )
    with progress:
        for run, result in results:
            record = {"run": run.__dict__, "metrics": result.metrics, "alarms": result.alarms}
            (out / "runs" / f"{run.run_id}.json").write_text(json.dumps(record, indent=1))
            progress.update()
    records = {r.run_id: _record(out / "runs" / f"{r.run_id}.json") for r in runs}
    metrics_of = {k: v.metrics for k, v in records.items()}
    return len(todo), metrics_of, {k: v.alarms for k, v in records.items()}


def run_sweep(
    path: Path, out: Path | None, jobs: int, ray_address: str | None, params_path: str | None
) -> dict:
    """Run what is not yet in ``out``; the summary of all of the sweep's runs."""
    sweep = load_sweep(path)
    out = out or Path(f"sweep-{sweep.name}")
    runs = with_params(expand(sweep), params_path)
    ran, metrics_of, alarms_of = execute(
        runs, out, jobs, ray_address, params_path, f"sweep {sweep.name}"
    )
    write_csv(out / "runs.csv", runs, metrics_of)
    summary = _summary(runs, metrics_of, alarms_of)
    _plots(out / "plots", sweep.name, summary)
    return {
        "sweep": sweep.name,
        "out": str(out),
        "runs": len(runs),
        "ran": ran,
        "summary": summary,
    }


def _record(path: Path) -> RunResult:
    """A run's result file as the run left it (a file written before the files carried
    alarms has none)."""
    try:
        record = json.loads(path.read_text())
        if not isinstance(record, dict) or not isinstance(record.get("metrics"), dict):
            raise ValueError("no metrics in it")
        alarms = record.get("alarms", [])
        if not isinstance(alarms, list) or not all(
            isinstance(a, dict)
            and isinstance(a.get("trial"), str)
            and isinstance(a.get("text"), str)
            for a in alarms
        ):
            raise ValueError("its alarms are not a list of trial and text")
        return RunResult(record["metrics"], alarms)
    except (OSError, ValueError) as err:
        raise ValueError(f"{path}: not a sweep result ({err}); delete it to run it again") from None


def write_csv(path: Path, runs: list[Run], metrics_of: dict[str, dict]) -> None:
    keys = sorted({k for r in runs for k in r.point})
    names = sorted({k for m in metrics_of.values() for k in m})
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["run_id", "scenario", "controller", "seed", *keys, *names])
        for r in runs:
            m = metrics_of[r.run_id]
            w.writerow(
                [
                    r.run_id,
                    r.scenario,
                    r.controller,
                    r.seed,
                    *(r.point.get(k, "") for k in keys),
                    *(m.get(k, "") for k in names),
                ]
            )


def _summary(
    runs: list[Run], metrics_of: dict[str, dict], alarms_of: dict[str, list[dict]]
) -> list[dict]:
    """Per scenario, point and controller: each metric's median and worst over the seeds,
    and what paused SERVO on which seed (``bench``'s alarm lines)."""
    groups: dict[tuple, list[ScenarioResult]] = {}
    paused: dict[tuple, list[dict]] = {}
    for r in runs:
        key = (r.scenario, json.dumps(r.point, sort_keys=True), r.controller)
        result = ScenarioResult(r.scenario, r.controller, "", r.seed, metrics_of[r.run_id])
        groups.setdefault(key, []).append(result)
        paused.setdefault(key, []).append({"seed": r.seed, "alarms": alarms_of[r.run_id]})
    rows = []
    for (scenario, point, controller), results in groups.items():
        s = over_seeds(results)
        per_seed = paused[(scenario, point, controller)]
        rows.append(
            {
                "scenario": scenario,
                "point": json.loads(point),
                "controller": controller,
                "seeds": len(results),
                "median": s.median,
                "worst": s.worst,
                "worst_seed": s.worst_seed,
                "alarms": alarm_lines([{"controller": controller, "per_seed": per_seed}]),
            }
        )
    return rows


def print_summary(res: dict) -> None:
    print(
        f"sweep {res['sweep']}: {res['runs']} runs ({res['ran']} run now), results in {res['out']}"
    )
    for row in res["summary"]:
        key = SUMMARY_FIGURE.get(row["scenario"])
        point = (
            ", ".join(
                f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}"
                for k, v in row["point"].items()
            )
            or "(as shipped)"
        )
        if key is None or key not in row["median"]:
            key = next(iter(sorted(row["median"])), "")
        cell = (
            f"{key} {row['median'].get(key, float('nan')):.2f} "
            f"(worst {row['worst'].get(key, float('nan')):.2f} s{row['worst_seed'].get(key, 0)})"
        )
        print(f"  {row['scenario']:10s} {row['controller']:5s} {point:50s} {cell}")
        for line in row["alarms"]:
            print(f"    {line}")


def _plots(where: Path, name: str, summary: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    where.mkdir(parents=True, exist_ok=True)
    for scenario in dict.fromkeys(r["scenario"] for r in summary):
        rows = [r for r in summary if r["scenario"] == scenario]
        key = SUMMARY_FIGURE.get(scenario)
        numeric = [k for k, v in rows[0]["point"].items() if isinstance(v, int | float)]
        if key is None or not numeric:
            continue
        x_key = numeric[0]
        fig, ax = plt.subplots(figsize=(6, 4))
        for ctrl in dict.fromkeys(r["controller"] for r in rows):
            mine = sorted(
                (r for r in rows if r["controller"] == ctrl), key=lambda r: r["point"][x_key]
            )
            xs = [r["point"][x_key] for r in mine]
            ax.plot(xs, [r["median"].get(key) for r in mine], "o-", label=f"{ctrl} median")
            ax.plot(xs, [r["worst"].get(key) for r in mine], "x--", label=f"{ctrl} worst seed")
        ax.set_xlabel(x_key)
        ax.set_ylabel(key)
        ax.set_title(f"{name}: {scenario}")
        ax.legend()
        fig.tight_layout()
        fig.savefig(where / f"{scenario}.png", dpi=100)
        plt.close(fig)


def run_from_args(args: argparse.Namespace) -> int:
    res = run_sweep(args.sweep, args.out, args.jobs, args.ray, args.params)
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        print_summary(res)
    return 0
