"""Cameras: their model, sources (simulated, OpenCV, video), calibration files and JPEG."""


class CameraError(RuntimeError):
    """A camera source could not be opened or failed."""
