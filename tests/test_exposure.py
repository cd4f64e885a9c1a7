"""The console's simulated cameras (app/console/exposure.py): the tick never waits for a
render, and the sheath camera's render never holds up the endoscope's."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from app.console.exposure import SHEATH_EVERY, Exposure
from app.console.harness import wait_for
from servo.camera.model import default_camera
from servo.camera.sources import SimulatedCamera
from servo.render.renderer import RenderSettings, Scene

POSE = np.eye(4)


class GatedRenderer:
    """Renders a blank frame once its gate is open: a render as slow as a test needs."""

    def __init__(self) -> None:
        self.settings = RenderSettings()
        self.gate = threading.Event()
        self.gate.set()
        self.rendered = 0

    def render(self, pose, scene, motion=None, illumination=None) -> np.ndarray:
        self.gate.wait()
        self.rendered += 1
        return np.zeros((8, 8, 3), np.uint8)


def _camera(name: str) -> tuple[SimulatedCamera, GatedRenderer]:
    renderer = GatedRenderer()
    scene = Scene(planes=[])
    cam = SimulatedCamera(default_camera(name), scene, lambda: POSE, renderer)  # type: ignore[arg-type]
    return cam, renderer


@pytest.fixture
def exposure():
    made: list[Exposure] = []

    def build(*names: str) -> tuple[Exposure, dict[str, GatedRenderer]]:
        cams = {name: _camera(name) for name in names}
        ex = Exposure({name: cam for name, (cam, _) in cams.items()})
        made.append(ex)
        return ex, {name: r for name, (_, r) in cams.items()}

    yield build
    for ex in made:
        for name in ex.cameras:
            ex.cameras[name].renderer.gate.set()  # type: ignore[attr-defined]
        ex.stop()


def test_a_render_not_done_leaves_the_last_frame_and_is_taken_once_done(exposure) -> None:
    ex, renderers = exposure("inner")
    first = ex.frames(0.0, 100.0, 0, 1.0)["inner"]  # the first tick's: made inline
    ex.start(priority=0, nice=0)
    renderers["inner"].gate.clear()  # the next render is slow
    ex.schedule(1 / 30, 100.0 + 1 / 30, 1, 1.0)
    # the tick reads while the worker renders: it gets the last frame, a period older
    assert ex.frames(1 / 30, 100.0 + 1 / 30, 1, 1.0)["inner"] is first
    ex.schedule(2 / 30, 100.0 + 2 / 30, 2, 1.0)  # still rendering: nothing more is queued
    renderers["inner"].gate.set()
    assert wait_for(lambda: renderers["inner"].rendered == 2, 10.0)
    late = ex.frames(2 / 30, 100.0 + 2 / 30, 2, 1.0)["inner"]
    # the frame shows the tick it was exposed for (its age is the camera watchdog's to judge)
    assert late.seq == first.seq + 1 and late.t_capture == pytest.approx(100.0 + 1 / 30)
    ex.schedule(3 / 30, 100.0 + 3 / 30, 3, 1.0)
    assert wait_for(lambda: renderers["inner"].rendered == 3, 10.0)  # scheduled again
    assert ex.frames(3 / 30, 100.0 + 3 / 30, 3, 1.0)["inner"].seq == late.seq + 1


def test_a_slow_sheath_render_does_not_hold_up_the_endoscope_s_frame(exposure) -> None:
    ex, renderers = exposure("inner", "sheath")
    ex.frames(0.0, 100.0, 0, 1.0)
    ex.start(priority=0, nice=0)
    renderers["sheath"].gate.clear()
    tick = SHEATH_EVERY  # a tick both cameras render for
    ex.schedule(tick / 30, 100.0 + tick / 30, tick, 1.0)
    assert wait_for(lambda: renderers["inner"].rendered == 2, 10.0)
    frames = ex.frames(tick / 30, 100.0 + tick / 30, tick, 1.0)
    assert frames["inner"].t_capture == pytest.approx(100.0 + tick / 30)  # this tick's
    assert frames["sheath"].t_capture == pytest.approx(100.0)  # the sheath's last
