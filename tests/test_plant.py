"""The plant simulator: nominal with effects off, the acceptance effects with them on."""

from __future__ import annotations

import numpy as np
import pytest

from robot import kinematics as K
from robot.driver import RobotDriver
from robot.params import RobotParams
from robot.plant import EMTracker, ForcepsDisturbance, Plant, PlantConfig
from robot.plant.characterise import (
    hysteresis_loop,
    open_loop_errors,
    random_configurations,
    reversal_dead_zone,
    settle,
)
from robot.simulated_driver import SimulatedRobot


def test_effects_off_equals_the_nominal_model(params: RobotParams, plant_config: PlantConfig):
    off = plant_config.all_off()
    for phi in random_configurations(params, 6, 3):
        plant = Plant(params, off)
        settle(plant, K.actuators(phi, params), 6.0)
        for name in ("sheath_tip", "inner_tip", "inner_camera", "sheath_camera"):
            nominal = K.frames(phi, params)[name]
            np.testing.assert_allclose(plant.state.frames[name], nominal, atol=1e-12)
        np.testing.assert_allclose(plant.state.measured_q, K.actuators(phi, params), atol=1e-15)


def test_deterministic_for_a_seed(params: RobotParams, plant_config: PlantConfig) -> None:
    phi = random_configurations(params, 1, 5)[0]
    q = K.actuators(phi, params)
    runs = []
    for _ in range(2):
        plant = Plant(params, plant_config)
        settle(plant, q, 1.0)
        runs.append(plant.state.frames["inner_tip"])
    np.testing.assert_array_equal(runs[0], runs[1])
    other = Plant(params, plant_config.with_overrides({"seed": 99}))
    settle(other, q, 1.0)
    assert np.abs(other.state.frames["inner_tip"] - runs[0]).max() > 1e-5


def test_open_loop_error_is_3_to_10_percent(params: RobotParams, plant_config: PlantConfig):
    err = open_loop_errors(params, plant_config, n=20, seed=2)
    assert 0.03 <= np.median(err) <= 0.10


def test_hysteresis_with_friction(params: RobotParams, plant_config: PlantConfig) -> None:
    loop = hysteresis_loop(params, plant_config, steps=16, hold_s=0.3)
    assert loop.area_deg2 > 0.0
    assert loop.width_deg >= 2.0  # several degrees
    no_friction = plant_config.with_overrides(
        {"cables": {"friction_enabled": False}, "backlash": {"enabled": False}}
    )
    assert hysteresis_loop(params, no_friction, steps=16).width_deg < 0.1


def test_dead_zone_on_reversal(params: RobotParams, plant_config: PlantConfig) -> None:
    with_play = reversal_dead_zone(params, plant_config)
    without = reversal_dead_zone(
        params, plant_config.with_overrides({"backlash": {"enabled": False}})
    )
    assert with_play >= 0.05e-3 and with_play > 2 * without


def test_cables_only_pull(params: RobotParams, plant_config: PlantConfig) -> None:
    plant = Plant(params, plant_config)
    settle(plant, K.actuators(np.array([0.02, 1.0, 0.3, 0.02, 0.8, 2.0]), params), 2.0)
    st = plant.state
    assert (st.tensions >= 0).all() and st.slack.any()


def test_actuator_limits_lag_and_quantisation(params: RobotParams, plant_config: PlantConfig):
    plant = Plant(params, plant_config)
    target = params.q_max * 2  # beyond the limits
    plant.step(target, 0.1)
    moved = plant.state.motor_q
    assert np.all(np.abs(moved) <= params.qdot_max * 0.1 + 1e-15)  # speed limit
    settle(plant, target, 12.0)
    np.testing.assert_allclose(plant.state.motor_q, params.q_max, atol=1e-6)  # travel limit
    res = plant_config.actuators.encoder_resolution_um * 1e-6
    q_meas = plant.state.measured_q
    np.testing.assert_allclose(q_meas / res, np.round(q_meas / res), atol=1e-6)
    with pytest.raises(ValueError, match="finite"):
        plant.step(np.full(8, np.nan), 0.01)


