"""
Tests of redpar_ros.model against independent references.

The references are built here, not taken from the model:

* finite differences of the model's own s(y) for R and Rdot ydot (complex-step
  is not available: ``RobotModel.s`` casts its argument to float);
* an own inverse kinematics written from the YAML values and the assembly-mode
  formula of the reference robot, for the arm lengths, the body positions, the
  kinetic and potential energy and the mass matrix;
* a tight DOP853 integration for energy conservation;
* finite differences of the forward dynamics for the linearisation;
* the 27-coordinate pieces of eq. (1) for the 3-coordinate terms.

Every test runs for the reference robot (no gravity) and for its vertical
variant (g = (0, -9.81)) at seeded random states of the working region.
"""

import copy
import math
import warnings

from conftest import ACCELERATIONS, GRAVITY, POSES, STATE_IDS, TOL, TORQUES, VELOCITIES
import numpy as np
import pytest
from redpar_ros.model import ModelError, RobotModel
from scipy.integrate import solve_ivp
import yaml

STATES = list(zip(POSES, VELOCITIES, TORQUES, ACCELERATIONS))
state_params = pytest.mark.parametrize('state', STATES, ids=STATE_IDS)

# Indices of angles in s (27,): q_i and phi_i of each leg (the platform psi is not wrapped).
ANGLE_IDX = np.array([6 * i + k for i in range(4) for k in (2, 5)])


def wrap(a):
    """Angles wrapped into [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def s_diff(a, b):
    """s(a) - s(b) with the leg angles' difference wrapped."""
    d = np.asarray(a) - np.asarray(b)
    d[..., ANGLE_IDX] = wrap(d[..., ANGLE_IDX])
    return d


# ------------------------------------------------------------ own kinematics
class OwnRobot:
    """The 4-RRR robot written from the YAML file alone (independent of model.py)."""

    def __init__(self, path, gravity=(0.0, 0.0)):
        with open(path) as fh:
            d = yaml.safe_load(fh)
        geo, ine = d['geometry'], d['inertia']
        self.A = np.array(geo['drive_axes'], float)
        b = np.deg2rad(geo['platform_joint_angles_deg'])
        self.c = geo['platform_joint_radius'] * np.stack([np.cos(b), np.sin(b)], 1)
        self.l1 = float(geo['proximal_length'])
        self.l2 = float(geo['distal_length'])
        self.mode = np.array(geo['assembly_mode'], float)
        self.m_p, self.I_p = ine['proximal_mass'], ine['proximal_inertia']
        self.m_d, self.I_d = ine['distal_mass'], ine['distal_inertia']
        self.m_E, self.I_E = ine['platform_mass'], ine['platform_inertia']
        self.J_r = ine['rotor_inertia']
        self.gravity = np.array(gravity, float)

    def bodies(self, y):
        """Body positions and angles at pose y from the reference robot's IK formula."""
        x, yy, psi = y
        rot = np.array([[math.cos(psi), -math.sin(psi)], [math.sin(psi), math.cos(psi)]])
        C = np.array([x, yy]) + self.c @ rot.T
        d = C - self.A
        D = np.hypot(d[:, 0], d[:, 1])
        q = (np.arctan2(d[:, 1], d[:, 0])
             + self.mode * np.arccos((self.l1 ** 2 + D ** 2 - self.l2 ** 2) / (2 * self.l1 * D)))
        u = np.stack([np.cos(q), np.sin(q)], 1)
        B = self.A + self.l1 * u
        P = self.A + 0.5 * self.l1 * u
        Dc = 0.5 * (B + C)
        w = C - B
        phi = np.arctan2(w[:, 1], w[:, 0])
        return {'q': q, 'B': B, 'C': C, 'P': P, 'D': Dc, 'phi': phi, 'E': np.array([x, yy]),
                'psi': psi}

    def coords(self, y):
        """Generalised body coordinates (27,) in the order of the model's s(y)."""
        b = self.bodies(y)
        legs = np.column_stack([b['P'], b['q'], b['D'], b['phi']])
        return np.concatenate([legs.ravel(), b['E'], [b['psi']]])

    def weights(self):
        leg = [self.m_p, self.m_p, self.I_p + self.J_r, self.m_d, self.m_d, self.I_d]
        return np.concatenate([np.tile(leg, 4), [self.m_E, self.m_E, self.I_E]])

    def velocities(self, y, yd, h=1e-6):
        """Return the (27,) body coordinate velocities by central differences along y + t yd."""
        y, yd = np.asarray(y, float), np.asarray(yd, float)
        return s_diff(self.coords(y + h * yd), self.coords(y - h * yd)) / (2 * h)

    def kinetic_energy(self, y, yd):
        """Return the sum 1/2 m v^2 + 1/2 I w^2 over all bodies (rotor inertia turns with q)."""
        v = self.velocities(y, yd)
        legs = v[:24].reshape(4, 6)
        ke = 0.0
        for P_x, P_y, qd, D_x, D_y, phid in legs:
            ke += 0.5 * self.m_p * (P_x ** 2 + P_y ** 2) + 0.5 * (self.I_p + self.J_r) * qd ** 2
            ke += 0.5 * self.m_d * (D_x ** 2 + D_y ** 2) + 0.5 * self.I_d * phid ** 2
        ke += 0.5 * self.m_E * (v[24] ** 2 + v[25] ** 2) + 0.5 * self.I_E * v[26] ** 2
        return ke

    def jacobian(self, y, h=1e-6):
        """d(body coordinates)/dy (27, 3) by central differences."""
        y = np.asarray(y, float)
        cols = [s_diff(self.coords(y + h * e), self.coords(y - h * e)) / (2 * h)
                for e in np.eye(3)]
        return np.column_stack(cols)

    def mass_matrix(self, y):
        J = self.jacobian(y)
        return J.T @ (self.weights()[:, None] * J)

    def potential_energy(self, y):
        b = self.bodies(y)
        mr = self.m_p * b['P'].sum(0) + self.m_d * b['D'].sum(0) + self.m_E * b['E']
        return -float(self.gravity @ mr)


