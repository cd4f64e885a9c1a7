"""Boards as data: a scenario's ``[board_layout]`` (distance, tag size, the static circle)."""

from __future__ import annotations

import numpy as np
import pytest

from robot.params import MM, RobotParams
from servo.scenarios.bench import run_scenario
from servo.scenarios.schema import ScenarioError, load_scenario, scenario_from_dict
from servo.scenarios.world import check_targets, make_board

LAYOUT = {
    "distance_mm": 30.0,
    "tag_size_mm": 2.5,
    "markers": 8,
    "circle_radius_mm": 6.0,
    "spacing_deg": 45.0,
    "start_deg": 22.5,
}


def _static(targets: list[int] | None = None, **layout: float) -> dict:
    data = {**load_scenario("static").model_dump(), "board_layout": layout}
    data["jacobian"]["desired_depth_mm"] = None  # z*: the board's distance
    if targets is not None:
        data["targets"] = targets
    return data


def test_a_layout_round_trips_into_the_board(params: RobotParams) -> None:
    sc = scenario_from_dict(_static(**LAYOUT))
    assert sc.board_layout.model_dump() == LAYOUT
    board = make_board(sc, params)
    assert [m.tag_id for m in board.markers] == list(range(8))
    centres = np.array([m.centre for m in board.markers])
    np.testing.assert_allclose(np.linalg.norm(centres, axis=1), 6.0 * MM)
    angles = np.rad2deg(np.arctan2(centres[:, 1], centres[:, 0])) % 360
    np.testing.assert_allclose(angles, 22.5 + 45.0 * np.arange(8))
    assert all(m.size == pytest.approx(2.5 * MM) for m in board.markers)
    assert board.pose[2, 3] == pytest.approx(params.sheath_length + 30.0 * MM)
    assert sc.desired_depth_m() == pytest.approx(30.0 * MM)
    # nothing given: the paper's board
    paper = make_board(scenario_from_dict(_static()), params)
    assert len(paper.markers) == 6 and paper.pose[2, 3] == pytest.approx(
        params.sheath_length + 20.0 * MM
    )


@pytest.mark.parametrize(
    "layout, named",
    [
        ({"distance_mm": 0.0}, "board_layout.distance_mm"),
        ({"markers": 0}, "board_layout.markers"),
        ({"tag_size_mm": float("inf")}, "board_layout.tag_size_mm"),
        ({"spacing_deg": -10.0}, "board_layout.spacing_deg"),
        ({"markers": 12, "circle_radius_mm": 3.0}, "overlap"),
        ({"colour": "red"}, "board_layout.colour"),
    ],
)
def test_a_bad_layout_names_its_key(layout: dict, named: str) -> None:
    with pytest.raises(ScenarioError, match=named):
        scenario_from_dict(_static(**layout))


def test_the_pineal_marker_has_no_layout_and_targets_must_be_on_the_board(
    params: RobotParams,
) -> None:
    biopsy = load_scenario("biopsy").model_dump()
    with pytest.raises(ScenarioError, match="board_layout"):
        scenario_from_dict({**biopsy, "board_layout": {"distance_mm": 30.0}})
    sc = scenario_from_dict(_static(targets=[0, 7], markers=6))
    with pytest.raises(ValueError, match=r"targets \[7\] are not on its"):
        check_targets(sc, params)


def test_a_farther_denser_board_is_servoed(params: RobotParams) -> None:
    """A case the paper did not run: eight smaller tags on a 6 mm circle 30 mm away."""
    sc = scenario_from_dict(_static(targets=[3], **LAYOUT))
    res = run_scenario(sc, params, "mpc", seed=0, duration_s=5.0, max_trials=1)
    assert res.metrics["terminal_error_px"] < 5.0
    assert res.metrics["time_s"] < 2.0  # to within the capture tolerance