def test_hard_stop(params: RobotParams, plant_config: PlantConfig) -> None:
    cfg = plant_config.with_overrides({"geometry_errors": {"enabled": False}})
    plant = Plant(params, cfg)
    q = np.zeros(8)
    q[2] = -params.sheath.cable_stroke  # pull cable 2 to its stroke limit
    q[1] = q[3] = params.sheath.cable_stroke / 2
    settle(plant, q, 4.0)
    from robot.plant.characterise import sheath_bend

    assert sheath_bend(plant) <= params.sheath_max_bend + 1e-9


def test_coupling_changes_the_endoscope(params: RobotParams, plant_config: PlantConfig) -> None:
    phi = np.array([0.02, 1.2, 0.0, 0.03, 0.6, 0.0])
    tips = []
    for enabled in (True, False):
        plant = Plant(params, plant_config.with_overrides({"coupling": {"enabled": enabled}}))
        settle(plant, K.actuators(phi, params), 5.0)
        tips.append(plant.state.frames["inner_tip"][:3, 3])
    assert np.linalg.norm(tips[0] - tips[1]) > 1e-4


def test_forceps_disturbance_moves_the_tip(params: RobotParams, plant_config: PlantConfig):
    phi = np.array([0.02, 0.6, 1.0, 0.03, 0.5, 0.0])
    plant = Plant(params, plant_config)
    settle(plant, K.actuators(phi, params), 4.0)
    before = plant.state.frames["inner_tip"][:3, 3].copy()
    plant.disturbances.append(ForcepsDisturbance(start_s=plant.t, duration_s=2.0))
    settle(plant, K.actuators(phi, params), 1.0)
    assert np.linalg.norm(plant.state.frames["inner_tip"][:3, 3] - before) > 0.3e-3


def test_tracker_noise(params: RobotParams, plant_config: PlantConfig) -> None:
    plant = Plant(params, plant_config)
    tracker = EMTracker(plant, seed=1)
    true = plant.state.frames["inner_tip"][:3, 3]
    samples = np.array([tracker.read() for _ in range(4000)])
    rms = np.sqrt(((samples - true) ** 2).sum(1).mean())
    assert rms == pytest.approx(0.48e-3, rel=0.05)


def test_simulated_driver_is_a_robot_driver(params: RobotParams, plant_config: PlantConfig):
    drv = SimulatedRobot(params, plant_config)
    assert isinstance(drv, RobotDriver)
    q = K.actuators(np.array([0.01, 0.3, 0.0, 0.0, 0.0, 0.0]), params)
    drv.command(q)
    for _ in range(60):
        drv.advance(1 / 30)
    state = drv.read_state()
    assert np.abs(state.q - q).max() < 1e-4 and state.truth is not None
    drv.stop()
    np.testing.assert_allclose(drv.read_state().setpoint, drv.plant.state.motor_q)
    with pytest.raises(ValueError):
        drv.command(np.array([np.inf] * 8))
    assert drv.health().ok


def test_a_cable_offset_bias_scales_every_rho(params: RobotParams, plant_config: PlantConfig):
    """A systematic rho error (the scenario's plant bias) on top of a zero spread: every
    cable's rho is the nominal one times 1 + bias, for any seed."""
    from robot.plant.truth import draw_truth

    over = {"geometry_errors": {"cable_offset_pct": 0.0, "cable_offset_bias_pct": 10.0}}
    for seed in (0, 7):
        truth = draw_truth(params, plant_config.with_overrides({**over, "seed": seed}))
        assert truth.sheath.rho == pytest.approx(np.full(3, 1.1 * params.sheath.cable_offset))
        assert truth.endoscope.rho == pytest.approx(np.full(3, 1.1 * params.endoscope.cable_offset))