@pytest.fixture(scope='module')
def own(robot_yaml_path):
    return {'reference': OwnRobot(robot_yaml_path),
            'gravity': OwnRobot(robot_yaml_path, GRAVITY)}


def own_for(own, model):
    return own['gravity'] if np.any(model.gravity != 0.0) else own['reference']


def rel_err(a, b):
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300))


# ------------------------------------------------------------ R and Rdot ydot
@state_params
def test_R_matches_central_differences_of_s(any_model, state):
    y = state[0]
    h = TOL.fd_step
    fd = np.column_stack([s_diff(any_model.s(y + h * e), any_model.s(y - h * e)) / (2 * h)
                          for e in np.eye(3)])
    R = any_model.R(y)
    assert R.shape == (27, 3)
    assert rel_err(R, fd) < TOL.fd_rtol


@state_params
def test_Rdot_ydot_matches_second_difference_of_s(any_model, state):
    """d^2/dt^2 s(y + t ydot) at t = 0 (ydot constant, yddot = 0) is Rdot ydot."""
    y, yd = state[0], state[1]
    s0 = any_model.s(y)

    def second_difference(h):
        return (s_diff(any_model.s(y + h * yd), s0) + s_diff(any_model.s(y - h * yd), s0)) / h ** 2

    h = TOL.fd2_step
    d1, d2 = second_difference(h), second_difference(h / 2)
    richardson = (4.0 * d2 - d1) / 3.0
    ref = any_model.Rdot_ydot(y, yd)
    assert ref.shape == (27,)
    assert rel_err(ref, richardson) < TOL.fd2_rtol
    # The platform coordinates are s_E = y: no convective acceleration.
    np.testing.assert_array_equal(ref[24:], 0.0)


@state_params
def test_Rdot_ydot_matches_directional_derivative_of_R_ydot(any_model, state):
    y, yd = state[0], state[1]
    h = TOL.fd_step
    fd = (any_model.R(y + h * yd) @ yd - any_model.R(y - h * yd) @ yd) / (2 * h)
    assert rel_err(any_model.Rdot_ydot(y, yd), fd) < TOL.fd_dir_rtol


@state_params
def test_R_against_complex_step_when_s_supports_it(any_model, state):
    """
    Check R against complex-step differentiation when s supports it.

    Complex-step differentiation of s(y) (exact to rounding) when s accepts complex
    poses; the model's s casts its argument to float, so this is skipped today.
    """
    y = state[0]
    h = 1e-30
    cols = []
    for e in np.eye(3):
        with warnings.catch_warnings():
            warnings.simplefilter('error', np.exceptions.ComplexWarning)
            try:
                s = any_model.s(y + 1j * h * e)
            except (np.exceptions.ComplexWarning, TypeError, ValueError) as exc:
                pytest.skip(f's(y) is real-only ({type(exc).__name__}): finite differences '
                            'are the reference')
        if not np.iscomplexobj(s):
            pytest.skip('s(y) returns real values: finite differences are the reference')
        cols.append(s.imag / h)
    assert rel_err(any_model.R(y), np.column_stack(cols)) < 1e-13


# ------------------------------------------------------------ kinematics
@state_params
def test_arm_lengths_from_drive_angles(reference_model, own, state):
    """B_i = A_i + l1 (cos q_i, sin q_i) lies at l2 from C_i = E + Rot(psi) c_i."""
    y = state[0]
    ref = own['reference']
    q = reference_model.drive_angles(y)
    B = ref.A + ref.l1 * np.stack([np.cos(q), np.sin(q)], 1)
    C = ref.bodies(y)['C']
    np.testing.assert_allclose(np.hypot(*(C - B).T), ref.l2, rtol=0, atol=TOL.exact)
    # The assembly mode of the reference robot: the same angles as the own IK (mod 2 pi).
    np.testing.assert_allclose(wrap(q - ref.bodies(y)['q']), 0.0, atol=TOL.exact)


@state_params
def test_s_matches_own_body_coordinates(reference_model, own, state):
    y = state[0]
    d = s_diff(reference_model.s(y), own['reference'].coords(y))
    np.testing.assert_allclose(d, 0.0, atol=TOL.exact)


