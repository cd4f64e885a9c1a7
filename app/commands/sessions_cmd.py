"""``microneuro sessions``: list, inspect, verify, recover and export session recordings."""

from __future__ import annotations

import argparse
import base64
import csv
import json
import sys
from pathlib import Path
from typing import Any

from tqdm import tqdm

from sessions import DEFAULT_DIR
from sessions.library import SessionLibrary
from sessions.reader import SessionError, info, iter_messages, recover, verify

IMAGE_SUFFIX = "/image/compressed"


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sessions", help="list, inspect, verify, recover, export recordings")
    verbs = p.add_subparsers(dest="verb", metavar="VERB", required=True)
    ls = verbs.add_parser("list", help="the sessions in a directory, newest first")
    ls.add_argument("--sessions-dir", type=Path, default=DEFAULT_DIR)
    ls.add_argument("--json", action="store_true")
    for name, text in (
        ("info", "duration, channels, message counts, metadata"),
        ("verify", "check chunk CRCs, schemas and time order; exit 1 if anything is wrong"),
        ("recover", "copy what is readable from an interrupted file into a complete one"),
        ("export-csv", "one CSV per channel (and the JPEGs) in a directory"),
        ("rerun", "re-run the session's servoing with another controller and compare"),
        ("play", "the cables' play the console compensated; --write-params: into a device file"),
    ):
        v = verbs.add_parser(name, help=text)
        v.add_argument("file", type=Path)
        if name == "export-csv":
            v.add_argument("-o", "--out", type=Path, required=True, help="output directory")
        if name == "recover":
            v.add_argument("-o", "--out", type=Path, help="default: FILE.recovered.mcap")
        if name == "rerun":
            v.add_argument("--controller", choices=["mpc", "ibvs"], required=True)
            v.add_argument("-o", "--out", type=Path, help="directory (default: FILE's)")
            v.add_argument("--plot", type=Path, help="PNG of both error curves")
        if name in ("rerun", "play"):
            v.add_argument("--params", help="device parameter TOML (default: the shipped one)")
        if name == "play":
            v.add_argument(
                "--write-params",
                type=Path,
                metavar="OUT",
                help="a new device file: --params's with the session's last play",
            )
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    try:
        return VERBS[args.verb](args)
    except SessionError as err:
        raise ValueError(str(err)) from None  # the CLI prints it without a traceback


def _list(args: argparse.Namespace) -> int:
    rows = SessionLibrary(args.sessions_dir).list()
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    if not rows:
        print(f"no sessions in {args.sessions_dir}")
    for r in rows:
        state = "" if r.get("complete") else f"  [incomplete: {r.get('error')}]"
        print(
            f"{r['file']:45s} {r.get('start') or '?':25s} {r.get('duration_s', 0):8.1f} s "
            f"{r.get('size_mb', 0):8.2f} MB  {r.get('scenario', '?'):10s} {r.get('note', '')}"
            + state
        )
    return 0


def _info(args: argparse.Namespace) -> int:
    i = info(args.file)
    print(f"{i.path}: {'complete' if i.complete else 'INCOMPLETE: ' + str(i.error)}")
    print(f"  start {i.start}, duration {i.duration_s:.2f} s, {i.size_bytes / 2**20:.2f} MB")
    print(f"  scenario {i.scenario}; note: {i.note or '-'}")
    for key in ("software_version", "source", "start_time"):
        print(f"  {key}: {i.metadata.get(key, '-')}")
    for topic, n in sorted(i.counts.items()):
        print(f"  {topic:40s} {n:8d}")
    return 0


def _verify(args: argparse.Namespace) -> int:
    problems = verify(args.file)
    for p in problems:
        print(f"{args.file}: {p}")
    if not problems:
        print(f"{args.file}: ok (chunk CRCs, schemas, time order)")
    return 1 if problems else 0


def _recover(args: argparse.Namespace) -> int:
    out, found = recover(args.file, args.out)
    stop = found.error or "the footer (the file was complete)"
    print(f"{out}: {found.messages} messages recovered; reading stopped at {stop}")
    return 0


