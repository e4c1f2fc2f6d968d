"""The encoder state estimator: exact on exact readings, bad readings change nothing."""

import numpy as np
import pytest
from redpar_ros.estimation import EncoderStateEstimator
from redpar_ros.model import ModelError, RobotModel
from redpar_ros.sim import run, SimConfig


@pytest.fixture(scope='module')
def motion():
    return run(SimConfig(strategy='idc'))  # noise-free encoders along the default path


def test_exact_readings_give_the_plants_state(model, motion):
    est = EncoderStateEstimator(model)
    X = np.array([est.update(q, qd) for q, qd in zip(motion.q, motion.qdot)])
    assert np.abs(X[:, :3] - motion.pose).max() < 1e-12            # m, rad
    assert np.abs(X[:, 3:] - motion.velocity).max() < 1e-9         # m/s, rad/s
    # the velocity is the least-squares solution of J_q ydot = qdot (a second formulation)
    k = 1700
    Jq = np.array([np.gradient([model.drive_angles(motion.pose[k] + e)[i]
                                for e in (-1e-7 * d, 0 * d, 1e-7 * d)], 1e-7)[1]
                   for i in range(4) for d in np.eye(3)]).reshape(4, 3)
    ref = np.linalg.lstsq(Jq, motion.qdot[k], rcond=None)[0]
    np.testing.assert_allclose(X[k, 3:], ref, rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize('bad', [
    (np.full(4, np.nan), np.zeros(4)), (np.zeros(3), np.zeros(4)),
    (np.zeros(4), [0.0, 0.0, np.inf, 0.0]), ('abcd', np.zeros(4))])
def test_bad_readings_raise_and_leave_the_estimate_unchanged(model, motion, bad):
    a, b = EncoderStateEstimator(model), EncoderStateEstimator(model)
    for k in range(3):
        a.update(motion.q[k], motion.qdot[k])
        b.update(motion.q[k], motion.qdot[k])
    with pytest.raises(ModelError, match='encoders must give 4 finite'):
        a.update(*bad)
    assert np.array_equal(a.update(motion.q[3], motion.qdot[3]),
                          b.update(motion.q[3], motion.qdot[3]))


def test_readings_of_no_pose_raise_and_reset_restarts(model, motion):
    est = EncoderStateEstimator(model)
    est.update(motion.q[0], motion.qdot[0])
    with pytest.raises(ModelError):
        est.update(motion.q[0] + np.array([0.3, -0.3, 0.3, -0.3]), motion.qdot[0])
    est.reset(motion.pose[2000])
    X = est.update(motion.q[2000], motion.qdot[2000])
    assert np.abs(X[:3] - motion.pose[2000]).max() < 1e-12


def test_prepare_gives_the_same_estimate_with_one_evaluation_fewer():
    """
    Check that prepare() gives the same estimates with one evaluation fewer.

    prepare() computes the first iteration's kinematics ahead: bit for bit the same
    estimates, and the update after it evaluates the inverse kinematics once less.
    The evaluations are counted on the Python path (the C path's fit runs the same
    iterations in C, test_dynamics_c.py); the C path gives the same estimates.
    """
    noisy = run(SimConfig(strategy='idc', noise=1e-7, seed=3))
    accelerated = RobotModel.default()
    c_plain, c_ahead = EncoderStateEstimator(accelerated), EncoderStateEstimator(accelerated)
    model = RobotModel.default()             # its own: _fast_kin counted on the instance
    model._c = None                          # the Python path, whose calls can be counted
    calls = []
    real = model._fast_kin

    def counted(pose):
        calls.append(1)
        return real(pose)
    model._fast_kin = counted
    plain, ahead = EncoderStateEstimator(model), EncoderStateEstimator(model)
    on_path = {'plain': 0, 'ahead': 0}
    for k, (q, qd) in enumerate(zip(noisy.q, noisy.qdot)):
        n = len(calls)
        a = plain.update(q, qd)
        on_path['plain'] += len(calls) - n
        n = len(calls)
        b = ahead.update(q, qd)
        on_path['ahead'] += len(calls) - n
        np.testing.assert_array_equal(a, b, err_msg=f'sample {k}')
        assert ahead.prepare()
        np.testing.assert_array_equal(c_plain.update(q, qd), a, err_msg=f'C, sample {k}')
        np.testing.assert_array_equal(c_ahead.update(q, qd), a, err_msg=f'C, sample {k}')
        assert c_ahead.prepare()
    n = len(noisy.q)
    assert on_path['plain'] >= 2 * n                       # ~2-3 iterations an update
    assert on_path['ahead'] == on_path['plain'] - (n - 1), on_path
    # a reset drops what was prepared: the next update starts from the given pose
    ahead.reset(noisy.pose[0])
    np.testing.assert_array_equal(ahead.update(noisy.q[0], noisy.qdot[0]),
                                  EncoderStateEstimator(model, noisy.pose[0]).update(
                                      noisy.q[0], noisy.qdot[0]))


@pytest.mark.parametrize('noise, most', [(0.0, 1.05), (1e-7, 2.05)])
def test_the_quadratic_start_leaves_one_evaluation_on_the_path(noise, most):
    """
    Check that the quadratic start leaves one kinematics evaluation on the path.

    Started from the last three estimates extrapolated (exact for a pose quadratic in
    time) and prepared: without encoder noise the fit's first step lands within ~1e-9 m,
    so an update evaluates the kinematics once (the check of the step); the linear start
    of two estimates needed 1.8 on this path. With 1e-7 m of noise the noise sets the
    start's error: twice. The estimates stay the plant's pose.
    """
    res = run(SimConfig(strategy='idc', noise=noise, seed=3))
    model = RobotModel.default()
    calls, real = [], model._fast_kin
    model._fast_kin = lambda pose: (calls.append(1), real(pose))[1]
    est, on_path, worst = EncoderStateEstimator(model), 0, 0.0
    for k, (q, qd) in enumerate(zip(res.q, res.qdot)):
        n = len(calls)
        X = est.update(q, qd)
        on_path += len(calls) - n
        est.prepare()
        if noise == 0.0:
            worst = max(worst, float(np.abs(X[:3] - res.pose[k]).max()))
    per_update = on_path / len(res.q)
    print(f'noise {noise:g} m: {per_update:.3f} evaluations an update on the path')
    assert per_update <= most, per_update
    assert worst < 1e-12, worst


def test_velocity_uses_the_fits_last_jacobian(model, motion):
    """
    Check that the velocity from the fit's last Jacobian equals the one at the pose.

    The velocity from the Jacobian of the fit's last iteration equals the one at the
    pose itself (platform_velocity) to round-off.
    """
    est = EncoderStateEstimator(model)
    for k in range(0, len(motion.q), 97):
        X = est.update(motion.q[k], motion.qdot[k])
        ref = model.platform_velocity(X[:3], motion.qdot[k])
        np.testing.assert_allclose(X[3:], ref, rtol=0, atol=1e-12)


def test_a_first_guess_far_from_the_robot_is_not_taken_for_an_estimate(model):
    """
    Check that a first guess far from the robot is not taken for an estimate.

    A controller that starts mid-motion on a robot at rest seeds the fit with the
    reference pose there: the fit finds the robot, and the next fits start from what
    it found. (The guess used to count as the estimate before the first, so that the
    second start was extrapolated to twice the distance, out of the workspace; the
    failed update kept the history, and every later reading failed: seen in CI, the
    controller answered one state of the run.)
    """
    at_rest = np.array([0.07, 0.042, 0.0])               # the default trajectory's start
    reference = np.array([-0.0796492, 0.01861552, 0.07906615])  # ~1 s into its motion
    with pytest.raises(ModelError):                      # the old second start: 2 a - b
        model._fast_kin((2 * at_rest - reference).tolist())
    q = model.drive_angles(at_rest)
    est = EncoderStateEstimator(model, initial_pose=reference)
    for _ in range(5):
        X = est.update(q, np.zeros(4))
        assert np.abs(X[:3] - at_rest).max() < 1e-12 and np.abs(X[3:]).max() < 1e-12


def test_a_start_outside_the_workspace_is_fitted_again_from_the_last_estimate(model):
    """
    Check that a start outside the workspace is fitted again from the last estimate.

    The extrapolated start of a fit can leave the workspace (estimates far apart, a
    jump of the readings): the fit is tried again from the last estimate, and then
    from the first guess and the home pose, before the reading is refused.
    """
    at_rest = np.array([0.07, 0.042, 0.0])
    far = np.array([-0.0796492, 0.01861552, 0.07906615])
    est = EncoderStateEstimator(model)
    est.update(model.drive_angles(far), np.zeros(4))
    est.update(model.drive_angles(at_rest), np.zeros(4))   # next start 2 a - b: outside
    assert not est.prepare()                               # (its kinematics fail)
    X = est.update(model.drive_angles(at_rest), np.zeros(4))
    assert np.abs(X[:3] - at_rest).max() < 1e-12
    # readings of no pose are still refused, whatever the start
    with pytest.raises(ModelError):
        est.update(model.drive_angles(at_rest) + np.array([0.3, -0.3, 0.3, -0.3]), np.zeros(4))