@state_params
def test_drive_jacobian_and_velocities(reference_model, own, state):
    y, yd = state[0], state[1]
    J = reference_model.drive_jacobian(y)
    Jown = own['reference'].jacobian(y)[[2, 8, 14, 20]]
    assert rel_err(J, Jown) < TOL.fd_rtol
    np.testing.assert_allclose(reference_model.drive_velocities(y, yd), J @ yd, rtol=1e-14,
                               atol=1e-14)
    np.testing.assert_allclose(reference_model.platform_velocity(y, J @ yd), yd,
                               rtol=0, atol=1e-12)


@state_params
def test_platform_pose_inverts_drive_angles(reference_model, state):
    y = state[0]
    q = reference_model.drive_angles(y)
    np.testing.assert_allclose(reference_model.platform_pose(q), y, rtol=0, atol=TOL.fk)
    guess = y + np.array([3e-3, -2e-3, 1e-2])
    np.testing.assert_allclose(reference_model.platform_pose(q, guess=guess), y, rtol=0,
                               atol=TOL.fk)
    # Angles given modulo 2 pi are the same measurement.
    q2 = q + 2 * np.pi * np.array([1, -1, 0, 2])
    np.testing.assert_allclose(reference_model.platform_pose(q2), y, rtol=0, atol=TOL.fk)


def test_unreachable_pose_names_the_leg(reference_model):
    with pytest.raises(ValueError, match=r'pose.*leg \d'):
        reference_model.drive_angles([0.5, 0.0, 0.0])
    with pytest.raises(ValueError, match='leg'):
        reference_model.forward_dynamics([0.5, 0.0, 0.0], [0, 0, 0], [0, 0, 0, 0])


@pytest.mark.parametrize('bad', [[np.nan, 0.0, 0.0], [0.0, np.inf, 0.0], [0.0, 0.0],
                                 [0.0, 0.0, 0.0, 0.0]], ids=['nan', 'inf', 'short', 'long'])
def test_drive_angles_rejects_bad_pose(reference_model, bad):
    with pytest.raises(ValueError, match='pose'):
        reference_model.drive_angles(bad)


@pytest.mark.parametrize('bad', [[np.nan, 0, 0, 0], [0.0, 0.0, 0.0], [0.0] * 5],
                         ids=['nan', 'short', 'long'])
def test_platform_pose_rejects_bad_angles(reference_model, bad):
    with pytest.raises(ValueError, match='drive_angles'):
        reference_model.platform_pose(bad)


def test_platform_pose_rejects_inconsistent_angles(reference_model):
    q = reference_model.drive_angles([0.02, -0.01, 0.05])
    with pytest.raises(ValueError, match='inconsistent'):
        reference_model.platform_pose(q + np.array([0.1, 0.0, 0.0, 0.0]))


# ------------------------------------------------------------ dynamics
@state_params
def test_inverse_then_forward_dynamics(any_model, state):
    y, yd, _, a = state
    u = any_model.inverse_dynamics(y, yd, a)
    assert u.shape == (4,)
    np.testing.assert_allclose(any_model.forward_dynamics(y, yd, u), a, rtol=0,
                               atol=TOL.exact * max(1.0, np.abs(a).max()))
    # Minimum norm: no null-space component.
    assert abs(u @ any_model.null_space(y)) < TOL.exact * max(1.0, np.abs(u).max())


@state_params
def test_forward_then_inverse_dynamics_is_min_norm_projection(any_model, state):
    y, yd, u, _ = state
    n = any_model.null_space(y)
    a = any_model.forward_dynamics(y, yd, u)
    np.testing.assert_allclose(any_model.inverse_dynamics(y, yd, a), u - (u @ n) * n,
                               rtol=0, atol=TOL.exact * max(1.0, np.abs(u).max()))


@state_params
def test_null_space(any_model, state):
    y, yd, u, _ = state
    n = any_model.null_space(y)
    assert n.shape == (4,)
    assert abs(np.linalg.norm(n) - 1.0) < TOL.exact
    Bm = any_model.input_matrix(y)
    assert np.abs(Bm @ n).max() < TOL.exact * np.abs(Bm).max()
    for torque in (u, 4.0 * u, np.zeros(4)):
        a0 = any_model.forward_dynamics(y, yd, torque)
        a1 = any_model.forward_dynamics(y, yd, torque + 5.0 * n)
        assert np.abs(a1 - a0).max() < TOL.null_abs


@state_params
def test_null_space_sign_convention(reference_model, state):
    """Documented: drive_1's entry is positive."""
    n = reference_model.null_space(state[0])
    assert n[0] > 0


def test_null_space_sign_pattern_holds_along_the_default_trajectory(reference_model):
    """No entry crosses zero: anti-backlash can keep one sign per drive throughout."""
    from redpar_ros.trajectory import Trajectory
    traj = Trajectory.default()
    signs = {tuple(np.sign(reference_model.null_space(y))) for y in traj.positions[::25]}
    assert len(signs) == 1


@pytest.mark.parametrize('args,match', [
    (([0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0, 1.0]), 'torque must have shape'),
    (([0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0]), 'torque must have shape'),
    (([0.0, 0.0, 0.0], [np.nan, 0.0, 0.0], [0.0] * 4), 'velocity must be finite'),
    (([0.0, 0.0], [0.0, 0.0, 0.0], [0.0] * 4), 'pose must have shape'),
])
def test_forward_dynamics_rejects_bad_input(reference_model, args, match):
    with pytest.raises(ValueError, match=match):
        reference_model.forward_dynamics(*args)