def _flatten(obj: Any, prefix: str = "") -> dict[str, Any]:
    """Nested JSON -> flat columns: {"a": {"b": [1, 2]}} -> {"a.b.0": 1, "a.b.1": 2}."""
    if isinstance(obj, dict):
        out: dict[str, Any] = {}
        for k, v in obj.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        return out
    if isinstance(obj, list):
        out = {}
        for i, v in enumerate(obj):
            out.update(_flatten(v, f"{prefix}{i}."))
        return out
    return {prefix[:-1]: obj}


def _export(args: argparse.Namespace) -> int:
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    rows: dict[str, list[dict[str, Any]]] = {}
    # a progress bar on stderr (on a terminal only): a long session holds ~100k messages
    messages = tqdm(
        iter_messages(args.file), desc="export", unit="msg", file=sys.stderr, disable=None
    )
    for topic, ns, data in messages:
        msg = json.loads(data)
        name = topic.strip("/").replace("/", "_")
        if topic.endswith(IMAGE_SUFFIX):
            images = out / name
            images.mkdir(exist_ok=True)
            jpg = images / f"{ns}.jpg"

            jpg.write_bytes(base64.b64decode(msg["data"]))
            rows.setdefault(name, []).append({"log_time_ns": ns, "file": f"{name}/{jpg.name}"})
            continue
        if topic == "/console/telemetry":
            continue  # the page's view: everything in it is on the other channels
        rows.setdefault(name, []).append({"log_time_ns": ns, **_flatten(msg)})
    for name, table in rows.items():
        columns = list(dict.fromkeys(k for r in table for k in r))
        with open(out / f"{name}.csv", "w", newline="") as f:
            w = csv.DictWriter(f, columns)
            w.writeheader()
            w.writerows(table)
        print(f"{out / (name + '.csv')}: {len(table)} rows")
    return 0


def _rerun(args: argparse.Namespace) -> int:
    from robot.params import load
    from sessions.rerun import rerun

    c = rerun(args.file, load(args.params), args.controller, args.out)
    head = f"recorded ({c.recorded_controller})"
    print(f"{'figure':18s}{head:>20s}{'re-run (' + c.rerun_controller + ')':>20s}")
    for k in c.recorded:
        print(f"{k:18s}{c.recorded[k]:20.2f}{c.rerun[k]:20.2f}")
    print(f"re-run session: {c.output}")
    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(7, 3.5))
        ax.plot(c.segment.t, c.segment.error_px, label=head)
        ax.plot(c.trace.t, c.trace.error_px, label=f"re-run ({c.rerun_controller})")
        ax.axhline(30.0, color="r", ls="--", lw=0.8, label="MPE 30 px")
        ax.set_xlabel("time since SERVO started [s]")
        ax.set_ylabel("tracking error [px]")
        ax.legend()
        fig.tight_layout()
        fig.savefig(args.plot, dpi=120)
        print(f"plot: {args.plot}")
    return 0


def _play(args: argparse.Namespace) -> int:
    from robot.params import DEFAULT_PATH, with_play_compensation
    from sessions.play_history import play_history

    history = play_history(args.file)
    for change in history:
        print(
            f"from {change.t_s:8.1f} s: sheath {change.sheath_mm:.3f} mm, "
            f"endoscope {change.endoscope_mm:.3f} mm"
        )
    if args.write_params is None:
        return 0
    out: Path = args.write_params
    if out.exists():
        raise ValueError(f"{out}: exists; not overwritten (name a new device file)")
    source = Path(args.params) if args.params else DEFAULT_PATH
    try:
        text = source.read_text()
    except OSError as err:
        raise ValueError(f"{source}: {err.strerror}") from None
    last = history[-1]
    out.write_text(with_play_compensation(text, last.sheath_mm, last.endoscope_mm, str(source)))
    print(
        f"wrote {out}: {source.name} with sheath {last.sheath_mm:.3f} mm and endoscope "
        f"{last.endoscope_mm:.3f} mm of play (serve --params {out})"
    )
    return 0


VERBS = {
    "list": _list,
    "info": _info,
    "verify": _verify,
    "recover": _recover,
    "export-csv": _export,
    "rerun": _rerun,
    "play": _play,
}
