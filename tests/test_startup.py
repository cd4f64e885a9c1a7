"""Start-up mistakes a user can make: each ends with one line on stderr naming the problem and
what to do, a non-zero exit, no traceback, and no URL of a server that is not listening."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from app.console.harness import free_port, free_ports

ROOT = Path(__file__).resolve().parent.parent


def microneuro(*words: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "app.cli", *words],
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def assert_one_clear_line(done: subprocess.CompletedProcess, *named: str) -> None:
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    assert done.returncode != 0, done
    assert "Traceback" not in done.stderr, done.stderr
    assert len(lines) == 1, lines
    for word in named:
        assert word in lines[0], lines[0]
    assert "?token=" not in done.stdout, done.stdout  # no URL of a server that never ran


def serve(*words: str) -> subprocess.CompletedProcess:
    port, viser_port = free_ports(2)
    ports = ["--port", str(port), "--viser-port", str(viser_port)]
    return microneuro("serve", *ports, *words)


def test_no_such_camera() -> None:
    assert_one_clear_line(serve("--camera", "inner=99"), "camera source 99")


def test_a_missing_video_file(tmp_path: Path) -> None:
    missing = tmp_path / "no-such.mp4"
    assert_one_clear_line(serve("--camera", f"inner={missing}"), "no-such.mp4")


def test_an_unreachable_robot_bridge() -> None:
    port = free_port()  # nothing listens there
    assert_one_clear_line(serve("--robot", f"tcp://127.0.0.1:{port}"), "cannot connect")


def test_the_harness_draws_distinct_ports_no_outbound_connection_is_given() -> None:
    """Below the kernel's ephemeral range (a port let go of there is the kernel's to give to
    the next outbound connection), distinct, and none that is taken (each is bound to be
    drawn, so a taken one is never returned)."""
    low = int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    with socket.create_server(("127.0.0.1", 0)) as taken:
        held = taken.getsockname()[1]
        ports = free_ports(40, avoid=(held,))
    assert len(set(ports)) == 40 and held not in ports
    assert all(1024 < p < low for p in ports), ports


@pytest.mark.parametrize("which", ["--port", "--viser-port"])
def test_a_busy_port(which: str) -> None:
    with socket.create_server(("127.0.0.1", 0)) as taken:
        port = str(taken.getsockname()[1])
        other = "--viser-port" if which == "--port" else "--port"
        done = microneuro("serve", which, port, other, str(free_port()))
    assert_one_clear_line(done, port, "in use", which)


def test_virtual_robot_on_a_busy_port() -> None:
    with socket.create_server(("127.0.0.1", 0)) as taken:
        port = str(taken.getsockname()[1])
        assert_one_clear_line(microneuro("virtual-robot", "--port", port), port, "--port")


def test_virtual_robot_with_a_bad_priority() -> None:
    done = microneuro("virtual-robot", "--port", str(free_port()), "--realtime-priority", "150")
    assert_one_clear_line(done, "--realtime-priority", "150")


def test_an_unknown_scenario_lists_the_shipped_ones() -> None:
    done = serve("--scenario", "nosuch")
    assert_one_clear_line(done, "nosuch", "static", "biopsy")
    assert "/scenarios/data/" not in done.stderr  # no internal path


def test_a_bad_console_config(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[watchdogs]\nweb_silence_s = -1\n")
    assert_one_clear_line(serve("--console-config", str(bad)), "watchdogs.web_silence_s")


def test_version_and_the_readme_bench_command() -> None:
    done = microneuro("--version")
    assert done.returncode == 0 and done.stdout.startswith("microneuro ")
    done = microneuro(
        "bench", "static", "--jacobian", "all", "--controller", "mpc", "--short", "0.3", "--json"
    )
    assert done.returncode == 0, done.stderr


def test_bench_json_carries_every_seed_and_the_worst(tmp_path: Path) -> None:
    """A scenario file's own seeds are what runs; the JSON has each seed's metrics, the
    median and the worst seed."""
    from servo.scenarios.schema import DATA

    mine = tmp_path / "mine.toml"
    mine.write_text("seeds = [100, 102]\n" + (DATA / "static.toml").read_text())
    done = microneuro("bench", str(mine), "--controller", "mpc", "--short", "0.5", "--json")
    assert done.returncode == 0, done.stderr
    (row,) = json.loads(done.stdout)["results"]
    assert row["seeds"] == [100, 102] and [p["seed"] for p in row["per_seed"]] == [100, 102]
    errors = [p["metrics"]["terminal_error_px"] for p in row["per_seed"]]
    assert row["worst"]["terminal_error_px"] == max(errors)
    assert row["worst_seed"]["terminal_error_px"] == row["seeds"][errors.index(max(errors))]
    assert microneuro("bench", "static", "--seeds", "4-2").returncode == 2  # argparse's error