def test_inverse_dynamics_rejects_bad_input(reference_model):
    with pytest.raises(ValueError, match='acceleration must be finite'):
        reference_model.inverse_dynamics([0.0, 0.0, 0.0], [0.0] * 3, [0.0, np.inf, 0.0])


@state_params
def test_with_payload_adds_platform_mass_and_inertia(any_model, state):
    y = state[0]
    heavy = any_model.with_payload(0.6, 0.004)
    np.testing.assert_allclose(heavy.mass_matrix(y) - any_model.mass_matrix(y),
                               np.diag([0.6, 0.6, 0.004]), rtol=0, atol=1e-13)
    np.testing.assert_array_equal(heavy.gravity, any_model.gravity)
    np.testing.assert_allclose(heavy.input_matrix(y), any_model.input_matrix(y), rtol=0,
                               atol=0)
    assert any_model.m_E == 3.0


@state_params
def test_equation_1_residual(any_model, state):
    """R^T M R a + R^T M Rdot ydot - R^T g - R^T T u = 0 with a = forward_dynamics."""
    y, yd, u, _ = state
    R, M, T, g = any_model.R(y), any_model.M, any_model.T, any_model.g
    a = any_model.forward_dynamics(y, yd, u)
    terms = [R.T @ M @ R @ a, R.T @ M @ any_model.Rdot_ydot(y, yd), -R.T @ g, -R.T @ T @ u]
    scale = max(np.abs(t).max() for t in terms)
    assert np.abs(sum(terms)).max() < TOL.exact * scale
    np.testing.assert_allclose(R.T @ M @ R, any_model.mass_matrix(y), rtol=TOL.exact,
                               atol=TOL.exact * np.abs(any_model.mass_matrix(y)).max())
    np.testing.assert_allclose(R.T @ T, any_model.input_matrix(y), rtol=0,
                               atol=TOL.exact * np.abs(R.T @ T).max())


@state_params
def test_paper_pieces_shapes_and_eq_8(any_model, state):
    y, yd, u, _ = state
    X = np.concatenate([y, yd])
    shapes = {'s': (any_model.s(y), (27,)), 'R': (any_model.R(y), (27, 3)),
              'M': (any_model.M, (27, 27)), 'T': (any_model.T, (27, 4)),
              'g': (any_model.g, (27,)), 'B': (any_model.B(y), (3, 4)),
              'f': (any_model.f(y, yd), (3,)), 'f_X': (any_model.f_X(X), (6,)),
              'g_X': (any_model.g_X(X), (6, 4)),
              'mass_matrix': (any_model.mass_matrix(y), (3, 3)),
              'input_matrix': (any_model.input_matrix(y), (3, 4)),
              'Rdot_ydot': (any_model.Rdot_ydot(y, yd), (27,))}
    for name, (value, shape) in shapes.items():
        assert np.shape(value) == shape, name
        assert np.all(np.isfinite(value)), name
    a = any_model.forward_dynamics(y, yd, u)
    np.testing.assert_allclose(any_model.B(y) @ u + any_model.f(y, yd), a, rtol=0,
                               atol=TOL.exact * max(1.0, np.abs(a).max()))
    Xdot = any_model.f_X(X) + any_model.g_X(X) @ u
    np.testing.assert_allclose(Xdot, np.concatenate([yd, a]), rtol=0,
                               atol=TOL.exact * max(1.0, np.abs(a).max()))


def test_gravity_vector(gravity_model, reference_model):
    np.testing.assert_array_equal(reference_model.g, 0.0)
    g = gravity_model.g
    w = np.diag(gravity_model.M)
    # Forces on the positions only (x at 0, 3 of each leg and 24; y at 1, 4, 25).
    x_idx = [6 * i + k for i in range(4) for k in (0, 3)] + [24]
    y_idx = [i + 1 for i in x_idx]
    np.testing.assert_allclose(g[x_idx], w[x_idx] * GRAVITY[0])
    np.testing.assert_allclose(g[y_idx], w[y_idx] * GRAVITY[1])
    np.testing.assert_array_equal(g[ANGLE_IDX], 0.0)
    assert g[26] == 0.0


@state_params
def test_generalised_gravity_is_minus_gradient_of_potential(gravity_model, own, state):
    y = state[0]
    h = TOL.fd_step
    grad = np.array([(gravity_model.potential_energy(y + h * e)
                      - gravity_model.potential_energy(y - h * e)) / (2 * h) for e in np.eye(3)])
    RtG = gravity_model.R(y).T @ gravity_model.g
    assert rel_err(RtG, -grad) < TOL.fd_rtol
    # Potential energy against the own body positions.
    assert abs(gravity_model.potential_energy(y) - own['gravity'].potential_energy(y)) < 1e-12


# ------------------------------------------------------------ energies
@state_params
def test_kinetic_energy_from_own_body_velocities(any_model, own, state):
    y, yd = state[0], state[1]
    ref = own_for(own, any_model)
    ke_own = ref.kinetic_energy(y, yd)
    ke_model = 0.5 * yd @ any_model.mass_matrix(y) @ yd
    assert abs(ke_model - ke_own) < TOL.ke_rtol * ke_own
    assert abs(any_model.kinetic_energy(y, yd) - ke_own) < TOL.ke_rtol * ke_own
    # The mass matrix itself, R^T M R, from the bodies' kinetic energy.
    assert rel_err(any_model.mass_matrix(y), ref.mass_matrix(y)) < TOL.ke_rtol


