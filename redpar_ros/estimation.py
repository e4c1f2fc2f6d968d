"""State estimation from the drive encoders, as the controller node does it."""

from __future__ import annotations

import numpy as np
from redpar_ros.model import _floats, ModelError

__all__ = ['EncoderStateEstimator']


class EncoderStateEstimator:
    """
    Platform state X = (y, ydot) (6,) from the four drive encoders.

    The pose is the least-squares forward kinematics over the redundant
    measurement (:meth:`RobotModel.platform_pose`), warm-started from the last
    three estimates extrapolated to the next sample (``3 y(k-1) - 3 y(k-2) +
    y(k-3)``, exact for a pose quadratic in time: the start is then off by about
    the jerk times dt^3 instead of yddot dt^2, ~1e-6 m, for the linear
    ``2 y(k-1) - y(k-2)`` of the second sample, or ydot dt, ~2e-4 m, for the
    last estimate alone; on the default trajectory without encoder noise the
    update then evaluates the kinematics 1.0 times instead of 1.8 after
    :meth:`prepare`, with 1e-7 m of noise 2.0 times either way); the velocity the
    least-squares solution of ``J_q ydot = qdot`` with the Jacobian of the fit's
    last iteration (its step was below 1e-13: the pose's own to ~1e-13).
    :meth:`prepare` computes the kinematics at the next start pose ahead (the
    first iteration's), so that an update after it does one ``_fast_kin``
    fewer on the path from the encoders to the torque (the same result).

    The first guess (``initial_pose``, :meth:`reset`) only starts the first
    fit: it is not an estimate, and the extrapolation uses estimates only.
    (It once was taken for the estimate before the first, so that a guess
    far from the robot, such as the reference of a controller that starts
    mid-motion on a robot at rest, extrapolated the second start to twice
    that distance: out of the workspace there, and since a failed update
    keeps the history, every later reading failed too.) When a fit from
    the extrapolated start fails, it is tried again from the last estimate,
    then from the first guess and the home pose, before the reading is
    refused: a start that left the workspace cannot block the estimator.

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
        self._seed = None if pose is None else _floats(pose, 3, 'pose')
        self._guess = self._before = self._third = None
        self._ahead = None

    def _start(self):
        """
        Return the next fit's start pose (3 floats), or None (the home pose).

        The first guess before the first estimate, then the last estimate,
        extrapolated linearly from two and quadratically from three.
        """
        last, before, third = self._guess, self._before, self._third
        if last is None:
            return self._seed
        if before is None:
            return last
        if third is None:
            return [2.0 * a - b for a, b in zip(last, before)]
        return [3.0 * (a - b) + c for a, b, c in zip(last, before, third)]

    def prepare(self):
        """
        Compute ahead the kinematics at the next update's start pose; True if done.

        Nothing changes but the time the next :meth:`update` takes (one
        inverse-kinematics evaluation fewer); :meth:`reset` drops it.
        """
        start = self._start()
        self._ahead = None
        if start is None:
            return False
        try:
            self._ahead = (start, self.model._fast_kin(start))
        except ModelError:  # the start pose is outside the workspace: update() says so
            return False
        return True

    def update(self, q, qdot):
        """
        Estimate X (6,) from drive angles q (4,) [rad] and velocities qdot (4,) [rad/s].

        Raises
        ------
        ModelError
            When the angles fit no pose, or a reading is not 4 finite numbers
            (the estimate is left unchanged).

        """
        try:
            q = _floats(q, 4, 'drive angles')
            qdot = _floats(qdot, 4, 'drive velocities')
        except ModelError as exc:
            raise ModelError(f'encoders must give 4 finite angles and 4 finite velocities: '
                             f'{exc}') from None
        model, ahead, self._ahead = self.model, self._ahead, None
        start = self._start()
        if start is None:
            start = model.home_pose.tolist()
        kin = ahead[1] if ahead is not None and ahead[0] == start else None
        try:
            pose, J = model._pose_fit(q, start, kin=kin)
        except ModelError as exc:
            pose, J = self._fit_again(q, start, exc)
        if J is None:  # ended on the iteration limit: the Jacobian at the pose itself
            J = model._fast_kin(pose)[1]
        vel = model._velocity_fit(J, qdot)
        self._third, self._before, self._guess = self._before, self._guess, pose
        return np.array([*pose, *vel])

    def _fit_again(self, q, tried, exc):
        """
        Fit again from the other starts after the one from ``tried`` failed with ``exc``.

        Returns the fit from the other starts (the last estimate, the first guess,
        the home pose); raises ``exc`` if all fail.
        """
        for start in (self._guess, self._seed, self.model.home_pose.tolist()):
            if start is None or start == tried:
                continue
            tried = start
            try:
                return self.model._pose_fit(q, start)
            except ModelError:
                pass
        raise exc
