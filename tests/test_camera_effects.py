"""A scenario's camera effects: latency, lost frames, noise, blur and gain, in the bench's
simulated camera and the console's alike."""

from __future__ import annotations

import numpy as np
import pytest

from app.console.factory import build_console
from robot import kinematics as K
from robot.meshes import static_circle_board
from robot.params import RobotParams
from servo.camera.model import default_camera
from servo.camera.sources import SimulatedCamera
from servo.render.renderer import EndoscopeRenderer, RenderSettings, Scene
from servo.render.textures import board_texture
from servo.scenarios.metrics import _runs
from servo.scenarios.runner import Trial
from servo.scenarios.schema import ScenarioError, load_scenario, scenario_from_dict

EFFECTS = {
    "latency_frames": 2,
    "dropped_fraction": 0.2,
    "noise_sigma": 5.0,
    "exposure": 0.8,
    "gain": 0.5,
    "vignetting": 0.1,
}


def _static(**effects: float) -> dict:
    return {**load_scenario("static").model_dump(), "camera_effects": effects}


def test_the_keys_round_trip_and_left_out_keys_keep_the_renderer_s_defaults() -> None:
    sc = scenario_from_dict(_static(**EFFECTS))
    assert sc.camera_effects.model_dump() == EFFECTS
    settings = sc.camera_effects.render_settings(RenderSettings(seed=3))
    assert (settings.noise_sigma, settings.exposure, settings.gain, settings.vignetting) == (
        5.0,
        0.8,
        0.5,
        0.1,
    )
    assert settings.seed == 3
    default = scenario_from_dict(_static(latency_frames=1)).camera_effects
    assert default.render_settings(RenderSettings()) == RenderSettings()


@pytest.mark.parametrize(
    "key, value",
    [
        ("latency_frames", -1),
        ("latency_frames", 1.5),
        ("dropped_fraction", 1.0),
        ("noise_sigma", -2.0),
        ("exposure", 1.5),
        ("gain", 0.0),
        ("vignetting", float("nan")),
        ("motion_blur", 1.0),
    ],
)
def test_a_bad_value_names_its_key(key: str, value: float) -> None:
    with pytest.raises(ScenarioError, match=f"camera_effects.{key}"):
        scenario_from_dict(_static(**{key: value}))


def _camera(params: RobotParams, **kw: float) -> SimulatedCamera:
    cam = default_camera()
    scene = Scene(planes=[board_texture(static_circle_board(params))])
    pose = K.camera_pose(np.zeros(6), params)
    renderer = EndoscopeRenderer(cam, RenderSettings(noise_sigma=0.0, exposure=0.0))
    return SimulatedCamera(cam, scene, lambda: pose, renderer, **kw)  # type: ignore[arg-type]


def test_lost_frames_leave_the_newest_that_arrived(params: RobotParams) -> None:
    sim = _camera(params, dropped_fraction=0.3, drop_seed=7)
    delivered = [sim.grab(at=k * 0.1) for k in range(200)]
    seqs = np.array([f.seq for f in delivered])
    assert seqs[0] == 1 and np.all(np.diff(seqs) >= 0)
    repeated = float(np.mean(np.diff(seqs) == 0))
    assert 0.2 < repeated < 0.4  # about the lost share, drawn from the seed
    assert sim.latest() is delivered[-1]
    again = _camera(params, dropped_fraction=0.3, drop_seed=7)
    assert [again.grab().seq for _ in range(200)] == list(seqs)  # seeded: the same losses
    # an older frame is older by the time it shows: the console's and the bench's age
    ages = np.array([k * 0.1 - f.t_capture for k, f in enumerate(delivered)])
    np.testing.assert_allclose(ages[np.diff(seqs, prepend=0) > 0], 0.0, atol=1e-12)
    assert ages.max() >= 0.2


def test_gain_scales_the_brightness(params: RobotParams) -> None:
    cam = default_camera()
    scene = Scene(planes=[board_texture(static_circle_board(params))])
    pose = K.camera_pose(np.zeros(6), params)
    nominal = EndoscopeRenderer(cam, RenderSettings(noise_sigma=0.0)).render(pose, scene)
    dark = EndoscopeRenderer(cam, RenderSettings(noise_sigma=0.0, gain=0.5)).render(pose, scene)
    assert dark.mean() == pytest.approx(0.5 * nominal.mean(), rel=0.05)