def _integrate(model, X0, t_end, torque_fn):
    """DOP853 at rtol 1e-12, atol 1e-14; stops when leaving the working region."""
    def rhs(t, X):
        return np.concatenate([X[3:], model.forward_dynamics(X[:3], X[3:], torque_fn(X[:3]))])

    def leaves(t, X):
        return min(model.max_radius - math.hypot(X[0], X[1]), model.max_abs_psi - abs(X[2]))
    leaves.terminal = True
    return solve_ivp(rhs, (0.0, t_end), X0, method='DOP853', rtol=1e-12, atol=1e-14,
                     events=leaves, dense_output=False)


def _energy_drift(model, sol, extra=lambda y: 0.0):
    ke = np.array([model.kinetic_energy(X[:3], X[3:]) for X in sol.y.T])
    pe = np.array([model.potential_energy(X[:3]) + extra(X[:3]) for X in sol.y.T])
    e = ke + pe
    scale = max(ke.max(), np.abs(pe).max(), ke.max() + pe.max() - pe.min())
    return np.abs(e - e[0]).max() / scale


def test_kinetic_energy_is_conserved_without_torque(reference_model):
    X0 = np.array([-0.02, 0.01, 0.0, 0.05, 0.02, 0.05])
    sol = _integrate(reference_model, X0, 1.0, lambda y: np.zeros(4))
    assert sol.status == 0 and sol.t[-1] == 1.0, 'left the working region'
    assert np.ptp(sol.y[0]) > 0.03          # it did move
    assert _energy_drift(reference_model, sol) < TOL.energy_rtol


def test_energy_is_conserved_under_gravity_without_torque(gravity_model):
    """
    Check that the energy is conserved under gravity without torque.

    Zero torque under gravity: the platform falls out of the working region after
    about 0.2 s (there is no equilibrium inside it), so the run ends there.
    """
    X0 = np.array([0.0, -0.05, 0.0, 0.0, 0.9, 0.0])
    sol = _integrate(gravity_model, X0, 1.0, lambda y: np.zeros(4))
    assert sol.t[-1] > 0.15
    assert np.ptp([gravity_model.potential_energy(X[:3]) for X in sol.y.T]) > 1.0
    assert _energy_drift(gravity_model, sol) < TOL.energy_rtol


def test_energy_is_conserved_under_gravity_with_drive_springs(gravity_model):
    """
    Check that the energy is conserved under gravity with drive springs.

    Over 1 s under gravity: conservative drive torques u = u0 - k (q - q0) (potential
    k/2 |q - q0|^2 - u0 . q) keep the platform in the working region.
    """
    k = 30.0
    q0 = gravity_model.drive_angles(np.zeros(3))
    u0 = gravity_model.inverse_dynamics(np.zeros(3), np.zeros(3), np.zeros(3))

    def torque(y):
        return u0 - k * wrap(gravity_model.drive_angles(y) - q0)

    def spring_potential(y):
        dq = wrap(gravity_model.drive_angles(y) - q0)
        return 0.5 * k * dq @ dq - u0 @ dq

    X0 = np.array([0.01, -0.01, 0.02, 0.05, 0.03, 0.1])
    sol = _integrate(gravity_model, X0, 1.0, torque)
    assert sol.status == 0 and sol.t[-1] == 1.0, 'left the working region'
    assert _energy_drift(gravity_model, sol, spring_potential) < TOL.energy_rtol


# ------------------------------------------------------------ linearisation
def _fd_jacobian(fun, X, h):
    cols = []
    for j in range(X.size):
        e = np.zeros(X.size)
        e[j] = h
        cols.append((fun(X + e) - fun(X - e)) / (2 * h))
    return np.column_stack(cols)


def _assert_jacobian(analytic, fd):
    scale = np.abs(fd).max()
    assert np.abs(analytic - fd).max() < TOL.lin_rtol * scale, (analytic, fd)


# linearize() is the scalar leg-by-leg path; _linearize_numpy the batched numpy
# formulation (polarisation identities over 22 directions) it replaced, kept as
# its reference. Both are checked against finite differences.
LINEARIZE_IMPLS = pytest.mark.parametrize('impl', ['linearize', '_linearize_numpy'])


