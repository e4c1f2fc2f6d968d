"""State estimation from the drive encoders, as the controller node does it."""

from __future__ import annotations

import numpy as np

from redpar_ros.model import ModelError, _floats

__all__ = ["EncoderStateEstimator"]


class EncoderStateEstimator:
    """Platform state X = (y, ydot) (6,) from the four drive encoders.

    The pose is the least-squares forward kinematics over the redundant
    measurement (:meth:`RobotModel.platform_pose`), warm-started from the last
    two estimates extrapolated to the next sample (``2 y(k-1) - y(k-2)``: the
    start is then off by about yddot dt^2, ~1e-6 m, instead of ydot dt, ~2e-4 m,
    which saves one Gauss-Newton iteration of about four); the velocity the
    least-squares solution of ``J_q ydot = qdot``.

    Parameters
    ----------
    model : RobotModel
    initial_pose : (3,) array_like [m, m, rad], optional
        First guess for the forward kinematics (the home pose by default).
    """

    def __init__(self, model, initial_pose=None):
        self.model = model
        self.reset(initial_pose)

    def reset(self, pose=None):
        """Forget the last estimates; ``pose`` (3,) becomes the next first guess."""
        self._guess = None if pose is None else _floats(pose, 3, "pose")
        self._before = None

    def update(self, q, qdot):
        """Estimate X (6,) from drive angles q (4,) [rad] and velocities qdot (4,) [rad/s].

        Raises
        ------
        ModelError
            When the angles fit no pose, or a reading is not 4 finite numbers
            (the estimate is left unchanged).
        """
        try:
            q = _floats(q, 4, "drive angles")
            qdot = _floats(qdot, 4, "drive velocities")
        except ModelError as exc:
            raise ModelError(f"encoders must give 4 finite angles and 4 finite velocities: "
                             f"{exc}") from None
        last, before = self._guess, self._before
        guess = last if before is None else [2.0 * a - b for a, b in zip(last, before)]
        pose = self.model.platform_pose(q, guess=guess).tolist()
        vel = self.model.platform_velocity(pose, qdot)
        self._before, self._guess = last, pose
        return np.concatenate([pose, vel])
