"""Which Jacobian the controller gets each step: analytic, the paper's blend, or measured.

* ``analytic``: J(k) from the kinematics at the model's q (the setpoint), eq. (jacobian).
* ``blend``: eq. (analyticalJ), J_hat(k) = (1 - w) J(k) + w J_hat(k-1).
* ``broyden``: the analytic J(k) plus a correction D learnt online by a guarded Broyden rank-one
  update from the observed feature change and the measured actuator change, so the estimate
  keeps the model's structure as the configuration changes and learns what the model gets
  wrong (the plant's stretch, friction, coupling, errors).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from robot import kinematics as K
from robot.params import RobotParams
from servo.camera.model import CameraModel
from servo.jacobian import (
    BlendedJacobian,
    BroydenJacobian,
    CameraMotion,
    camera_motion,
    image_jacobian,
    measured_image_jacobian,
)

UpdateMode = Literal["analytic", "blend", "broyden"]


@dataclass
class JacobianEstimator:
    params: RobotParams
    camera_model: CameraModel
    mode: UpdateMode = "broyden"
    camera: str = "inner"
    broyden_alpha: float = 0.1
    broyden_min_step: float = 1e-5  # [m] of actuator motion between frames
    max_correction: float = 0.5  # |D| at most this fraction of |J(k)| (Frobenius)
    forgetting: float = 0.98  # D decays each step: what hysteresis taught it fades
    max_innovation: float = 1.0  # skip updates whose residual exceeds this times |J dq|
    weight: float = 0.0  # the blend's w (recorded for the console and sessions)
    # the tracker's J_hat(0) of the inner tip (3, 8), base frame, eq. (jhat0), measured at
    # the configuration the run starts from: the first estimate's translation (blend, broyden)
    initial_tip_jacobian: np.ndarray | None = None
    _blend: BlendedJacobian | None = field(default=None, repr=False)
    _correction: BroydenJacobian | None = field(default=None, repr=False)
    _last_analytic: np.ndarray | None = field(default=None, repr=False)
    motion: CameraMotion | None = field(default=None, repr=False)  # the camera at the last q

    def analytic(self, q: np.ndarray, feature: np.ndarray, depth: float) -> np.ndarray:
        """Eq. (jacobian) at q; also keeps the camera's pose and position Jacobian there."""
        self.motion = camera_motion(q, self.params, self.camera)  # type: ignore[arg-type]
        return image_jacobian(
            q,
            self.params,
            self.camera_model,
            feature.reshape(-1, 2),
            depth,
            self.camera,
            motion=self.motion,  # type: ignore[arg-type]
        )

    def estimate(
        self, q: np.ndarray, feature: np.ndarray, goal: np.ndarray, depth: float
    ) -> np.ndarray:
        j = self.analytic(q, feature, depth)
        self._last_analytic = j
        if self.mode == "analytic":
            return j
        j0 = self._measured_start(q, feature, depth)
        if self.mode == "blend":
            if self._blend is None:
                self._blend = BlendedJacobian(self.camera_model.fx, estimate=j0)
                if j0 is not None:
                    return j0  # k = 0: J_hat(0) itself; eq. (analyticalJ) from k = 1
            out = self._blend.update(j, feature, goal)
            self.weight = self._blend.weight
            return out
        if self._correction is None:
            start = np.zeros_like(j) if j0 is None else j0 - j  # what the tracker saw
            self._correction = BroydenJacobian(
                start, alpha=self.broyden_alpha, min_step=self.broyden_min_step
            )
        d = self._correction.estimate * self.forgetting
        cap = self.max_correction * np.linalg.norm(j)
        if np.linalg.norm(d) > cap:  # hysteresis and reversals can mislead the update
            d = d * (cap / np.linalg.norm(d))
        self._correction.estimate = d
        return j + d

    def _measured_start(self, q: np.ndarray, feature: np.ndarray, depth: float):
        """The image Jacobian from the tracker's J_hat(0), on the run's first estimate only."""
        used = self._blend is not None or self._correction is not None
        if self.initial_tip_jacobian is None or used:
            return None
        fr = K.frames(K.configuration(q, self.params), self.params)
        tip_to_camera = fr[f"{self.camera}_camera"][:3, 3] - fr["inner_tip"][:3, 3]
        assert self.motion is not None  # analytic() ran first
        return measured_image_jacobian(
            self.initial_tip_jacobian,
            self.motion,
            tip_to_camera,
            self.camera_model,
            feature.reshape(-1, 2),
            depth,
        )

    def observe(self, dq: np.ndarray, ds: np.ndarray) -> None:
        """The measured actuator change and the feature change it caused (broyden only)."""
        if self.mode != "broyden" or self._correction is None or self._last_analytic is None:
            return
        ds = np.asarray(ds, float)
        if np.linalg.norm(ds) < self._correction.min_feature_px:
            self._correction.rejected += 1  # within the detection noise
            return
        predicted = self._last_analytic @ np.asarray(dq, float)
        residual = ds - predicted
        if np.linalg.norm(residual) > self.max_innovation * np.linalg.norm(predicted):
            # more image motion than any plausible Jacobian error explains: an external
            # disturbance (forceps, a moving target), not something to learn
            self._correction.rejected += 1
            return
        self._correction.update(dq, residual)  # D dq should explain what J(k) dq did not
