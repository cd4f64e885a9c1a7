"""A scenario's world: the target board (and its motion), the phantom, the goal over time."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from robot.meshes import (
    cair_board,
    default_phantom,
    linear_guide_board,
    pineal_marker_board,
    static_circle_board,
)
from robot.meshes.boards import Board
from robot.meshes.clearance import RobotClearance, Walls
from robot.meshes.phantom import Ellipsoid
from robot.params import (
    MM,  # metres per millimetre
    RobotParams,
)
from servo.camera.model import CameraModel
from servo.config import AnatomyConfig
from servo.render.renderer import Scene
from servo.render.textures import TexturedPlane, board_texture
from servo.safety import WallFixture
from servo.scenarios.schema import Scenario


def check_targets(scenario: Scenario, params: RobotParams) -> None:
    """A target that is not on the scenario's board is an error (the bench would average
    over trials that never saw it)."""
    ids = sorted(m.tag_id for m in make_board(scenario, params).markers)
    missing = sorted(set(scenario.targets) - set(ids))
    if missing:
        raise ValueError(
            f"scenario {scenario.name!r}: targets {missing} are not on its {scenario.board!r} "
            f"board (its tags: {ids})"
        )


def check_goals(scenario: Scenario, camera_model: CameraModel) -> None:
    """A goal outside the servo's reach is an error: the output box of eq. (outputconstrain)
    keeps every feature ``controller.output_margin_px`` off the field's rim, so the MPC would
    hold the target at the box's edge (and the bench report the gap as its error), and the
    tag, near the rim, is seen obliquely, curved by the lens, and lost (the static board's
    marker 0 servoed to (560, 200) px: lost 14.6 px short, where the box ends at 555.6 px)."""
    margin_px = scenario.controller.output_margin_px
    goals = {"desired_px": np.asarray(scenario.desired_px, float)[None]}
    if scenario.trajectory is not None:
        for name in scenario.trajectory.paths:
            goals[f"trajectory path {name!r}"] = letter_path(scenario, name)
    for key, points in goals.items():
        if (problem := camera_model.unreachable(points, margin_px)) is not None:
            raise ValueError(
                f"scenario {scenario.name!r}: {key} reaches {problem} (controller.output_margin_px)"
            )


def make_board(scenario: Scenario, params: RobotParams) -> Board:
    layout = scenario.board_layout.layout()
    if scenario.board == "static_circle":
        return static_circle_board(params, layout)
    if scenario.board == "linear_guide":
        return linear_guide_board(params, layout)
    if scenario.board == "cair":  # printed with the paths its trajectory follows
        names = ["C", "A", "I", "R"] if scenario.trajectory is None else scenario.trajectory.paths
        strokes = tuple(board_path_mm(scenario, n) * MM for n in names)
        return cair_board(params, strokes, layout)
    return pineal_marker_board(default_phantom())


def guide_offset(scenario: Scenario, t: float) -> float:
    """Board displacement along the guide at time t [m]: a triangle wave over the stroke."""
    m = scenario.motion
    if m is None:
        return 0.0
    half = m.stroke_mm / 2
    # position along an unfolded path of period 2 * stroke, starting at start_offset
    s = (m.start_offset_mm + half + m.speed_mm_s * t) % (2 * m.stroke_mm)
    pos = s if s <= m.stroke_mm else 2 * m.stroke_mm - s
    return (pos - half) * MM


def board_path_mm(scenario: Scenario, name: str) -> np.ndarray:
    """One path's key points on the board [mm] (N, 2), at its place (as printed there)."""
    tr = scenario.trajectory
    assert tr is not None, "a path needs the scenario's [trajectory]"
    poly = tr.polyline(name)
    return np.asarray(poly.points_mm, float) + np.asarray(poly.offset_mm, float)


def letter_path(scenario: Scenario, letter: str) -> np.ndarray:
    """Key points of one path in the image [px]: the board's millimetres times px_per_mm,
    from the trajectory's origin (the desired point unless it says otherwise)."""
    tr = scenario.trajectory
    assert tr is not None
    origin = scenario.desired_px if tr.origin_px is None else tr.origin_px
    return board_path_mm(scenario, letter) * tr.px_per_mm + np.asarray(origin, float)


