"""docs/scenarios.md names every key of the scenario schema, and nothing that is not one."""

from __future__ import annotations

import re
import typing
from pathlib import Path

from pydantic import BaseModel

from servo.scenarios.schema import Scenario

DOC = Path(__file__).resolve().parent.parent / "docs" / "scenarios.md"


def _keys(model: type[BaseModel], prefix: str = "") -> list[str]:
    out = []
    for name, f in model.model_fields.items():
        out.append(prefix + name)
        args = [f.annotation, *typing.get_args(f.annotation)]
        args += [b for a in args for b in typing.get_args(a)]
        sub = [a for a in args if isinstance(a, type) and issubclass(a, BaseModel)]
        if sub:
            out += _keys(sub[0], f"{prefix}{name}.")
    return out


def test_every_scenario_key_is_documented() -> None:
    text = DOC.read_text()
    keys = _keys(Scenario)
    assert len(keys) > 60
    documented = set(re.findall(r"^\| `([A-Za-z_.]+)` \|", text, flags=re.MULTILINE))
    documented |= set(re.findall(r"^## `\[\[?([a-z_]+)\]\]?`", text, flags=re.MULTILINE))  # tables
    assert sorted(set(keys) - documented) == []  # a key of the schema the page leaves out
    assert sorted(documented - set(keys)) == []  # a key the page names that does not exist