@LINEARIZE_IMPLS
@state_params
def test_linearize_against_central_differences(any_model, state, impl):
    y, yd, u, _ = state
    X = np.concatenate([y, yd])
    A_c, B_c, xdot = getattr(any_model, impl)(X, u)
    assert A_c.shape == (6, 6) and B_c.shape == (6, 4) and xdot.shape == (6,)

    def F(Z):
        return np.concatenate([Z[3:], any_model.forward_dynamics(Z[:3], Z[3:], u)])

    np.testing.assert_allclose(xdot, F(X), rtol=0, atol=TOL.exact * np.abs(F(X)).max())
    _assert_jacobian(A_c, _fd_jacobian(F, X, TOL.lin_step))
    # Per block as well: da/dy and da/dydot separately.
    fd = _fd_jacobian(F, X, TOL.lin_step)
    _assert_jacobian(A_c[3:, :3], fd[3:, :3])
    _assert_jacobian(A_c[3:, 3:], fd[3:, 3:])
    np.testing.assert_array_equal(A_c[:3, :3], 0.0)
    np.testing.assert_array_equal(A_c[:3, 3:], np.eye(3))
    # B_c = g(X) = d xdot / du exactly (linear in u).
    fd_u = _fd_jacobian(
        lambda v: np.concatenate([yd, any_model.forward_dynamics(y, yd, v)]), u, 1e-3)
    _assert_jacobian(B_c, fd_u)
    np.testing.assert_allclose(B_c, any_model.g_X(X), rtol=0, atol=TOL.exact * np.abs(B_c).max())


@state_params
def test_df_dX_and_dgu_dX(any_model, state):
    y, yd, u, _ = state
    X = np.concatenate([y, yd])
    h = TOL.lin_step
    _assert_jacobian(any_model.df_dX(X), _fd_jacobian(any_model.f_X, X, h))
    _assert_jacobian(any_model.dgu_dX(X, u), _fd_jacobian(lambda Z: any_model.g_X(Z) @ u, X, h))


def _lin_models(reference_model):
    """Return the reference robot, a tilted gravity with rotor inertia, and a payload."""
    return [reference_model,
            reference_model.with_gravity((3.0, -9.81)).with_rotor_inertia(2e-3),
            reference_model.with_payload(0.5, 0.01).with_gravity((0.0, -9.81))]


def test_fast_linearize_matches_numpy_formulation(reference_model):
    """
    Check that the scalar linearize() matches the numpy formulation.

    The scalar linearize() equals _linearize_numpy() to round-off, block by block,
    at seeded states over the working region with fast motions and large torques.
    """
    rng = np.random.default_rng(7)
    for model in _lin_models(reference_model):
        for _ in range(60):
            rad = 0.09 * math.sqrt(rng.random())
            ang = rng.uniform(0.0, 2.0 * math.pi)
            X = np.array([rad * math.cos(ang), rad * math.sin(ang), rng.uniform(-0.18, 0.18),
                          *rng.normal(0.0, 0.5, 2), rng.normal(0.0, 3.0)])
            u = rng.normal(0.0, 8.0, 4)
            A1, B1, x1 = model.linearize(X, u)
            A2, B2, x2 = model._linearize_numpy(X, u)
            np.testing.assert_array_equal(A1[:3], A2[:3])
            for name, a, b in (('da/dy', A1[3:, :3], A2[3:, :3]),
                               ('da/dydot', A1[3:, 3:], A2[3:, 3:]),
                               ('B', B1, B2), ('xdot', x1, x2)):
                scale = np.abs(b).max()
                assert np.abs(a - b).max() <= 1e-10 * scale, (name, a, b)


def test_fast_linearize_at_rest_and_zero_torque(reference_model, gravity_model):
    """
    Check the scalar linearize() at rest and zero torque.

    At rest without torque only gravity is left: da/dydot = 0 exactly, and without
    gravity a = 0 and da/dy = 0 too.
    """
    X = np.array([0.02, -0.01, 0.05, 0.0, 0.0, 0.0])
    A_c, B_c, xdot = reference_model.linearize(X, np.zeros(4))
    np.testing.assert_array_equal(A_c[3:], 0.0)
    np.testing.assert_array_equal(xdot, 0.0)
    A_c, _, xdot = gravity_model.linearize(X, np.zeros(4))
    np.testing.assert_array_equal(A_c[3:, 3:], 0.0)
    A2, _, x2 = gravity_model._linearize_numpy(X, np.zeros(4))
    np.testing.assert_allclose(A_c, A2, rtol=0, atol=1e-10 * np.abs(A2).max())


@pytest.mark.parametrize('X, u, match', [
    (np.zeros(5), np.zeros(4), 'X must have shape'),
    (np.array([0, 0, 0, np.nan, 0, 0]), np.zeros(4), 'X must be finite'),
    (np.zeros(6), np.zeros(3), 'u must have shape'),
    (np.zeros(6), [0, 0, np.inf, 0], 'u must be finite'),
])
def test_linearize_rejects_bad_input(reference_model, X, u, match):
    with pytest.raises(ModelError, match=match):
        reference_model.linearize(X, u)


# ------------------------------------------------------------ two formulations
@state_params
def test_fast_terms_match_numpy_terms(any_model, state):
    y, yd = state[0], state[1]
    Jq, Mv, h, G = any_model._fast_terms(list(y), list(yd))
    Jq2, M2, h2, G2 = any_model._terms(y, yd)
    m00, m01, m02, m11, m12, m22 = Mv
    M1 = np.array([[m00, m01, m02], [m01, m11, m12], [m02, m12, m22]])
    for name, a, b in (('Jq', np.array(Jq), Jq2), ('M', M1, M2), ('h', np.array(h), h2),
                       ('G', np.array(G), G2)):
        scale = max(np.abs(b).max(), 1e-300)
        if not np.any(b):
            np.testing.assert_array_equal(a, 0.0, err_msg=name)
            continue
        assert np.abs(a - b).max() < TOL.formulation * scale, name
    # And against the 27-coordinate pieces.
    R = any_model.R(y)
    np.testing.assert_allclose(h2, R.T @ any_model.M @ any_model.Rdot_ydot(y, yd), rtol=0,
                               atol=TOL.exact * max(np.abs(h2).max(), 1.0))
    np.testing.assert_allclose(G2, R.T @ any_model.g, rtol=0, atol=1e-12)


