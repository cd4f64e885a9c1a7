"""Build the console's parts for a scenario: the simulated robot in its world, the cameras."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from app.console.clock import Clock
from app.console.config import ConsoleConfig, load_console_config
from app.console.loop import ControlLoop
from robot import kinematics as K
from robot.bridge import TcpRobotDriver
from robot.driver import RobotDriver
from robot.params import RobotParams
from robot.simulated_driver import SimulatedRobot
from robot.transmission import compensated
from servo.camera.model import default_camera
from servo.camera.sources import OpenCVCamera, parse_source
from servo.scenarios.runner import simulated_camera, simulated_robot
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
    robot_url: str = "sim",
    config: ConsoleConfig | None = None,
    clock: Clock = time.monotonic,
) -> Console:
    """The default console: the simulated robot at the scenario's start, in its world; each
    camera simulated, or an OpenCV source (index, file or URL) when given. With
    ``robot_url = "tcp://HOST:PORT"`` the robot is behind the bridge protocol; simulated
    cameras are then posed by the nominal kinematics of the measured q (no plant truth).
    ``clock``: the loop's and the simulated cameras' time (a ``SimClock`` to tick by hand)."""
    config = config or load_console_config()
    driver: RobotDriver
    if robot_url == "sim":
        robot: SimulatedRobot | None = simulated_robot(scenario, params, seed)
        driver = robot
    elif robot_url.startswith("tcp://"):
        host, _, port = robot_url[len("tcp://") :].rpartition(":")
        if not host or not port.isdigit():
            raise ValueError(f"--robot {robot_url!r}: expected tcp://HOST:PORT")
        robot = None
        driver = TcpRobotDriver(host, int(port), state_timeout_s=config.watchdogs.bridge_silence_s)
    else:
        raise ValueError(f"--robot {robot_url!r}: expected sim or tcp://HOST:PORT")
    # the loop works in cable positions: the drives lead them by half the identified play
    driver = compensated(
        driver, params, config.servo.period_s, scenario.controller.lag_time_constant_s
    )
    world = World.build(scenario, params)
    model = default_camera()
    sources = {}
    for name in ("inner", "sheath"):
        spec = (cameras or {}).get(name, "sim")
        if spec == "sim":

            def pose(cam: str = name) -> np.ndarray:
                if robot is not None:  # the plant's true camera
                    return robot.plant.state.frames[f"{cam}_camera"]
                q = driver.read_state().q  # a bridged robot: the model's camera
                return K.camera_pose(K.configuration(q, params), params, cam)

            sources[name] = simulated_camera(
                scenario, default_camera(name), world.scene, pose, seed, clock=clock
            )
        else:
            sources[name] = OpenCVCamera(parse_source(spec), default_camera(name))
    tag_sizes = {m.tag_id: m.size for m in world.board.markers}
    loop = ControlLoop(
        params,
        driver,
        sources,
        scenario,
        model,
        tag_sizes=tag_sizes,
        on_tick=world.update,  # moving targets follow the loop's clock
        config=config,
        clock=clock,
        simulator=robot,
    )
    return Console(loop, world, robot)
