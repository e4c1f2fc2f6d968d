"""State estimation from the drive encoders, as the controller node does it."""

from __future__ import annotations

import numpy as np

from redpar_ros.model import ModelError

__all__ = ["EncoderStateEstimator"]


class EncoderStateEstimator:
    """Platform state X = (y, ydot) (6,) from the four drive encoders.

    The pose is the least-squares forward kinematics over the redundant
    measurement (:meth:`RobotModel.platform_pose`), warm-started from the last
    estimate; the velocity the least-squares solution of ``J_q ydot = qdot``.

    Parameters
    ----------
    model : RobotModel
    initial_pose : (3,) array_like [m, m, rad], optional
        First guess for the forward kinematics (the home pose by default).
    """

    def __init__(self, model, initial_pose=None):
        self.model = model
        self._guess = None if initial_pose is None else np.asarray(initial_pose, float)

    def reset(self, pose=None):
        """Forget the last estimate; ``pose`` (3,) becomes the next first guess."""
        self._guess = None if pose is None else np.asarray(pose, float)

    def update(self, q, qdot):
        """Estimate X (6,) from drive angles q (4,) [rad] and velocities qdot (4,) [rad/s].

        Raises
        ------
        ModelError
            When the angles fit no pose (the estimate is left unchanged).
        """
        q = np.asarray(q, float)
        qdot = np.asarray(qdot, float)
        if q.shape != (4,) or qdot.shape != (4,):
            raise ModelError(f"encoders must give 4 angles and 4 velocities, got "
                             f"{q.shape} and {qdot.shape}")
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(qdot))):
            raise ModelError("encoder readings must be finite")
        pose = self.model.platform_pose(q, guess=self._guess)
        vel = self.model.platform_velocity(pose, qdot)
        self._guess = pose
        return np.concatenate([pose, vel])