# ------------------------------------------------------------ loading
def _broken(tmp_path, robot_yaml_path, edit):
    with open(robot_yaml_path) as fh:
        data = yaml.safe_load(fh)
    data = copy.deepcopy(data)
    edit(data)
    path = tmp_path / 'robot.yaml'
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.mark.parametrize('section,key', [('inertia', 'proximal_mass'),
                                         ('geometry', 'distal_length'),
                                         ('geometry', 'drive_axes'),
                                         ('inertia', 'platform_inertia')])
def test_from_yaml_missing_key(tmp_path, robot_yaml_path, section, key):
    path = _broken(tmp_path, robot_yaml_path, lambda d: d[section].pop(key))
    with pytest.raises(ValueError, match=key):
        RobotModel.from_yaml(path)


@pytest.mark.parametrize('key', ['proximal_mass', 'distal_inertia', 'platform_mass'])
@pytest.mark.parametrize('value', [float('nan'), -1.0, 0.0], ids=['nan', 'negative', 'zero'])
def test_from_yaml_bad_mass(tmp_path, robot_yaml_path, key, value):
    def edit(d):
        d['inertia'][key] = value
    path = _broken(tmp_path, robot_yaml_path, edit)
    with pytest.raises(ValueError, match=key):
        RobotModel.from_yaml(path)


def test_from_yaml_missing_section(tmp_path, robot_yaml_path):
    path = _broken(tmp_path, robot_yaml_path, lambda d: d.pop('geometry'))
    with pytest.raises(ValueError, match='geometry'):
        RobotModel.from_yaml(path)


def test_from_yaml_missing_file(tmp_path):
    with pytest.raises(ValueError, match='cannot read'):
        RobotModel.from_yaml(tmp_path / 'nope.yaml')


def test_from_yaml_round_trip(robot_yaml_path):
    m = RobotModel.from_yaml(robot_yaml_path)
    assert m.drive_names == ('drive_1', 'drive_2', 'drive_3', 'drive_4')
    assert m.coordinate_names == ('x_E', 'y_E', 'psi')
    np.testing.assert_array_equal(m.torque_limit, 20.0)
    np.testing.assert_array_equal(m.gravity, 0.0)
    assert m.dt_default == 0.001


# Invalid values other than a bad mass. The model must refuse them when it is
# loaded, with a ValueError that names the key (as it does for a NaN mass).
@pytest.mark.parametrize('where,key,value', [
    ('inertia', 'proximal_mass', 'heavy'),                  # not a number
    ('inertia', 'distal_mass', None),                       # empty value
    ('geometry', 'drive_axes', [[0.0, 0.0], [1.0, 1.0]]),    # wrong shape
    ('geometry', 'drive_axes',
     [[float('nan'), -0.4], [0.4, -0.4], [0.4, 0.4], [-0.4, 0.4]]),   # NaN geometry
    ('geometry', 'platform_joint_radius', float('nan')),
    ('geometry', 'platform_joint_angles_deg', [225.0, 315.0, 45.0]),  # 3 joints
    ('geometry', 'assembly_mode', [1, 1, 1]),
    (None, 'sampling_period', float('nan')),
    (None, 'sampling_period', -0.001),
], ids=['mass-string', 'mass-null', 'axes-shape', 'axes-nan', 'radius-nan', 'angles-3',
        'mode-3', 'dt-nan', 'dt-negative'])
def test_from_yaml_invalid_value_names_the_key(tmp_path, robot_yaml_path, where, key, value):
    def edit(d):
        (d[where] if where else d)[key] = value
    path = _broken(tmp_path, robot_yaml_path, edit)
    with pytest.raises(ValueError, match=key):
        RobotModel.from_yaml(path)


