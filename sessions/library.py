"""The sessions directory: new file names, the list the console shows, safe lookups by name."""

from __future__ import annotations

import dataclasses
import json
import re
from dataclasses import dataclass
from datetime import UTC, datetime
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

from robot.params import RobotParams
from servo.camera.model import CameraModel
from servo.camera.rosyaml import camera_to_dict
from servo.scenarios.schema import Scenario
from sessions import DEFAULT_DIR
from sessions.jsonio import dumps
from sessions.reader import SessionError, info

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,120}\.mcap$")


def software_version() -> str:
    try:
        return version("microneuro-console")
    except PackageNotFoundError:
        return "unknown"


def session_metadata(
    params: RobotParams,
    scenario: Scenario,
    cameras: dict[str, CameraModel],
    source: str,
    note: str = "",
    seed: int = 0,
) -> dict[str, str]:
    """The metadata record: everything needed to interpret the session (MCAP wants strings)."""
    return {
        "software_version": software_version(),
        "start_time": datetime.now(UTC).isoformat(timespec="seconds"),
        "scenario": scenario.name,
        "scenario_json": scenario.model_dump_json(),
        "robot_params_json": dumps(dataclasses.asdict(params)).decode(),
        "cameras_json": json.dumps({n: camera_to_dict(m) for n, m in cameras.items()}),
        "source": source,  # "console sim", "console tcp://...", "bench"
        "note": note,
        "plant_seed": str(seed),
    }


@dataclass
class SessionLibrary:
    root: Path = DEFAULT_DIR

    def new_path(self, label: str) -> Path:
        stamp = datetime.now().strftime("%Y-%m-%dT%H-%M-%S")
        safe = re.sub(r"[^A-Za-z0-9_\-]", "_", label)[:40] or "session"
        self.root.mkdir(parents=True, exist_ok=True)
        path, k = self.root / f"{stamp}_{safe}.mcap", 1
        while path.exists():
            path, k = self.root / f"{stamp}_{safe}-{k}.mcap", k + 1
        return path

    def resolve(self, name: str) -> Path:
        """A session by file name, never outside the directory."""
        # fullmatch: "$" would let a trailing newline through
        if not _NAME.fullmatch(name) or ".." in name:
            raise SessionError(f"{name!r}: not a session file name (NAME.mcap, no folders)")
        path = self.root / name
        if path.is_symlink():  # it could point anywhere on the machine
            raise SessionError(f"{name}: a symbolic link, not a session file: refused")
        if not path.is_file():
            raise SessionError(f"{name}: no such session in {self.root}")
        return path

    def list(self) -> list[dict[str, Any]]:
        """One row per file, newest first; a damaged file is listed with its problem."""
        rows = []
        for path in sorted(self.root.glob("*.mcap"), reverse=True):
            if path.is_symlink() or not _NAME.fullmatch(path.name):
                why = "a symbolic link" if path.is_symlink() else "not a session file name"
                rows.append(
                    {"file": repr(path.name), "complete": False, "error": f"{why}: refused"}
                )
                continue
            try:
                rows.append(info(path).row())
            except SessionError as err:
                rows.append({"file": path.name, "complete": False, "error": str(err)})
        return rows