@pytest.mark.parametrize("frames", [1, 2])
def test_a_late_camera_s_marker_is_brought_in_and_held(params: RobotParams, frames: int) -> None:
    """One or two frames late is within the camera watchdog's bound (servo.toml, 2 periods).
    The MPC pairs each frame with its model as it was when the frame was shot, so the marker
    is brought in and held as with a camera on time (0.10 px over the last second): paired
    with the model now, it rang, 4.5 and 2.4 px at worst over the last second, and 13-15 px
    off on unseen seeds (docs/servoing.md, "A late camera")."""
    late = scenario_from_dict(_static(latency_frames=frames))
    trace = Trial(late, params, target=0).run(duration_s=4.0)
    assert not trace.alarms and np.nanmax(trace.error_px[-30:]) < 0.5


def test_the_bench_judges_latency_by_the_frame_s_age(params: RobotParams) -> None:
    """Three frames late is over the camera watchdog's bound: nothing is sent, and the third
    such frame in a row pauses SERVO, as it would in the console."""
    too_late = scenario_from_dict(_static(latency_frames=3))
    trace = Trial(too_late, params, target=0).run(duration_s=1.0)
    assert len(trace.alarms) == 1 and "camera frame 100 ms old" in trace.alarms[0][1]


@pytest.mark.parametrize("dropped", [0.2, 0.5])
def test_lost_frames_are_waited_out_and_three_stale_in_a_row_pause(
    params: RobotParams, dropped: float
) -> None:
    """A frame lost on its way leaves the one before, a period older: two frames of latency
    and one loss put it over the camera watchdog's bound. Such a frame sends nothing and SERVO
    goes on; the third in a row pauses (servo.toml ``camera_stale_max``), as in the console."""
    sc = scenario_from_dict(
        _static(latency_frames=2 if dropped < 0.5 else 1, dropped_fraction=dropped)
    )
    trace = Trial(sc, params, target=0).run(duration_s=4.0)
    stale = [k for k, s in enumerate(trace.status) if s == "stale"]
    assert stale  # the seeded losses did put frames over the bound
    longest = max((n for _, n in _runs(np.asarray(trace.status) == "stale")), default=0)
    if longest < 3:
        assert not trace.alarms  # each stale frame waited out ...
        assert "paused" not in trace.status and "ok" in trace.status[stale[0] + 1 :]
        assert np.nanmin(trace.error_px[-10:]) < sc.capture_px  # ... and the marker brought in
    else:
        assert len(trace.alarms) == 1 and "3 stale frames in a row" in trace.alarms[0][1]
        assert trace.status[-1] == "paused"


def test_the_simulated_console_shows_the_scenario_s_effects(params: RobotParams) -> None:
    sc = scenario_from_dict(_static(**EFFECTS))
    console = build_console(params, sc)
    for cam in console.loop.cameras.values():
        assert isinstance(cam, SimulatedCamera)
        assert (cam.latency_frames, cam.dropped_fraction) == (2, 0.2)
        assert cam.renderer.settings.gain == 0.5 and cam.renderer.settings.noise_sigma == 5.0


def test_a_frame_is_stepped_on_once(params: RobotParams, monkeypatch) -> None:
    """A loss leaves the last frame in place: within the age bound it is not stepped on again
    (the image has not changed: the step would plan again from what it planned on, and the
    Jacobian's update would read the motion since as no motion in the image). Nothing is sent
    on it, the trace says ``repeat``, and the outcome carries the step that ran on it (the
    console's telemetry shows that one)."""
    from servo.tick import ServoTick

    seen: list[tuple[int, object]] = []
    run = ServoTick.run

    def recorded(self, t, frame, *args, **kwargs):
        out = run(self, t, frame, *args, **kwargs)
        seen.append((frame.seq, out))
        return out

    monkeypatch.setattr(ServoTick, "run", recorded)
    sc = scenario_from_dict(_static(dropped_fraction=0.3))
    trace = Trial(sc, params, target=0).run(duration_s=3.0)
    stepped = [seq for seq, out in seen if out.step is not None]
    assert len(stepped) == len(set(stepped))  # no frame stepped on twice
    repeats = [(seq, out) for seq, out in seen if out.repeat is not None]
    assert repeats and trace.status.count("repeat") == len(repeats)  # the losses did repeat
    steps = {seq: out.step for seq, out in seen if out.step is not None}
    assert all(out.send is None and out.repeat is steps[seq] for seq, out in repeats)
    assert not trace.alarms and np.nanmin(trace.error_px[-10:]) < sc.capture_px