# Values the loader used to take, or refuse with a raw TypeError/AttributeError
# (audit 2026-12-16, item 7): each is a ModelError naming the file and the key, with
# what was expected and what was given.
@pytest.mark.parametrize('edit,match', [
    (lambda d: d.update(working_region='big'),
     r'robot\.yaml: working_region must be a mapping with max_radius .* got \'big\''),
    (lambda d: d.update(controllers=[1, 2]),
     r'robot\.yaml: controllers must be a mapping of strategy -> parameters, got \[1, 2\]'),
    (lambda d: d['controllers'].update(idc='fast'),
     r'robot\.yaml: controllers\.idc must be a mapping of parameter -> value, got \'fast\''),
    (lambda d: d['controllers'].update(idc={'kpp': 1.0}),
     r"robot\.yaml: controllers\.idc has no parameter 'kpp'; known: .*\bkp\b"),
    (lambda d: d['controllers'].update(icd={'kp': 1.0}),
     r"robot\.yaml: controllers: unknown strategy 'icd'; known: gpc, idc, smc"),
    (lambda d: d['controllers']['idc'].update(kp=-5.0),      # (ParamSpec's words)
     r'robot\.yaml: controllers\.idc\.kp\b.*-5'),
    (lambda d: d['controllers']['smc'].update(eta={'a': 1}),
     r"robot\.yaml: controllers\.smc\.eta\b.*\{'a': 1\}"),
    (lambda d: d.update(drive_names=5), r'robot\.yaml: drive_names must be a list of 4 names, '
                                        r'got 5'),
    (lambda d: d.update(drive_names='drive'),
     r"robot\.yaml: drive_names must be a list of 4 names, got 'drive'"),
    (lambda d: d.update(drive_names=['a', 'b', 'c']),
     r"robot\.yaml: drive_names must be 4 names, got 3: \['a', 'b', 'c'\]"),
    (lambda d: d.update(drive_names=['d', 'd', 'd', 'd']),
     r"robot\.yaml: drive_names must be 4 distinct names, got 'd' 4 times"),
    (lambda d: d.update(drive_names=[1, 2, 3, 4]),
     r'robot\.yaml: drive_names must be 4 non-empty strings, got 1'),
    (lambda d: d.update(coordinate_names=['x', 'y']),
     r'robot\.yaml: coordinate_names must be 3 names, got 2'),
    (lambda d: d['inertia'].update(platform_mass=True),
     r'robot\.yaml: inertia\.platform_mass must be a number, got True'),
    (lambda d: d.update(home_pose=[True, 0.0, 0.0]), r'robot\.yaml: home_pose must be numbers'),
    (lambda d: d.update(sampling_period=1e6),
     r'robot\.yaml: sampling_period must be in \(0, 0\.1\] s, got 1000000\.0'),
    (lambda d: d.update(sampling_perid=0.002),
     r"robot\.yaml: top level: unknown key\(s\) 'sampling_perid' \(allowed: .*sampling_period"),
    (lambda d: d['inertia'].update(rotor_inertai=0.01),
     r"robot\.yaml: inertia: unknown key\(s\) 'rotor_inertai'"),
    (lambda d: d.update(home_pose=[5.0, 0.0, 0.0]),
     r'robot\.yaml: home_pose must be a regular pose of the robot: pose \[5\.0, 0\.0, 0\.0\] '
     r'is outside the reachable set'),
    (lambda d: d.update(name=[1]), r'robot\.yaml: name must be a non-empty string, got \[1\]'),
], ids=['region-string', 'controllers-list', 'section-string', 'parameter-typo',
        'strategy-typo', 'kp-negative', 'eta-mapping', 'names-int', 'names-string', 'names-3',
        'names-repeated', 'names-ints', 'coordinates-2', 'mass-bool', 'home-bool', 'dt-huge',
        'top-key-typo', 'inertia-key-typo', 'home-unreachable', 'name-list'])
def test_from_yaml_rejects_bad_values_naming_file_and_key(tmp_path, robot_yaml_path, edit,
                                                          match):
    path = _broken(tmp_path, robot_yaml_path, edit)
    with pytest.raises(ModelError, match=match):
        RobotModel.from_yaml(path)


def test_from_yaml_keeps_the_checked_controller_sections(tmp_path, robot_yaml_path):
    def edit(d):
        d['controllers']['idc'] = None               # an empty section: no defaults
        d['sampling_period'] = 0.1                    # the longest period allowed
    m = RobotModel.from_yaml(_broken(tmp_path, robot_yaml_path, edit))
    assert m.controller_defaults['idc'] == {}
    assert m.controller_defaults['smc'] == {'P': 8.0, 'eta': 1.25, 'jury': [110.0, 10.0]}
    assert m.dt_default == 0.1


def test_from_yaml_names_a_file_that_is_not_utf8(tmp_path):
    path = tmp_path / 'robot.yaml'
    path.write_bytes(b'\xff\xfe\x00\x01garbage')
    with pytest.raises(ModelError, match=r'cannot read robot file .*robot\.yaml: not UTF-8 '
                                         r'text'):
        RobotModel.from_yaml(path)


def test_constructor_checks_names_and_period(reference_model):
    m = reference_model
    args = (m.A, m.c, m.l1, m.l2, m.m_p, m.I_p, m.m_d, m.I_d, m.m_E, m.I_E)
    with pytest.raises(ModelError, match=r'drive_names must be 4 names, got 3'):
        RobotModel(*args, drive_names=('a', 'b', 'c'))
    with pytest.raises(ModelError, match=r'sampling_period must be in \(0, 0\.1\] s, got 0\.5'):
        RobotModel(*args, sampling_period=0.5)
    with pytest.raises(ModelError, match=r'platform_mass must be a finite number > 0, '
                                         r'got True'):
        RobotModel(*args[:8], True, m.I_E)


@pytest.mark.parametrize('pose,match', [
    ([0.0, 0.0], r'pose must have shape \(3,\), got \(2,\)'),
    ([np.nan, 0.0, 0.0], 'pose must be finite'),
])
def test_in_working_region_rejects_a_bad_pose(reference_model, pose, match):
    with pytest.raises(ModelError, match=match):
        reference_model.in_working_region(pose)
    assert reference_model.in_working_region([0.05, 0.0, 0.1])
    assert not reference_model.in_working_region([0.2, 0.0, 0.0])
