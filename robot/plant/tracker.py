"""A simulated electromagnetic tracker (NDI Aurora class) on the endoscope tip."""

from __future__ import annotations

import numpy as np

from robot.plant.simulator import Plant


class EMTracker:
    """Reads the plant's true inner-tip position with isotropic Gaussian noise.

    ``noise_rms`` [m] is the 3-D RMS error (Aurora: 0.48 mm), so each axis has
    sigma = noise_rms / sqrt(3). The tracker is registered to the nominal base frame.
    """

    def __init__(self, plant: Plant, noise_rms: float | None = None, seed: int = 0) -> None:
        self.plant = plant
        rms_mm = plant.config.tracker.noise_rms_mm if noise_rms is None else noise_rms * 1e3
        self.sigma = rms_mm * 1e-3 / np.sqrt(3.0)
        self._rng = np.random.default_rng(seed + 7919 * plant.config.seed)

    def read(self, samples: int = 1) -> np.ndarray:
        """Mean of ``samples`` readings of the tip position (3,) [m] in the base frame."""
        true = self.plant.state.frames["inner_tip"][:3, 3]
        noise = self._rng.normal(0.0, self.sigma, (samples, 3)).mean(axis=0)
        return true + noise
