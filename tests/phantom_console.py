"""The biopsy scenario's console on a simulated clock, ticked by hand: shared by the
anatomy tests (tests/test_anatomy.py) and the retraction's (tests/test_retract.py)."""

from __future__ import annotations

from app.console.clock import SimClock
from app.console.config import load_console_config
from app.console.factory import build_console
from app.console.messages import parse_command
from robot.params import RobotParams
from servo.scenarios.schema import load_scenario


def tip_in_cavities(loop) -> float:
    """The plant's true tip (not the model's) against the walls [m] (negative: in tissue)."""
    tip = loop.simulator.plant.state.frames["inner_tip"][:3, 3]
    return float(loop.clearance.walls.distance(tip[None])[0])


def biopsy_loop(params: RobotParams, overrides: str | None = None, tmp_path=None):
    config = None
    if overrides is not None:
        path = tmp_path / "console.toml"
        path.write_text(overrides)
        config = load_console_config(path)
    return build_console(params, load_scenario("biopsy"), config=config, clock=SimClock()).loop


def run_ticks(loop, n: int, **move: float) -> dict:
    """n ticks; with ``move``, full-speed teleop input held each tick."""
    for _ in range(n):
        if move:
            msg = {"type": "teleop", "deadman": True, "speed": 1.0, **move}
            loop.submit(parse_command(msg))
        loop.clock.advance(loop.dt)
        loop.tick()
    return loop.snapshot().telemetry
