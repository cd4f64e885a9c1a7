"""The inverse of the cables' play (robot/backlash.py) against the plant's dead band."""

from __future__ import annotations

import numpy as np

from robot.backlash import BacklashInverse

PLAY_M = 0.2e-3


def _dead_band(cable: np.ndarray, drive: np.ndarray) -> np.ndarray:
    """The plant's play (simulator.py ``_advance_actuators``): the cable moves only when its
    drive pushes it past half the play."""
    return np.clip(cable, drive - PLAY_M / 2, drive + PLAY_M / 2)


def _follow(compensation_m: float) -> np.ndarray:
    """Cables 1 and 5 through three reversals of a 0.5 mm sine; |cable - setpoint| per tick."""
    inverse = BacklashInverse(compensation_m)
    cable, setpoint, errors = np.zeros(8), np.zeros(8), []
    for k in range(1, 151):
        target = np.zeros(8)
        target[[1, 5]] = 0.5e-3 * np.sin(2 * np.pi * k / 50) * np.array([1.0, -1.0])
        drive = inverse.drives(setpoint, target)
        cable = _dead_band(cable, drive)
        assert np.allclose(inverse.cables(drive), target)  # the servo's view: the setpoint
        setpoint = target
        errors.append(np.abs(cable - target).max())
    return np.array(errors)


def test_with_the_true_play_the_cable_follows_its_setpoint_through_reversals() -> None:
    assert _follow(PLAY_M)[1:].max() < 1e-12  # from the second tick: the slack is taken up
    # without it, the cable lags by half the play after every reversal
    assert _follow(0.0).max() > 0.9 * PLAY_M / 2


def test_an_underestimated_play_leaves_only_the_rest_of_it() -> None:
    assert _follow(PLAY_M / 2)[1:].max() <= PLAY_M / 4 + 1e-12


def test_insertion_axes_and_resting_cables_keep_no_lead() -> None:
    inverse = BacklashInverse(PLAY_M)
    command = np.zeros(8)
    command[[0, 4]] = 1e-3  # insertion and extension: no cable, no play
    command[2] = 1e-7  # below the reversal distance: not a motion
    assert np.array_equal(inverse.drives(np.zeros(8), command), command)
