"""The command line works from a shell, and the code passes ruff (lint and format)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from app.cli import main

ROOT = Path(__file__).resolve().parent.parent


def test_help_lists_the_subcommands(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for cmd in ("demo", "params", "perf"):
        assert cmd in out


def test_params_check_reports_a_bad_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    bad = tmp_path / "p.toml"
    bad.write_text("[sheath]\nbending_length_mm = 1\n")
    assert main(["params", "--params", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "insertion: missing key" in err
    assert main(["params"]) == 0


def test_perf_json(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["perf", "--cycles", "5", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    names = [t["name"] for t in data["timings"]]
    assert any("mesh" in n for n in names) and all(t["median_ms"] > 0 for t in data["timings"])


def test_console_script_runs() -> None:
    exe = shutil.which("microneuro") or str(Path(sys.executable).parent / "microneuro")
    out = subprocess.run([exe, "--help"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "demo" in out.stdout


def test_ruff_lint_and_format() -> None:
    ruff = [sys.executable, "-m", "ruff"]
    lint = subprocess.run([*ruff, "check", str(ROOT)], capture_output=True, text=True)
    assert lint.returncode == 0, lint.stdout + lint.stderr
    fmt = subprocess.run([*ruff, "format", "--check", str(ROOT)], capture_output=True, text=True)
    assert fmt.returncode == 0, fmt.stdout + fmt.stderr