def test_the_tip_stalls_at_a_wall_and_feels_its_force(params: RobotParams, plant_config):
    """Insertion 20 mm past a ventricle wall, set directly (no controller, no fixture): the
    plant's drives stall where the tip indents the wall by max_indentation_mm, the wall's
    force is the spring's along the wall's normal (out of the tissue), and every step is
    within the bound. Without the walls the same command puts the tip far into tissue."""
    from servo.scenarios.runner import start_q
    from servo.scenarios.schema import load_scenario
    from servo.scenarios.world import walls_of

    scenario = load_scenario("biopsy")
    q0, walls = start_q(scenario, params), walls_of(scenario, params)
    target = q0 + np.r_[0.020, np.zeros(7)]
    limit = plant_config.contact.max_indentation_mm * 1e-3
    touching = Plant(params, plant_config, q0, walls)
    through = Plant(params, plant_config, q0)
    deepest = 0.0
    for _ in range(90):  # 3 s at 30 Hz: the stage alone would go all the way
        deepest = max(deepest, touching.step(target, 1 / 30).indentation_m)
        through.step(target, 1 / 30)
    st = touching.state
    assert st.stalled and 0.5 * limit < deepest <= limit + 1e-9
    assert st.motor_q[0] < target[0] - 0.005  # the stage stopped well short of its setpoint
    k = plant_config.contact.wall_stiffness_N_per_mm * 1e3
    assert np.linalg.norm(st.contact_force) == pytest.approx(k * st.indentation_m)
    tip = st.frames["inner_tip"][:3, 3]
    pushed = tip + 1e-4 * st.contact_force / np.linalg.norm(st.contact_force)
    assert walls.distance(pushed[None])[0] > walls.distance(tip[None])[0]  # out of the tissue
    free_tip = through.state.frames["inner_tip"][:3, 3]
    assert walls.distance(free_tip[None])[0] < -0.005  # no walls: 5 mm and more into tissue
    assert through.state.indentation_m == 0.0 and not through.state.stalled


def test_friction_turns_over_the_cable_s_reversal_length() -> None:
    """Dahl's law over x_c = 2 mu alpha T / k_c (robot/plant/mechanics.py): a reversal of a
    tenth of it turns the friction by about a fifth of its swing, five x_c turn it all; a
    rigid or a slack cable turns at once; a cable at rest keeps it."""
    from robot.plant.mechanics import friction_direction

    mu, alpha, compliance = 0.12, 1.0, np.full(3, 0.2e-3)  # 0.2 mm/N
    tension = np.array([2.0, 2.0, 0.0])
    x_c = 2 * mu * alpha * 2.0 * 0.2e-3  # 96 um
    sigma = np.ones(3)
    small = friction_direction(sigma, np.full(3, -0.1 * x_c), tension, alpha, mu, compliance)
    assert small[0] == pytest.approx(1 - 2 * (1 - np.exp(-0.1)))  # 0.81
    assert small[2] == -1.0  # slack: nothing to turn over
    full = friction_direction(sigma, np.full(3, -5 * x_c), tension, alpha, mu, compliance)
    assert full[0] == pytest.approx(-1.0, abs=0.015)
    rigid = friction_direction(sigma, np.full(3, -1e-9), tension, alpha, mu, np.zeros(3))
    np.testing.assert_array_equal(rigid, -np.ones(3))
    rest = friction_direction(small, np.zeros(3), tension, alpha, mu, compliance)
    np.testing.assert_array_equal(rest, small)


def test_a_micrometre_reversal_does_not_flip_the_whole_friction(
    params: RobotParams, plant_config: PlantConfig
) -> None:
    """A taut, bent sheath: its cables sent back by 1 um (with no play or lag in the way)
    move the tip by about what 1 um of cable does, not by the whole friction hysteresis
    that a full reversal (0.2 mm) shows."""
    cfg = plant_config.with_overrides(
        {"backlash": {"enabled": False}, "actuators": {"lag_enabled": False}}
    )
    q = K.actuators(np.array([0.0, 0.8, np.pi / 2, 0.0, 0.0, 0.0]), params)
    direction = q / np.linalg.norm(q[1:4])  # along the bend's cable motion

    def tip_moved_back_by(back_m: float) -> float:
        plant = Plant(params, cfg)
        settle(plant, q, 1.0)
        before = plant.state.frames["sheath_tip"][:3, 3].copy()
        settle(plant, q - direction * back_m, 1.0)
        return float(np.linalg.norm(plant.state.frames["sheath_tip"][:3, 3] - before))

    per_um_full = tip_moved_back_by(200e-6) / 200
    assert tip_moved_back_by(1e-6) < 3 * per_um_full