def sample_path(points: np.ndarray, speed: float, t: float | np.ndarray) -> np.ndarray:
    """The point ``speed`` along the polyline ``points`` (K, 2) after time ``t`` (before 0:
    its start, after its length: its end): (2,), or (n, 2) for n times."""
    along = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    s = np.clip(speed * np.maximum(t, 0.0), 0.0, along[-1])
    return np.stack([np.interp(s, along, points[:, 0]), np.interp(s, along, points[:, 1])], -1)


def path_duration(points: np.ndarray, speed: float) -> float:
    return float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum() / speed)


def cavities_of(scenario: Scenario) -> list[Ellipsoid]:
    """The fluid-filled spaces around the robot, base frame (none: a bench board in air)."""
    return default_phantom().cavities("base") if scenario.board == "pineal" else []


def walls_of(scenario: Scenario, params: RobotParams) -> Walls | None:
    """This scenario's anatomy (None: a bench board in air): the cavities and the tract the
    sheath made (as wide as the sheath)."""
    if scenario.board != "pineal":
        return None
    phantom = default_phantom()
    return Walls(tuple(phantom.cavities("base")), (phantom.tract(params.sheath.outer_radius),))


def robot_clearance(scenario: Scenario, params: RobotParams) -> RobotClearance | None:
    """The robot's distance to the walls in this scenario's anatomy (None: no anatomy)."""
    walls = walls_of(scenario, params)
    return None if walls is None else RobotClearance(params, walls)


def wall_fixture(clearance: RobotClearance | None, anatomy: AnatomyConfig) -> WallFixture | None:
    """The virtual fixture at the walls ``clearance`` measures (None: no anatomy)."""
    if clearance is None:
        return None
    return WallFixture(
        clearance,
        anatomy.wall_slow_mm * MM,
        anatomy.wall_margin_mm * MM,
        -anatomy.sheath_press_mm * MM,
        anatomy.sheath_plan_mm * MM,
        anatomy.sheath_creep_mm * MM,
    )


@dataclass
class World:
    """Everything outside the robot for one trial."""

    scenario: Scenario
    board: Board
    plane: TexturedPlane
    scene: Scene
    letter: str | None = None

    @classmethod
    def build(cls, scenario: Scenario, params: RobotParams, letter: str | None = None) -> World:
        board = make_board(scenario, params)
        plane = board_texture(board)
        scene = Scene(planes=[plane], cavities=cavities_of(scenario))
        return cls(scenario, board, plane, scene, letter)

    def update(self, t: float) -> None:
        """Move the board to where the guide has it at time t."""
        if self.scenario.motion is None:
            return
        axis = np.asarray(self.scenario.motion.axis, float)
        axis /= np.linalg.norm(axis)
        pose = self.board.pose.copy()
        pose[:3, 3] += pose[:3, :3] @ axis * guide_offset(self.scenario, t)
        self.scene.planes[0] = self.plane.with_pose(pose)

    def marker_centre(self, tag_id: int, t: float) -> np.ndarray:
        """True 3-D centre of a marker at time t (base frame)."""
        self.update(t)
        pose = self.scene.planes[0].pose
        m = next(m for m in self.board.markers if m.tag_id == tag_id)
        return pose[:3, :3] @ np.append(m.centre, 0.0) + pose[:3, 3]

    def goal(self, t: float | np.ndarray) -> np.ndarray:
        """Desired feature s_G(t) [px]: (2,), or (n, 2) for n times (the path ahead)."""
        tr = self.scenario.trajectory
        if tr is None or self.letter is None:
            desired = np.asarray(self.scenario.desired_px, float)
            return desired if np.ndim(t) == 0 else np.tile(desired, (len(t), 1))
        pts = letter_path(self.scenario, self.letter)
        return sample_path(pts, tr.speed_px_s, np.asarray(t) - tr.settle_s)

    def following(self, t: float) -> bool:
        """True while the goal runs along a letter (where RMSE is measured)."""
        tr = self.scenario.trajectory
        if tr is None or self.letter is None:
            return False
        pts = letter_path(self.scenario, self.letter)
        return tr.settle_s <= t <= tr.settle_s + path_duration(pts, tr.speed_px_s) + 0.5
