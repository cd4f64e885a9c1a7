"""Build the console's parts for a scenario: the simulated robot in its world, the cameras."""

from __future__ import annotations

from dataclasses import dataclass

from app.console.loop import ControlLoop
from robot.driver import SimulatedRobot
from robot.params import RobotParams
from robot.plant import load_plant_config
from servo.camera.model import default_camera
from servo.camera.sources import OpenCVCamera, SimulatedCamera, parse_source
from servo.render.renderer import EndoscopeRenderer, RenderSettings
from servo.scenarios.runner import start_q
from servo.scenarios.schema import Scenario
from servo.scenarios.world import World


@dataclass
class Console:
    loop: ControlLoop
    world: World
    robot: SimulatedRobot | None


def build_console(
    params: RobotParams,
    scenario: Scenario,
    cameras: dict[str, str] | None = None,
    seed: int = 0,
) -> Console:
    """The default console: the simulated robot at the scenario's start, in its world; each
    camera simulated, or an OpenCV source (index, file or URL) when given."""
    cfg = load_plant_config().with_overrides(scenario.plant).with_overrides({"seed": seed})
    robot = SimulatedRobot(params, cfg, start_q(scenario, params))
    world = World.build(scenario, params)
    model = default_camera()
    sources = {}
    for name in ("inner", "sheath"):
        spec = (cameras or {}).get(name, "sim")
        if spec == "sim":
            key = f"{name}_camera"
            sources[name] = SimulatedCamera(
                default_camera(name),
                world.scene,
                lambda key=key: robot.plant.state.frames[key],
                EndoscopeRenderer(model, RenderSettings(seed=seed)),
            )
        else:
            sources[name] = OpenCVCamera(parse_source(spec), default_camera(name))
    tag_sizes = {m.tag_id: m.size for m in world.board.markers}
    loop = ControlLoop(
        params, robot, sources, scenario, model, tag_sizes=tag_sizes, on_tick=world.update
    )  # moving targets follow the loop's clock
    return Console(loop, world, robot)
