"""The robot's proximity colours in the 3-D scene, from the telemetry's clearances to the
ventricle walls (``wall_mm``: [tip, whole body, the endoscope's exposed segment, the sheath]).

One palette for every part, as on a traffic light: a part keeps its own colour while clear,
turns yellow where the wall fixture slows motion toward the wall (inside ``slow``), red at
the margin where it stops it (within 0.05 mm of it: a step is cut where it meets the margin,
from just above). The sheath lies on its access tract and passes the foramen's rim with
tenths of a millimetre by design, so it has no slowing band: it turns yellow where it
touches a wall, red where the fixture stops it (it would press deeper than
``sheath_press_mm``) or it is past that.
"""

from __future__ import annotations

Colour = tuple[int, int, int]

# opaque and saturated, one colour per segment, none like the phantom's or the background
ROBOT_COLOURS: dict[str, Colour] = {
    "rigid_tube": (200, 205, 215),
    "sheath": (0, 170, 255),  # the outer, proximal bending segment
    "endoscope": (255, 140, 0),  # the inner, distal segment
    "tip_housing": (245, 245, 245),  # white: clear of the walls
    "inner_camera": (30, 30, 30),
    "sheath_camera": (30, 30, 30),
}

NEAR_WALL: Colour = (255, 235, 40)  # yellow: slowed toward the wall
AT_WALL: Colour = (255, 30, 30)  # red: stopped at the margin, or in tissue
AT_MARGIN_MM = 0.05  # a part this close above the margin is at it (a cut step's landing)


def proximity_colour(
    clear: Colour, clearance_mm: float, margin_mm: float, slow_mm: float
) -> Colour:
    """A part's colour by its clearance [mm]: ``clear`` at or beyond ``slow_mm``, yellow
    above the margin, red at it."""
    if clearance_mm >= slow_mm:
        return clear
    return NEAR_WALL if clearance_mm > margin_mm + AT_MARGIN_MM else AT_WALL


def sheath_colour(clear: Colour, clearance_mm: float, press_mm: float, stopped: bool) -> Colour:
    """The sheath's colour by its clearance [mm]: its own in the fluid, yellow touching a
    wall, red where the fixture stops it (``stopped``) or past its press."""
    if clearance_mm >= 0.0 and not stopped:
        return clear
    return AT_WALL if stopped or clearance_mm < -press_mm else NEAR_WALL


def robot_colours(
    wall_mm: list[float] | None,
    margin_mm: float,
    slow_mm: float,
    sheath_press_mm: float,
    sheath_stopped: bool = False,
) -> dict[str, Colour]:
    """The colours of the parts the walls concern (tip housing, endoscope, sheath) for one
    telemetry's ``wall_mm`` (None, no anatomy: their own colours; ``sheath_stopped``: the
    fixture's sheath stop among its active constraints). A session recorded before the
    segments were measured has [tip, body]: only the tip is coloured then."""
    own = {b: ROBOT_COLOURS[b] for b in ("tip_housing", "endoscope", "sheath")}
    if wall_mm is None:
        return own
    shown = {
        **own,
        "tip_housing": proximity_colour(own["tip_housing"], wall_mm[0], margin_mm, slow_mm),
    }
    if len(wall_mm) >= 4:
        segment_mm, sheath_mm = wall_mm[2], wall_mm[3]
        shown["endoscope"] = proximity_colour(own["endoscope"], segment_mm, margin_mm, slow_mm)
        shown["sheath"] = sheath_colour(own["sheath"], sheath_mm, sheath_press_mm, sheath_stopped)
    return shown
