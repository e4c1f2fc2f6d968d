r"""
Rigid-body model of the redundantly actuated 4-RRR planar parallel robot.

The robot has four drives at the corners of the frame; drive ``i`` turns a
proximal arm (A_i -> B_i), a distal arm joins the elbow B_i to the platform
joint C_i, and the platform (centre E, angle psi) has three degrees of freedom.
The model is written in the platform coordinates ``y = (x_E, y_E, psi)`` as in
the paper, eq. (1):

.. math::

    R^T M R \ddot y + R^T M \dot R \dot y - R^T g = R^T T u

with

* ``s(y)`` the coordinates of all bodies, 27 of them: for each leg ``i``
  ``[P_x, P_y, q_i, D_x, D_y, phi_i]`` (centre of mass P of the proximal arm and
  its angle, which is the drive angle; centre of mass D of the distal arm and its
  angle), then the platform ``[x_E, y_E, psi]``;
* ``R = ds/dy`` (27, 3) and ``Rdot ydot`` (27,) the convective acceleration;
* ``M`` (27, 27) the diagonal mass matrix (the rotor inertia turns with q_i and
  is lumped into the proximal arm's rotational inertia);
* ``T`` (27, 4) maps the drive torques onto the drive angles, so
  ``R^T T = (dq/dy)^T`` is the (3, 4) input matrix;
* ``g`` (27,) the gravity forces on the bodies' centres of mass.

The state form, eq. (2) and (8): ``X = (y, ydot)``,
``Xdot = f(X) + g(X) u`` with ``f(X) = (ydot, f(y, ydot))``,
``g(X) = (0, B(y))``, ``B = (R^T M R)^{-1} R^T T`` and
``f(y, ydot) = (R^T M R)^{-1} (R^T g - R^T M Rdot ydot)``.

All legs are evaluated together on (4, ...) arrays, and the hot paths leg by
leg on Python floats (``_fast_terms``, ``_linearize_terms``: numpy's per-call
overhead outweighs the arithmetic of four legs). The Jacobians of
``f(X) + g(X) u`` with respect to X (:meth:`RobotModel.linearize`) are
analytic (no finite differences): on floats, from the closed-form second
derivative of each drive angle and its derivative (``_linearize_terms``,
~40 us); the batched numpy formulation ``_linearize_numpy`` (~185 us), which
obtains the second and third derivatives of s(y) from the acceleration- and
jerk-level kinematics by polarisation identities, exact for quadratic and
cubic forms, is kept as its reference (the tests compare both, to round-off,
and both against finite differences).

``_fast_terms``, ``_fast_accel``, ``_linearize_terms``, ``_fast_kin``, ``_pose_fit``,
``_velocity_fit`` and the plant's RK4 step
have a C twin, ``redpar_ros._dynamics`` (``redpar_ros/_dynamics.c``, built by
setup.py where a C compiler is; optional): the same expressions in the same
order, so the same floats bit for bit (test/test_dynamics_c.py), 10 to 30 times
faster. A model without it (no compiler, or ``REDPAR_PURE_PYTHON=1`` in the
environment when the model is made) runs the Python path;
``RobotModel.accelerated`` says which.

Units: m, rad, kg, kg m^2, N m, s.
"""

from __future__ import annotations

from dataclasses import dataclass
from math import acos, atan2, cos, isfinite, sin, sqrt
import os
from pathlib import Path

import numpy as np
import yaml

__all__ = ['RobotModel', 'ModelError', 'SingularPoseError', 'Geometry', 'model_path']


class ModelError(ValueError):
    """A pose, state or model parameter the model cannot handle."""


class SingularPoseError(ModelError):
    """A pose outside the reachable set or at a kinematic singularity."""


# Sine of the angle between proximal and distal arm below which a leg counts as
# stretched or folded (a type-1 singularity): 0.5 degree.
_LEG_SINGULAR_SIN = np.sin(np.deg2rad(0.5))

try:  # the C twin of the scalar hot path (optional: setup.py builds it where it can)
    from redpar_ros import _dynamics
except ImportError:  # pragma: no cover - built without a C compiler
    _dynamics = None

#: Set to 1 in the environment, models made afterwards run the Python path only.
PURE_PYTHON_ENV = 'REDPAR_PURE_PYTHON'


def model_path(model):
    """Return which path ``model``'s hot path runs, as text for a log line."""
    if model.accelerated:
        return 'model in C (redpar_ros._dynamics)'
    why = f'{PURE_PYTHON_ENV} set' if _dynamics is not None else 'redpar_ros._dynamics not built'
    return f'model in Python ({why})'


#: [s] the longest sampling period a robot may have (``sampling_period``): 10 Hz.
MAX_SAMPLING_PERIOD = 0.1

#: The keys of a robot file (``config/robot.yaml``), per section ('' the top level).
ROBOT_KEYS = {
    '': ('name', 'drive_names', 'coordinate_names', 'geometry', 'inertia', 'torque_limit',
         'gravity', 'home_pose', 'working_region', 'sampling_period', 'controllers'),
    'geometry': ('drive_axes', 'platform_joint_radius', 'platform_joint_angles_deg',
                 'proximal_length', 'distal_length', 'assembly_mode'),
    'inertia': ('proximal_mass', 'proximal_inertia', 'distal_mass', 'distal_inertia',
                'platform_mass', 'platform_inertia', 'rotor_inertia'),
    'working_region': ('max_radius', 'max_abs_psi'),
}


def _names_problem(value, n):
    """Return why ``value`` is not a list of n distinct non-empty strings, or None."""
    if isinstance(value, str) or not isinstance(value, (list, tuple)):
        return f'a list of {n} names, got {value!r}'
    if len(value) != n:
        return f'{n} names, got {len(value)}: {list(value)!r}'
    for v in value:
        if not isinstance(v, str) or not v.strip():
            return f'{n} non-empty strings, got {v!r} in {list(value)!r}'
    for v in value:
        if value.count(v) > 1:
            return f'{n} distinct names, got {v!r} {value.count(v)} times in {list(value)!r}'
    return None


def _finite_number(value, name, error, bound=''):
    """
    Return ``value`` as a finite float, or raise ``error`` naming ``name``.

    A bool or text is refused, never converted. ``bound`` is added to the
    message (``' > 0'``). The plant's options are checked with it too.
    """
    message = f'{name} must be a finite number{bound}, got {value!r}'
    if isinstance(value, (bool, np.bool_, str, bytes)):
        raise error(message)
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise error(message) from None
    if not isfinite(v):
        raise error(message)
    return v


def _positive_real(value, name, allow_zero=False):
    """Return ``value`` as a finite float > 0 (>= 0 with ``allow_zero``), or raise ModelError."""
    bound = ' >= 0' if allow_zero else ' > 0'
    v = _finite_number(value, name, ModelError, bound)
    if v < 0.0 or (v == 0.0 and not allow_zero):
        raise ModelError(f'{name} must be a finite number{bound}, got {value!r}')
    return v


def _has_bool(value):
    """Return True when ``value`` (a number or nested lists of them) holds a bool."""
    if isinstance(value, (bool, np.bool_)):
        return True
    if isinstance(value, (list, tuple)):
        return any(_has_bool(v) for v in value)
    return isinstance(value, np.ndarray) and value.dtype == bool


def _controller_sections(value):
    """
    Check a robot file's ``controllers`` section; return it as {strategy: {parameter: value}}.

    Every strategy must be one of :data:`redpar_ros.controllers.CONTROLLERS` and every
    key a parameter of it (its ``PARAMS`` and the common ones), with a value its
    :class:`~redpar_ros.controllers.ParamSpec` accepts; GPC's section is not
    checked where its module cannot be imported (no osqp). Raises ModelError naming
    ``controllers.<strategy>.<key>``.
    """
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise ModelError(f'controllers must be a mapping of strategy -> parameters, '
                         f'got {value!r}')
    # (imported here: the controllers import this module)
    from redpar_ros.controllers import COMMON_PARAMS, CONTROLLERS, ParameterError
    known = sorted({*CONTROLLERS, 'gpc'})
    out = {}
    for strategy, params in value.items():
        where = f'controllers.{strategy}'
        if strategy not in known:
            raise ModelError(f'controllers: unknown strategy {strategy!r}; known: '
                             f"{', '.join(known)}")
        params = {} if params is None else params
        if not isinstance(params, dict):
            raise ModelError(f'{where} must be a mapping of parameter -> value, '
                             f'got {params!r}')
        cls = CONTROLLERS.get(strategy)
        specs = {**COMMON_PARAMS, **cls.PARAMS} if cls is not None else None
        for key, v in params.items() if specs is not None else ():
            if key not in specs:
                raise ModelError(f'{where} has no parameter {key!r}; known: '
                                 f"{', '.join(sorted(specs))}")
            try:
                specs[key].validate(f'{where}.{key}', v)
            except ParameterError as exc:
                raise ModelError(str(exc)) from None
            except (TypeError, ValueError):  # (a value numpy cannot convert)
                raise ModelError(f'{where}.{key} must be {specs[key].range_text()}, '
                                 f'got {v!r}') from None
        out[strategy] = dict(params)
    return out


def _as_vector(value, n, name):
    """Return ``value`` as a finite float array of shape (n,), or raise."""
    arr = np.asarray(value, dtype=float)
    if arr.shape != (n,):
        raise ModelError(f'{name} must have shape ({n},), got {arr.shape}')
    if not np.all(np.isfinite(arr)):
        raise ModelError(f'{name} must be finite, got {arr.tolist()}')
    return arr


def _floats(value, n, name):
    """``value`` as a list of n finite floats (fast for lists and arrays), or raise."""
    try:
        out = value.tolist() if isinstance(value, np.ndarray) else [float(v) for v in value]
    except (TypeError, ValueError):
        raise ModelError(f'{name} must be {n} numbers, got {value!r}') from None
    if len(out) != n or (isinstance(value, np.ndarray) and value.ndim != 1):
        raise ModelError(f'{name} must have shape ({n},), got {np.shape(value)}')
    for v in out:
        if not isfinite(v):
            raise ModelError(f'{name} must be finite, got {out}')
    return out


@dataclass
class Geometry:
    """
    Position-level kinematics of all legs at one pose (arrays over legs).

    Attributes
    ----------
    pose : (3,) ndarray [m, m, rad]
    r : (4, 2) ndarray [m]  platform joint offsets Rot(psi) c_i
    rp : (4, 2) ndarray [m]  r rotated by +90 degrees
    C : (4, 2) ndarray [m]  platform joints in the frame
    q : (4,) ndarray [rad]  drive angles
    u, up : (4, 2) ndarray  (cos q, sin q) and (-sin q, cos q)
    w : (4, 2) ndarray [m]  distal arm vector C_i - B_i
    e, ep : (4, 2) ndarray  unit distal direction and its +90 degree rotation
    phi : (4,) ndarray [rad]  distal arm angles
    den : (4,) ndarray [m^2]  l1 * w . up, the leg's velocity-ratio denominator

    """

    pose: np.ndarray
    r: np.ndarray
    rp: np.ndarray
    C: np.ndarray
    q: np.ndarray
    u: np.ndarray
    up: np.ndarray
    w: np.ndarray
    e: np.ndarray
    ep: np.ndarray
    phi: np.ndarray
    den: np.ndarray


class RobotModel:
    """
    Dynamics of the 4-RRR redundant planar parallel robot, eq. (1), (2), (8).

    Parameters
    ----------
    drive_axes : (4, 2) array_like [m]
        Drive axes A_i in the frame.
    platform_joints : (4, 2) array_like [m]
        Platform joints c_i in the platform frame.
    proximal_length, distal_length : float [m]
        Arm lengths l1 and l2.
    proximal_mass, proximal_inertia : float [kg], [kg m^2]
        Mass of each proximal arm and its inertia about its centre of mass
        (at mid-length).
    distal_mass, distal_inertia : float [kg], [kg m^2]
        The same for each distal arm.
    platform_mass, platform_inertia : float [kg], [kg m^2]
        Platform mass and inertia about E (its centre of mass).
    rotor_inertia : float [kg m^2]
        Rotor and gearbox inertia reflected to each drive axis.
    torque_limit : float or (4,) array_like [N m]
        Symmetric torque limit of each drive.
    gravity : (2,) array_like [m/s^2]
        In-plane gravity.
    assembly_mode : (4,) array_like of +1/-1
        Sign of the elbow angle in the inverse kinematics.

    """

    dof = 3
    n_drives = 4

    def __init__(self, drive_axes, platform_joints, proximal_length, distal_length,
                 proximal_mass, proximal_inertia, distal_mass, distal_inertia,
                 platform_mass, platform_inertia, rotor_inertia=0.0,
                 torque_limit=20.0, gravity=(0.0, 0.0), assembly_mode=(1, 1, 1, 1),
                 drive_names=('drive_1', 'drive_2', 'drive_3', 'drive_4'),
                 coordinate_names=('x_E', 'y_E', 'psi'), home_pose=(0.0, 0.0, 0.0),
                 max_radius=0.10, max_abs_psi=0.20, sampling_period=0.001,
                 controller_defaults=None, name='robot'):
        self.A = np.array(drive_axes, dtype=float).reshape(4, 2)
        self.c = np.array(platform_joints, dtype=float).reshape(4, 2)
        self.l1 = _positive_real(proximal_length, 'proximal_length')
        self.l2 = _positive_real(distal_length, 'distal_length')
        self.m_p = _positive_real(proximal_mass, 'proximal_mass')
        self.I_p = _positive_real(proximal_inertia, 'proximal_inertia')
        self.m_d = _positive_real(distal_mass, 'distal_mass')
        self.I_d = _positive_real(distal_inertia, 'distal_inertia')
        self.m_E = _positive_real(platform_mass, 'platform_mass')
        self.I_E = _positive_real(platform_inertia, 'platform_inertia')
        self.J_r = _positive_real(rotor_inertia, 'rotor_inertia', allow_zero=True)
        self.torque_limit = np.broadcast_to(np.asarray(torque_limit, float), (4,)).copy()
        if np.any(~np.isfinite(self.torque_limit)) or np.any(self.torque_limit <= 0):
            raise ModelError(f'torque_limit must be positive, got {self.torque_limit}')
        self.gravity = _as_vector(gravity, 2, 'gravity')
        self.mode = np.asarray(assembly_mode, dtype=float).reshape(4)
        if not np.all(np.abs(self.mode) == 1.0):
            raise ModelError(f'assembly_mode entries must be +1 or -1, got {self.mode}')
        for key, names, n in (('drive_names', drive_names, 4),
                              ('coordinate_names', coordinate_names, 3)):
            problem = _names_problem(names, n)
            if problem:
                raise ModelError(f'{key} must be {problem}')
        self.drive_names = tuple(drive_names)
        self.coordinate_names = tuple(coordinate_names)
        self.home_pose = _as_vector(home_pose, 3, 'home_pose')
        self.max_radius = _positive_real(max_radius, 'max_radius')
        self.max_abs_psi = _positive_real(max_abs_psi, 'max_abs_psi')
        self.dt_default = _positive_real(sampling_period, 'sampling_period')
        if self.dt_default > MAX_SAMPLING_PERIOD:
            raise ModelError(f'sampling_period must be in (0, {MAX_SAMPLING_PERIOD:g}] s, '
                             f'got {sampling_period!r}')
        self.controller_defaults = dict(controller_defaults or {})
        self.name = name
        # Body weights, per leg [P_x, P_y, q, D_x, D_y, phi] and platform [x, y, psi].
        self.leg_weights = np.array([self.m_p, self.m_p, self.I_p + self.J_r,
                                     self.m_d, self.m_d, self.I_d])
        self.platform_weights = np.array([self.m_E, self.m_E, self.I_E])
        # Inertia of proximal arm plus rotor about the drive axis.
        self._I_axis = self.m_p * self.l1 ** 2 / 4.0 + self.I_p + self.J_r
        self._Mplat = np.diag(self.platform_weights)
        # Weights of the stacked leg Jacobian rows [q (4), D_x (4), D_y (4), phi (4)].
        self._stack_weights = np.concatenate([
            np.full(4, self._I_axis), np.full(8, self.m_d), np.full(4, self.I_d)])
        self._eye3 = np.eye(3)
        # Per-leg constants of the scalar hot path.
        self._legs = [(float(self.A[i, 0]), float(self.A[i, 1]), float(self.c[i, 0]),
                       float(self.c[i, 1]), float(self.mode[i]), i) for i in range(4)]
        self._gravity_xy = (float(self.gravity[0]), float(self.gravity[1]))
        self._den_min = self.l1 * self.l2 * _LEG_SINGULAR_SIN
        self._c = self._c_model()
        self._init_linearize_buffers()
        try:  # the plant starts there, and the kinematics start their searches there
            self.drive_angles(self.home_pose)
        except ModelError as exc:
            raise ModelError(f'home_pose must be a regular pose of the robot: {exc}') from None

    def _c_model(self):
        """Return the C twin of the scalar hot path for this model's constants, or None."""
        if _dynamics is None or os.environ.get(PURE_PYTHON_ENV, '') not in ('', '0'):
            return None
        params = [self.l1, self.l2, self._I_axis, self.m_d, self.I_d, self.m_E, self.I_E,
                  *self._gravity_xy, self._den_min, self.m_p]
        for (Ax, Ay, cx, cy, mode, _) in self._legs:
            params += [Ax, Ay, cx, cy, mode]
        return _dynamics.Model(params)

    def __getstate__(self):
        """Return the model's state for pickle and copy: without the C object, made anew."""
        state = self.__dict__.copy()
        state['_c'] = None
        return state

    def __setstate__(self, state):
        """Restore a pickled or copied model, and its C path."""
        self.__dict__.update(state)
        self._c = self._c_model()

    @property
    def accelerated(self):
        """Return True when the scalar hot path runs in C (``redpar_ros._dynamics``)."""
        return self._c is not None

    def _init_linearize_buffers(self):
        """Constant parts of the direction batch and forces used by linearize()."""
        E = np.eye(3)
        V = np.zeros((22, 3))
        V[0:3] = E
        V[9:12] = [E[0] + E[1], E[0] + E[2], E[1] + E[2]]
        V[12:15] = [E[0] - E[1], E[0] - E[2], E[1] - E[2]]
        self._lin_V = V
        self._lw24 = np.tile(self.leg_weights, 4)
        gx, gy = self.gravity
        self._F_const = np.tile([self.m_p * gx, self.m_p * gy, 0.0,
                                 self.m_d * gx, self.m_d * gy, 0.0], 4)

    # ------------------------------------------------------------------ loading
    @classmethod
    def from_yaml(cls, path):
        """
        Load a robot from a YAML file in the format of ``config/robot.yaml``.

        Raises
        ------
        ModelError
            When the file is missing keys or holds invalid values.

        """
        path = Path(path)
        try:
            data = yaml.safe_load(path.read_text(encoding='utf-8'))
        except UnicodeDecodeError as exc:
            raise ModelError(f'cannot read robot file {path}: not UTF-8 text ({exc})') from exc
        except (OSError, ValueError, yaml.YAMLError) as exc:  # (ValueError: a bad date)
            raise ModelError(f'cannot read robot file {path}: {exc}') from exc
        if not isinstance(data, dict):
            raise ModelError(f'robot file {path} must hold a mapping')
        return cls.from_dict(data, source=str(path))

    @classmethod
    def from_dict(cls, data, source='<dict>'):
        """
        Build a robot from a mapping in the format of ``config/robot.yaml``.

        Raises
        ------
        ModelError
            Naming ``source`` and the key, for a missing key or section, an unknown
            key (a typo would otherwise leave a default in place), or an invalid
            value; see ``README.md`` (The robot model) for what each key takes.

        """
        if not isinstance(data, dict):
            raise ModelError(f'robot description {source} must be a mapping, '
                             f'got {type(data).__name__}')

        def check_keys(sec, where):
            unknown = sorted(str(k) for k in sec if k not in ROBOT_KEYS[where])
            if unknown:
                raise ModelError(f"robot description {source}: {where or 'top level'}: "
                                 f"unknown key(s) {', '.join(map(repr, unknown))} "
                                 f"(allowed: {', '.join(ROBOT_KEYS[where])})")

        def section(name):
            sec = data.get(name)
            if not isinstance(sec, dict):
                raise ModelError(f"robot description {source} lacks the mapping '{name}'")
            check_keys(sec, name)
            return sec

        def number(sec, where, key, default=None, minimum=0.0, strict=True):
            value = sec.get(key, default)
            name = f'{where}.{key}' if where else key
            if value is None:
                raise ModelError(f"robot description {source} lacks key '{name}'")
            if isinstance(value, bool):
                raise ModelError(f'robot description {source}: {name} must be a number, '
                                 f'got {value!r}')
            try:
                v = float(value)
            except (TypeError, ValueError):
                raise ModelError(f'robot description {source}: {name} must be a number, '
                                 f'got {value!r}') from None
            if not np.isfinite(v) or v < minimum or (strict and v == minimum):
                bound = '>' if strict else '>='
                raise ModelError(f'robot description {source}: {name} must be finite and '
                                 f'{bound} {minimum:g}, got {value!r}')
            return v

        def array(sec, where, key, shape, default=None):
            value = sec.get(key, default)
            name = f'{where}.{key}' if where else key
            if value is None:
                raise ModelError(f"robot description {source} lacks key '{name}'")
            try:
                if _has_bool(value):
                    raise TypeError('a bool is not a number')
                arr = np.asarray(value, dtype=float)
            except (TypeError, ValueError):
                raise ModelError(f'robot description {source}: {name} must be numbers, '
                                 f'got {value!r}') from None
            if arr.shape != shape:
                raise ModelError(f'robot description {source}: {name} must have shape '
                                 f'{shape}, got {arr.shape}')
            if not np.all(np.isfinite(arr)):
                raise ModelError(f'robot description {source}: {name} must be finite, '
                                 f'got {value!r}')
            return arr

        check_keys(data, '')
        geo = section('geometry')
        ine = section('inertia')
        region = data.get('working_region')
        if region is None:
            region = {}
        elif not isinstance(region, dict):
            raise ModelError(f'robot description {source}: working_region must be a mapping '
                             f'with max_radius [m] and max_abs_psi [rad], got {region!r}')
        check_keys(region, 'working_region')
        name = data.get('name', 'robot')
        if not isinstance(name, str) or not name:
            raise ModelError(f'robot description {source}: name must be a non-empty string, '
                             f'got {name!r}')
        try:
            controllers = _controller_sections(data.get('controllers'))
        except ModelError as exc:
            raise ModelError(f'robot description {source}: {exc}') from None
        angles = np.deg2rad(array(geo, 'geometry', 'platform_joint_angles_deg', (4,)))
        radius = number(geo, 'geometry', 'platform_joint_radius')
        joints = radius * np.stack([np.cos(angles), np.sin(angles)], axis=1)
        mode = array(geo, 'geometry', 'assembly_mode', (4,), [1, 1, 1, 1])
        if not np.all(np.abs(mode) == 1.0):
            raise ModelError(f'robot description {source}: geometry.assembly_mode entries '
                             f'must be +1 or -1, got {mode.tolist()}')
        limit = data.get('torque_limit', 20.0)
        limit = (array(data, '', 'torque_limit', (4,)) if isinstance(limit, (list, tuple))
                 else number(data, '', 'torque_limit', 20.0))
        kwargs = {
            'drive_axes': array(geo, 'geometry', 'drive_axes', (4, 2)), 'platform_joints': joints,
            'proximal_length': number(geo, 'geometry', 'proximal_length'),
            'distal_length': number(geo, 'geometry', 'distal_length'),
            'proximal_mass': number(ine, 'inertia', 'proximal_mass'),
            'proximal_inertia': number(ine, 'inertia', 'proximal_inertia'),
            'distal_mass': number(ine, 'inertia', 'distal_mass'),
            'distal_inertia': number(ine, 'inertia', 'distal_inertia'),
            'platform_mass': number(ine, 'inertia', 'platform_mass'),
            'platform_inertia': number(ine, 'inertia', 'platform_inertia'),
            'rotor_inertia': number(ine, 'inertia', 'rotor_inertia', 0.0, strict=False),
            'torque_limit': limit,
            'gravity': array(data, '', 'gravity', (2,), [0.0, 0.0]),
            'assembly_mode': mode,
            'drive_names': data.get('drive_names', ['drive_1', 'drive_2', 'drive_3', 'drive_4']),
            'coordinate_names': data.get('coordinate_names', ['x_E', 'y_E', 'psi']),
            'home_pose': array(data, '', 'home_pose', (3,), [0.0, 0.0, 0.0]),
            'max_radius': number(region, 'working_region', 'max_radius', 0.10),
            'max_abs_psi': number(region, 'working_region', 'max_abs_psi', 0.20),
            'sampling_period': number(data, '', 'sampling_period', 0.001),
            'controller_defaults': controllers,
            'name': name,
        }
        try:  # (the names, the sampling period's range, the home pose)
            return cls(**kwargs)
        except ModelError as exc:
            raise ModelError(f'robot description {source}: {exc}') from None

    @classmethod
    def default(cls):
        """Load the reference robot, ``config/robot.yaml`` of the package."""
        from redpar_ros import config_path
        return cls.from_yaml(config_path('robot.yaml'))

    def with_payload(self, extra_mass=0.0, extra_inertia=0.0):
        """Return a copy with extra payload mass [kg] and inertia [kg m^2] at E."""
        return RobotModel(self.A, self.c, self.l1, self.l2, self.m_p, self.I_p, self.m_d,
                          self.I_d, self.m_E + extra_mass, self.I_E + extra_inertia, self.J_r,
                          self.torque_limit, self.gravity, self.mode, self.drive_names,
                          self.coordinate_names, self.home_pose, self.max_radius,
                          self.max_abs_psi, self.dt_default, self.controller_defaults,
                          self.name)

    def with_rotor_inertia(self, rotor_inertia):
        """Return a copy with another rotor inertia [kg m^2] on each drive axis."""
        return RobotModel(self.A, self.c, self.l1, self.l2, self.m_p, self.I_p, self.m_d,
                          self.I_d, self.m_E, self.I_E, rotor_inertia,
                          self.torque_limit, self.gravity, self.mode, self.drive_names,
                          self.coordinate_names, self.home_pose, self.max_radius,
                          self.max_abs_psi, self.dt_default, self.controller_defaults,
                          self.name)

    def with_gravity(self, gravity):
        """Return a copy with another in-plane gravity vector [m/s^2]."""
        return RobotModel(self.A, self.c, self.l1, self.l2, self.m_p, self.I_p, self.m_d,
                          self.I_d, self.m_E, self.I_E, self.J_r,
                          self.torque_limit, gravity, self.mode, self.drive_names,
                          self.coordinate_names, self.home_pose, self.max_radius,
                          self.max_abs_psi, self.dt_default, self.controller_defaults,
                          self.name)

    def in_working_region(self, pose):
        """
        Return True when ``pose`` (3,) [m, m, rad] lies in the working region.

        Raises
        ------
        ModelError
            For a pose that is not 3 finite numbers.

        """
        x, y, psi = _floats(pose, 3, 'pose')
        return bool(np.hypot(x, y) <= self.max_radius + 1e-12
                    and abs(psi) <= self.max_abs_psi + 1e-12)

    # ------------------------------------------------------------ kinematics
    def geometry(self, pose, check=True):
        """
        Position-level kinematics of all legs at ``pose`` (3,) [m, m, rad].

        Raises
        ------
        SingularPoseError
            When a leg cannot reach the pose or is stretched/folded (singular).

        """
        x, y, psi = pose[0], pose[1], pose[2]
        cs, sn = np.cos(psi), np.sin(psi)
        c = self.c
        r = np.empty((4, 2))
        r[:, 0] = cs * c[:, 0] - sn * c[:, 1]
        r[:, 1] = sn * c[:, 0] + cs * c[:, 1]
        rp = np.empty((4, 2))
        rp[:, 0] = -r[:, 1]
        rp[:, 1] = r[:, 0]
        C = r.copy()
        C[:, 0] += x
        C[:, 1] += y
        d = C - self.A
        D = np.hypot(d[:, 0], d[:, 1])
        l1, l2 = self.l1, self.l2
        cosarg = (l1 * l1 + D * D - l2 * l2) / (2.0 * l1 * D)
        if check and not abs(cosarg).max() < 1.0:
            leg = int(np.argmax(np.abs(cosarg))) + 1
            raise SingularPoseError(
                f'pose {np.asarray(pose).tolist()} is outside the reachable set: '
                f'leg {leg} ({self.drive_names[leg - 1]}) would need a distance of '
                f'{D[leg - 1]:.4f} m between drive axis and platform joint')
        if not check:
            cosarg = np.minimum(np.maximum(cosarg, -1.0), 1.0)
        q = np.arctan2(d[:, 1], d[:, 0]) + self.mode * np.arccos(cosarg)
        u = np.empty((4, 2))
        u[:, 0] = np.cos(q)
        u[:, 1] = np.sin(q)
        up = np.empty((4, 2))
        up[:, 0] = -u[:, 1]
        up[:, 1] = u[:, 0]
        w = d - l1 * u
        e = w * (1.0 / l2)
        ep = np.empty((4, 2))
        ep[:, 0] = -e[:, 1]
        ep[:, 1] = e[:, 0]
        phi = np.arctan2(w[:, 1], w[:, 0])
        den = l1 * (w[:, 0] * up[:, 0] + w[:, 1] * up[:, 1])
        if check:
            sin_rel = den / (l1 * l2)
            if not abs(sin_rel).min() > _LEG_SINGULAR_SIN:
                leg = int(np.argmin(np.abs(sin_rel))) + 1
                raise SingularPoseError(
                    f'pose {np.asarray(pose).tolist()} is singular: leg {leg} '
                    f'({self.drive_names[leg - 1]}) is stretched or folded')
        return Geometry(pose, r, rp, C, q, u, up, w, e, ep, phi, den)

    def drive_angles(self, pose):
        """
        Inverse kinematics: drive angles (4,) [rad] at ``pose`` (3,) [m, m, rad].

        Raises
        ------
        SingularPoseError
            For a pose outside the reachable set or a singular one; the message
            names the pose and the leg.

        """
        pose = _as_vector(pose, 3, 'pose')
        geo = self.geometry(pose)
        Jq = self._drive_jacobian(geo)
        # Type-2 (platform) singularity: the four legs no longer span the 3 DOF.
        sv = np.linalg.svd(Jq, compute_uv=False)
        if sv[-1] < 1e-6 * sv[0]:
            raise SingularPoseError(
                f'pose {pose.tolist()} is singular: legs 1-4 cannot control all of '
                f'x_E, y_E, psi (smallest singular value {sv[-1]:.3g})')
        return geo.q.copy()

    def _drive_jacobian(self, geo):
        """dq/dy (4, 3): q_i' = w_i . C_i' / (l1 w_i . up_i)."""
        w = geo.w
        J = np.empty((4, 3))
        J[:, 0] = w[:, 0]
        J[:, 1] = w[:, 1]
        J[:, 2] = w[:, 0] * geo.rp[:, 0] + w[:, 1] * geo.rp[:, 1]
        J /= geo.den[:, None]
        return J

    def drive_jacobian(self, pose):
        """Return the drive Jacobian dq/dy (4, 3) [rad/m, rad/m, rad/rad] at ``pose``."""
        return np.array(self._fast_kin(_as_vector(pose, 3, 'pose'))[1])

    def drive_velocities(self, pose, velocity):
        """Drive velocities (4,) [rad/s] for platform velocity (3,) at ``pose``."""
        return self.drive_jacobian(pose) @ _as_vector(velocity, 3, 'velocity')

    def platform_pose(self, drive_angles, guess=None, tol=1e-13, max_iter=30):
        """
        Forward kinematics from the four drive angles (4,) [rad].

        A Gauss-Newton least-squares fit of the pose over the redundant
        measurement: it minimises ``sum_i wrap(q_i(y) - q_meas_i)^2``.

        Parameters
        ----------
        drive_angles : (4,) array_like [rad]
            Measured drive angles.
        guess : (3,) array_like, optional
            Starting pose [m, m, rad]; the home pose by default.
        tol : float
            The fit stops when no entry of a Gauss-Newton step [m, m, rad] is
            ``tol`` or more.
        max_iter : int
            Maximum number of Gauss-Newton iterations.

        Returns
        -------
        (3,) ndarray [m, m, rad]

        Raises
        ------
        ModelError
            When the fit does not converge, or the residual shows that the
            angles belong to no pose (inconsistent by more than 1e-3 rad RMS).

        """
        qm = _floats(drive_angles, 4, 'drive_angles')
        y = self.home_pose.tolist() if guess is None else _floats(guess, 3, 'guess')
        return np.array(self._pose_fit(qm, y, tol, max_iter)[0])

    def _pose_fit(self, qm, y, tol=1e-13, max_iter=30, kin=None):
        """
        :meth:`platform_pose` on floats: (pose, Jq) from angles ``qm`` and start ``y``.

        ``kin``: ``_fast_kin(y)`` if the caller has it already (computed ahead).
        Jq (4 tuples of 3 floats) is the Jacobian at the start of the last
        iteration, whose step was below ``tol`` (else None): the pose's own
        to within that step. In C where built (:attr:`accelerated`), else
        :meth:`_py_pose_fit`; the same floats. Where the fit fails the C path
        leaves it to the Python path, which raises the named error.
        """
        c = self._c
        if c is not None:
            r = c.pose_fit(qm, y, tol, max_iter, kin)
            if r is not None:
                return r
        return self._py_pose_fit(qm, y, tol, max_iter, kin)

    def _py_pose_fit(self, qm, y, tol=1e-13, max_iter=30, kin=None):
        """:meth:`_pose_fit` on Python floats (the reference of the C path)."""
        pi = np.pi
        two_pi = 2.0 * pi
        step_max = np.inf
        for _ in range(max_iter):
            try:
                q, J = self._fast_kin(y) if kin is None else kin
            except SingularPoseError as exc:
                raise ModelError(
                    f'forward kinematics of drive angles {qm} did not converge: '
                    f'the iteration left the workspace ({exc})') from exc
            kin = None
            res = [((a - b + pi) % two_pi) - pi for a, b in zip(q, qm)]
            d0, d1, d2 = _lstsq3(J, res)  # Gauss-Newton step: (J^T J) step = J^T res
            y = [y[0] - d0, y[1] - d1, y[2] - d2]
            step_max = max(abs(d0), abs(d1), abs(d2))
            if step_max < tol:
                break
        else:
            if step_max > 1e-9:
                raise ModelError(
                    f'forward kinematics of drive angles {qm} did not converge '
                    f'in {max_iter} iterations')
        rms = sqrt(sum(r * r for r in res) / 4.0)
        if rms > 1e-3:
            raise ModelError(
                f'drive angles {qm} are inconsistent: no pose matches them '
                f'(RMS residual {rms:.3g} rad)')
        return y, (J if step_max < tol else None)

    def platform_velocity(self, pose, drive_velocities):
        """Least-squares platform velocity (3,) from drive velocities (4,) [rad/s]."""
        qd = _floats(drive_velocities, 4, 'drive_velocities')
        _, J = self._fast_kin(_floats(pose, 3, 'pose'))
        return np.array(self._velocity_fit(J, qd))

    def _velocity_fit(self, J, qd):
        """Least-squares ydot (3 floats) of ``J ydot = qd`` (J: 4 rows of 3 floats; C if built)."""
        if self._c is not None:
            r = _dynamics.lstsq3(J, qd)
            if r is not None:
                return r
        return _lstsq3(J, qd)

    # ------------------------------------------------------ body derivatives
    def _body_derivatives(self, geo, V, Acc=None, order=2):
        """
        Leg body-coordinate derivatives for batches of (ydot, yddot), zero jerk.

        Parameters
        ----------
        geo : Geometry
            Position-level kinematics of the legs at the pose (:meth:`geometry`).
        V, Acc : (n, 3) ndarray
            Platform velocities and accelerations (Acc = 0 when None); the
            platform jerk is zero.
        order : 1, 2 or 3
            How many time derivatives to return.

        Returns
        -------
        list of (n, 4, 6) ndarrays
            The first ``order`` time derivatives of each leg's
            [P_x, P_y, q, D_x, D_y, phi]; the platform part is (ydot, yddot, 0).

        Notes
        -----
        Per leg, with w = C - B (|w| = l2), u = (cos q, sin q), u_p = (-sin q, cos q)
        and den = l1 w . u_p (the constraint w . w = l2^2 differentiated once,
        twice and three times); dots are time derivatives, d3 the third:

        * Cdot = Edot + psidot r_p, Cddot = Eddot + psiddot r_p - psidot^2 r,
          C_d3 = -3 psidot psiddot r - psidot^3 r_p;
        * qdot = w . Cdot / den, qddot = (w . (Cddot + l1 u qdot^2) + |wdot|^2) / den,
          q_d3 = (w . (C_d3 + l1 (3 u qdot qddot + u_p qdot^3)) + 3 wdot . wddot) / den;
        * Bdot = l1 u_p qdot, Bddot = l1 (u_p qddot - u qdot^2),
          B_d3 = l1 (u_p q_d3 - 3 u qdot qddot - u_p qdot^3); w derivatives = C's - B's;
        * phi derivatives from e_p . w_dk / l2 (plus phidot^3 for the third);
        * P = A + (B - A)/2, D = (B + C)/2.

        """
        n = V.shape[0]
        l1, l2 = self.l1, self.l2
        rx, ry = geo.r[:, 0], geo.r[:, 1]
        wx, wy = geo.w[:, 0], geo.w[:, 1]
        ux, uy = geo.u[:, 0], geo.u[:, 1]
        epx, epy = geo.ep[:, 0], geo.ep[:, 1]
        iden = 1.0 / geo.den
        il2 = 1.0 / l2
        vx, vy, vp = V[:, 0:1], V[:, 1:2], V[:, 2:3]
        # Velocity level; r_p = (-ry, rx), u_p = (-uy, ux).
        Cdx = vx - vp * ry
        Cdy = vy + vp * rx
        qd = (Cdx * wx + Cdy * wy) * iden
        Bdx = -l1 * uy * qd
        Bdy = l1 * ux * qd
        wdx = Cdx - Bdx
        wdy = Cdy - Bdy
        phid = (wdx * epx + wdy * epy) * il2
        out = [self._leg_bodies(n, qd, Bdx, Bdy, Cdx, Cdy, phid)]
        if order < 2:
            return out
        if Acc is None:
            Acc = np.zeros((n, 3))
        ax, ay, ap = Acc[:, 0:1], Acc[:, 1:2], Acc[:, 2:3]
        p2 = vp * vp
        Cddx = ax - ap * ry - p2 * rx
        Cddy = ay + ap * rx - p2 * ry
        q2 = qd * qd
        qdd = ((Cddx + l1 * ux * q2) * wx + (Cddy + l1 * uy * q2) * wy
               + wdx * wdx + wdy * wdy) * iden
        Bddx = l1 * (-uy * qdd - ux * q2)
        Bddy = l1 * (ux * qdd - uy * q2)
        wddx = Cddx - Bddx
        wddy = Cddy - Bddy
        phidd = (wddx * epx + wddy * epy) * il2
        out.append(self._leg_bodies(n, qdd, Bddx, Bddy, Cddx, Cddy, phidd))
        if order < 3:
            return out
        k3 = -3.0 * vp * ap
        p3 = p2 * vp
        Cdddx = k3 * rx + p3 * ry
        Cdddy = k3 * ry - p3 * rx
        q3 = q2 * qd
        qqq = 3.0 * qd * qdd
        ex_x = l1 * (qqq * ux - q3 * uy)
        ex_y = l1 * (qqq * uy + q3 * ux)
        qddd = ((Cdddx + ex_x) * wx + (Cdddy + ex_y) * wy
                + 3.0 * (wdx * wddx + wdy * wddy)) * iden
        Bdddx = -l1 * uy * qddd - ex_x
        Bdddy = l1 * ux * qddd - ex_y
        phiddd = ((Cdddx - Bdddx) * epx + (Cdddy - Bdddy) * epy) * il2 + phid ** 3
        out.append(self._leg_bodies(n, qddd, Bdddx, Bdddy, Cdddx, Cdddy, phiddd))
        return out

    @staticmethod
    def _leg_bodies(n, qx, Bx, By, Cx, Cy, phix):
        """Stack leg body derivatives (n, 4, 6): [P, q, D, phi] from B, C, q, phi."""
        out = np.empty((n, 4, 6))
        out[..., 0] = 0.5 * Bx            # proximal CoM P = A + (B - A) / 2
        out[..., 1] = 0.5 * By
        out[..., 2] = qx
        out[..., 3] = 0.5 * (Bx + Cx)     # distal CoM D = (B + C) / 2
        out[..., 4] = 0.5 * (By + Cy)
        out[..., 5] = phix
        return out

    # ------------------------------------------------- the paper's pieces
    def s(self, pose):
        """
        Return the coordinates of all bodies from inverse kinematics.

        They are s(y) (27,). Per leg i: [P_x, P_y, q_i, D_x, D_y, phi_i]
        [m, m, rad, m, m, rad], then the platform [x_E, y_E, psi].
        """
        pose = _as_vector(pose, 3, 'pose')
        geo = self.geometry(pose)
        B = self.A + self.l1 * geo.u
        legs = np.empty((4, 6))
        legs[:, 0:2] = 0.5 * (self.A + B)
        legs[:, 2] = geo.q
        legs[:, 3:5] = 0.5 * (B + geo.C)
        legs[:, 5] = geo.phi
        return np.concatenate([legs.ravel(), pose])

    def R(self, pose):
        """
        R = ds/dy (27, 3) at ``pose`` (3,) [m, m, rad].

        Rows as :meth:`s` (positions [m], angles [rad]), columns x_E, y_E [m] and
        psi [rad]: each entry in the row's unit per the column's (m/m, rad/m,
        m/rad or rad/rad).
        """
        geo = self.geometry(_as_vector(pose, 3, 'pose'))
        (sd,) = self._body_derivatives(geo, self._eye3, order=1)
        return np.vstack([sd.reshape(3, 24).T, self._eye3])

    def Rdot_ydot(self, pose, velocity):
        """Return the convective acceleration Rdot ydot (27,) [m/s^2, rad/s^2]."""
        geo = self.geometry(_as_vector(pose, 3, 'pose'))
        V = _as_vector(velocity, 3, 'velocity')[None]
        _, sdd = self._body_derivatives(geo, V, order=2)
        return np.concatenate([sdd[0].ravel(), np.zeros(3)])

    @property
    def M(self):
        """Diagonal mass matrix (27, 27) [kg, kg m^2] of the body coordinates s."""
        return np.diag(np.concatenate([np.tile(self.leg_weights, 4), self.platform_weights]))

    @property
    def T(self):
        """Input map (27, 4): drive torque i acts on the drive angle q_i."""
        T = np.zeros((27, 4))
        for i in range(4):
            T[6 * i + 2, i] = 1.0
        return T

    @property
    def g(self):
        """Gravity forces on the body coordinates (27,) [N, N m]."""
        gx, gy = self.gravity
        legs = np.tile([self.m_p * gx, self.m_p * gy, 0.0, self.m_d * gx, self.m_d * gy, 0.0], 4)
        return np.concatenate([legs, [self.m_E * gx, self.m_E * gy, 0.0]])

    # ------------------------------------------------------------ hot path
    def _fast_terms(self, pose, velocity, legs_out=None):
        """
        Scalar hot path of eq. (1): Jq, mass matrix, convective and gravity terms.

        In C where built (:attr:`accelerated`), else :meth:`_py_fast_terms`; the
        same floats either way. A pose the C path cannot take (outside the
        workspace) goes to the Python path, which raises the named error.
        Parameters and returns: :meth:`_py_fast_terms`.
        """
        c = self._c
        if c is not None:
            r = c.terms(pose, velocity) if legs_out is None else c.terms(pose, velocity, legs_out)
            if r is not None:
                return r
        return self._py_fast_terms(pose, velocity, legs_out)

    def _py_fast_terms(self, pose, velocity, legs_out=None):
        """
        Scalar hot path of eq. (1) on Python floats (the reference of the C path).

        Written leg by leg on Python floats: with arrays of only four legs,
        numpy's per-call overhead (about 0.4 us a call) costs more than the
        arithmetic, so this path is about five times faster than the batched
        numpy formulation (:meth:`_terms`), against which the tests check it.

        Parameters
        ----------
        pose, velocity : sequences of 3 floats
            [m, m, rad], [m/s, m/s, rad/s]
        legs_out : list, optional
            Receives each leg's position-level geometry (see below).

        Returns
        -------
        Jq : list of 4 tuples (3 floats) -- rows of dq/dy
        Mv : tuple (m00, m01, m02, m11, m12, m22) of the mass matrix R^T M R
        h : list of 3 floats -- R^T M Rdot ydot
        G : list of 3 floats -- R^T g

        When ``legs_out`` is a list, each leg's (rx, ry, wx, wy, cos q, sin q, den)
        is appended to it (the position-level geometry, for linearize()).

        """
        x, y, psi = pose[0], pose[1], pose[2]
        xd, yd, psid = velocity[0], velocity[1], velocity[2]
        cs, sn = cos(psi), sin(psi)
        l1, l2 = self.l1, self.l2
        l1sq_m_l2sq = l1 * l1 - l2 * l2
        Ia, md, Id = self._I_axis, self.m_d, self.I_d
        gx, gy = self._gravity_xy
        grav = gx != 0.0 or gy != 0.0
        half_l1_mp = 0.5 * l1 * self.m_p
        p2 = psid * psid
        m00 = self.m_E
        m11 = self.m_E
        m22 = self.I_E
        m01 = m02 = m12 = 0.0
        h0 = h1 = h2 = 0.0
        G0 = self.m_E * gx
        G1 = self.m_E * gy
        G2 = 0.0
        Jq = []
        for (Ax, Ay, cx, cy, mode, leg) in self._legs:
            rx = cs * cx - sn * cy
            ry = sn * cx + cs * cy
            dx = x + rx - Ax
            dy = y + ry - Ay
            D = sqrt(dx * dx + dy * dy)
            ca = (l1sq_m_l2sq + D * D) / (2.0 * l1 * D)
            if not -1.0 < ca < 1.0:
                self.geometry(np.array([x, y, psi], float))  # raises the named error
            q = atan2(dy, dx) + mode * acos(ca)
            cq, sq = cos(q), sin(q)
            wx = dx - l1 * cq
            wy = dy - l1 * sq
            den = l1 * (wy * cq - wx * sq)
            if abs(den) <= self._den_min:
                self.geometry(np.array([x, y, psi], float))
            if legs_out is not None:
                legs_out.append((rx, ry, wx, wy, cq, sq, den))
            # rp = (-ry, rx)
            j0 = wx / den
            j1 = wy / den
            j2 = (wy * rx - wx * ry) / den
            Jq.append((j0, j1, j2))
            epx = -wy / l2
            epy = wx / l2
            epup = -epx * sq + epy * cq
            k = l1 * epup
            f0 = (epx - k * j0) / l2
            f1 = (epy - k * j1) / l2
            f2 = (epy * rx - epx * ry - k * j2) / l2
            a = -0.5 * l1 * sq
            b = 0.5 * l1 * cq
            dx0 = a * j0 + 0.5
            dx1 = a * j1
            dx2 = a * j2 - 0.5 * ry
            dy0 = b * j0
            dy1 = b * j1 + 0.5
            dy2 = b * j2 + 0.5 * rx
            m00 += Ia * j0 * j0 + md * (dx0 * dx0 + dy0 * dy0) + Id * f0 * f0
            m01 += Ia * j0 * j1 + md * (dx0 * dx1 + dy0 * dy1) + Id * f0 * f1
            m02 += Ia * j0 * j2 + md * (dx0 * dx2 + dy0 * dy2) + Id * f0 * f2
            m11 += Ia * j1 * j1 + md * (dx1 * dx1 + dy1 * dy1) + Id * f1 * f1
            m12 += Ia * j1 * j2 + md * (dx1 * dx2 + dy1 * dy2) + Id * f1 * f2
            m22 += Ia * j2 * j2 + md * (dx2 * dx2 + dy2 * dy2) + Id * f2 * f2
            # Convective accelerations (yddot = 0).
            qd = j0 * xd + j1 * yd + j2 * psid
            q2 = qd * qd
            wdx = xd - psid * ry + l1 * sq * qd
            wdy = yd + psid * rx - l1 * cq * qd
            Cddx = -p2 * rx
            Cddy = -p2 * ry
            qdd = (wx * (Cddx + l1 * cq * q2) + wy * (Cddy + l1 * sq * q2)
                   + wdx * wdx + wdy * wdy) / den
            Bddx = l1 * (-sq * qdd - cq * q2)
            Bddy = l1 * (cq * qdd - sq * q2)
            phidd = (epx * (Cddx - Bddx) + epy * (Cddy - Bddy)) / l2
            Ddx = 0.5 * md * (Bddx + Cddx)
            Ddy = 0.5 * md * (Bddy + Cddy)
            Iq = Ia * qdd
            Ip = Id * phidd
            h0 += Iq * j0 + Ddx * dx0 + Ddy * dy0 + Ip * f0
            h1 += Iq * j1 + Ddx * dx1 + Ddy * dy1 + Ip * f1
            h2 += Iq * j2 + Ddx * dx2 + Ddy * dy2 + Ip * f2
            if grav:
                gq = half_l1_mp * (-sq * gx + cq * gy)
                G0 += gq * j0 + md * (dx0 * gx + dy0 * gy)
                G1 += gq * j1 + md * (dx1 * gx + dy1 * gy)
                G2 += gq * j2 + md * (dx2 * gx + dy2 * gy)
        return Jq, (m00, m01, m02, m11, m12, m22), (h0, h1, h2), (G0, G1, G2)

    def _fast_kin(self, pose):
        """
        Scalar inverse kinematics: drive angles and dq/dy rows at ``pose``.

        In C where built (:attr:`accelerated`), else :meth:`_py_fast_kin`; the
        same floats either way. A pose the C path cannot take goes to the
        Python path, which raises the named error.

        Returns
        -------
        q : list of 4 floats [rad]
        Jq : list of 4 tuples of 3 floats

        """
        c = self._c
        if c is not None:
            r = c.kin(pose)
            if r is not None:
                return r
        return self._py_fast_kin(pose)

    def _py_fast_kin(self, pose):
        """:meth:`_fast_kin` on Python floats (the reference of the C path)."""
        x, y, psi = pose[0], pose[1], pose[2]
        cs, sn = cos(psi), sin(psi)
        l1 = self.l1
        l1sq_m_l2sq = l1 * l1 - self.l2 * self.l2
        qs = []
        Jq = []
        for (Ax, Ay, cx, cy, mode, leg) in self._legs:
            rx = cs * cx - sn * cy
            ry = sn * cx + cs * cy
            dx = x + rx - Ax
            dy = y + ry - Ay
            D = sqrt(dx * dx + dy * dy)
            ca = (l1sq_m_l2sq + D * D) / (2.0 * l1 * D)
            if not -1.0 < ca < 1.0:
                self.geometry(np.array([x, y, psi], float))  # raises the named error
            q = atan2(dy, dx) + mode * acos(ca)
            cq, sq = cos(q), sin(q)
            wx = dx - l1 * cq
            wy = dy - l1 * sq
            den = l1 * (wy * cq - wx * sq)
            if abs(den) <= self._den_min:
                self.geometry(np.array([x, y, psi], float))
            qs.append(q)
            Jq.append((wx / den, wy / den, (wy * rx - wx * ry) / den))
        return qs, Jq

    def _fast_accel(self, pose, velocity, torque):
        """Forward dynamics on floats: yddot as a tuple of 3 floats (in C where built)."""
        c = self._c
        if c is not None:
            r = c.accel(pose, velocity, torque)
            if r is not None:
                return r
        return self._py_fast_accel(pose, velocity, torque)

    def _py_fast_accel(self, pose, velocity, torque):
        """Forward dynamics on Python floats (the reference of the C path)."""
        Jq, Mv, h, G = self._py_fast_terms(pose, velocity)
        u0, u1, u2, u3 = torque[0], torque[1], torque[2], torque[3]
        a, b, c = Jq[0], Jq[1], Jq[2]
        d = Jq[3]
        r0 = a[0] * u0 + b[0] * u1 + c[0] * u2 + d[0] * u3 + G[0] - h[0]
        r1 = a[1] * u0 + b[1] * u1 + c[1] * u2 + d[1] * u3 + G[1] - h[1]
        r2 = a[2] * u0 + b[2] * u1 + c[2] * u2 + d[2] * u3 + G[2] - h[2]
        return _solve_sym3(Mv, r0, r1, r2)

    # --------------------------------------------------------- dynamics core
    def _terms(self, pose, velocity):
        """
        Jq (4,3), mass matrix (3,3), R^T M Rdot ydot (3,), R^T g (3,).

        The hot path of the dynamics: leg Jacobians and the convective terms
        written out on (4,) arrays without batching.
        """
        geo = self.geometry(pose)
        l1, l2 = self.l1, self.l2
        w, rp, r, up, u, ep = geo.w, geo.rp, geo.r, geo.up, geo.u, geo.ep
        den = geo.den
        # dC/dy = [[1, 0, rp_x], [0, 1, rp_y]]; dq/dy; dphi/dy.
        Jq = np.empty((4, 3))
        Jq[:, 0] = w[:, 0]
        Jq[:, 1] = w[:, 1]
        Jq[:, 2] = w[:, 0] * rp[:, 0] + w[:, 1] * rp[:, 1]
        Jq /= den[:, None]
        epup = ep[:, 0] * up[:, 0] + ep[:, 1] * up[:, 1]
        Jphi = np.empty((4, 3))
        Jphi[:, 0] = ep[:, 0]
        Jphi[:, 1] = ep[:, 1]
        Jphi[:, 2] = ep[:, 0] * rp[:, 0] + ep[:, 1] * rp[:, 1]
        Jphi -= l1 * epup[:, None] * Jq
        Jphi /= l2
        # Distal CoM D = (B + C)/2: dD/dy = (l1 up Jq + dC/dy) / 2, per component.
        JDx = 0.5 * l1 * up[:, 0:1] * Jq
        JDx[:, 0] += 0.5
        JDx[:, 2] += 0.5 * rp[:, 0]
        JDy = 0.5 * l1 * up[:, 1:2] * Jq
        JDy[:, 1] += 0.5
        JDy[:, 2] += 0.5 * rp[:, 1]
        # Weighted stack: mass matrix = W^T W + platform.
        W = np.concatenate([Jq, JDx, JDy, Jphi])  # (16, 3)
        wts = self._stack_weights
        Mbar = (W.T * wts) @ W + self._Mplat
        # Convective accelerations with yddot = 0.
        xd, yd, psid = velocity[0], velocity[1], velocity[2]
        Cdx = xd + psid * rp[:, 0]
        Cdy = yd + psid * rp[:, 1]
        qd = Jq @ velocity
        wdx = Cdx - l1 * up[:, 0] * qd
        wdy = Cdy - l1 * up[:, 1] * qd
        p2 = psid * psid
        q2 = qd * qd
        Cddx = -p2 * r[:, 0]
        Cddy = -p2 * r[:, 1]
        qdd = (w[:, 0] * (Cddx + l1 * u[:, 0] * q2) + w[:, 1] * (Cddy + l1 * u[:, 1] * q2)
               + wdx * wdx + wdy * wdy) / den
        Bddx = l1 * (up[:, 0] * qdd - u[:, 0] * q2)
        Bddy = l1 * (up[:, 1] * qdd - u[:, 1] * q2)
        phidd = (ep[:, 0] * (Cddx - Bddx) + ep[:, 1] * (Cddy - Bddy)) / l2
        Ddd_x = 0.5 * (Bddx + Cddx)
        Ddd_y = 0.5 * (Bddy + Cddy)
        acc = np.concatenate([qdd, Ddd_x, Ddd_y, phidd])  # matches W's rows
        h = W.T @ (wts * acc)
        # Gravity, R^T g: proximal CoM moves with (l1/2) up qdot, distal with dD/dy.
        gx, gy = self.gravity
        if gx != 0.0 or gy != 0.0:
            upg = up[:, 0] * gx + up[:, 1] * gy
            G = (0.5 * l1 * self.m_p * upg) @ Jq + self.m_d * (gx * JDx.sum(0) + gy * JDy.sum(0))
            G[0] += self.m_E * gx
            G[1] += self.m_E * gy
        else:
            G = np.zeros(3)
        return Jq, Mbar, h, G

    def mass_matrix(self, pose):
        """Return the mass matrix R^T M R (3, 3) [kg, kg m, kg m^2] at ``pose``."""
        return self._terms(_as_vector(pose, 3, 'pose'), np.zeros(3))[1]

    def input_matrix(self, pose):
        """
        Return the input matrix R^T T = (dq/dy)^T (3, 4) at ``pose`` (3,) [m, m, rad].

        Generalised force per drive torque: rows x_E, y_E [N per N m = 1/m], psi
        [N m per N m].
        """
        return self.drive_jacobian(pose).T

    def forward_dynamics(self, pose, velocity, torque):
        """
        Platform acceleration (3,) [m/s^2, m/s^2, rad/s^2], eq. (1) solved.

        Parameters
        ----------
        pose : (3,) [m, m, rad]
            Platform pose.
        velocity : (3,) [m/s, m/s, rad/s]
            Platform velocity.
        torque : (4,) [N m]
            Drive torques.

        """
        return np.array(self._fast_accel(_floats(pose, 3, 'pose'),
                                         _floats(velocity, 3, 'velocity'),
                                         _floats(torque, 4, 'torque')))

    def inverse_dynamics(self, pose, velocity, acceleration):
        """
        Minimum-norm drive torques (4,) [N m] that give ``acceleration`` (3,).

        Solves the rank-deficient R^T T u = R^T M R yddot + R^T M Rdot ydot - R^T g
        by orthogonal-triangular decomposition (minimum norm, Lawson & Hanson).
        """
        Jq, Mv, h, G = self._fast_terms(_floats(pose, 3, 'pose'),
                                        _floats(velocity, 3, 'velocity'))
        a0, a1, a2 = _floats(acceleration, 3, 'acceleration')
        m00, m01, m02, m11, m12, m22 = Mv
        rhs = np.array([m00 * a0 + m01 * a1 + m02 * a2 + h[0] - G[0],
                        m01 * a0 + m11 * a1 + m12 * a2 + h[1] - G[1],
                        m02 * a0 + m12 * a1 + m22 * a2 + h[2] - G[2]])
        return min_norm_solve(np.array(Jq).T, rhs)

    def null_space(self, pose):
        """
        Return the unit torque vector (4,) in the null space of R^T T (moves nothing).

        The sign is fixed so that drive_1's entry is positive; the sign pattern
        over the four drives is what anti-backlash control keeps (it holds over
        the working region: no entry crosses zero there).
        """
        n = null_vector(self.drive_jacobian(pose).T)
        return -n if n[0] < 0 else n

    def B(self, pose):
        """
        Return B = (R^T M R)^{-1} R^T T (3, 4) at the pose y (3,) [m, m, rad], eq. (8).

        Acceleration per drive torque: rows x_E, y_E [m/s^2 per N m], psi
        [rad/s^2 per N m].
        """
        Jq, Mbar, _, _ = self._terms(_as_vector(pose, 3, 'pose'), np.zeros(3))
        return np.linalg.solve(Mbar, Jq.T)

    def f(self, pose, velocity):
        """
        Return f = (R^T M R)^{-1} (R^T g - R^T M Rdot ydot) (3,), eq. (8).

        The platform acceleration without torque [m/s^2, m/s^2, rad/s^2] at the
        pose y (3,) [m, m, rad] and velocity ydot (3,) [m/s, m/s, rad/s].
        """
        Jq, Mbar, h, G = self._terms(_as_vector(pose, 3, 'pose'),
                                     _as_vector(velocity, 3, 'velocity'))
        return np.linalg.solve(Mbar, G - h)

    def f_X(self, X):
        """
        f(X) (6,) of eq. (2): (ydot, f(y, ydot)).

        X = (y, ydot) (6,) [m, m, rad, m/s, m/s, rad/s]; f(X) in [m/s, m/s,
        rad/s, m/s^2, m/s^2, rad/s^2].
        """
        X = _as_vector(X, 6, 'X')
        return np.concatenate([X[3:], self.f(X[:3], X[3:])])

    def g_X(self, X):
        """g(X) (6, 4) of eq. (2): (0, B(y)), [m/s^2 or rad/s^2 per N m], X (6,) as f_X's."""
        X = _as_vector(X, 6, 'X')
        return np.vstack([np.zeros((3, 4)), self.B(X[:3])])

    def linearize(self, X, u):
        """
        Analytic linearisation of eq. (2) at the state X (6,) and input u (4,).

        The scalar leg-by-leg path :meth:`_linearize_terms` (Python floats, no
        numpy temporaries: ~4 times faster than the batched numpy formulation
        :meth:`_linearize_numpy`, which the tests keep as its reference).

        Returns
        -------
        A_c : (6, 6) ndarray
            d(f(X) + g(X) u)/dX [1/s, 1/s^2 blocks, in the units of X and xdot].
        B_c : (6, 4) ndarray
            g(X) [m/s^2 or rad/s^2 per N m in its lower rows; zeros above].
        xdot : (6,) ndarray
            f(X) + g(X) u, so that
            ``Xdot ~= xdot + A_c (X' - X) + B_c (u' - u)``.

        """
        Xl = _floats(X, 6, 'X')
        ul = _floats(u, 4, 'u')
        dA, dV, Bl, a = self._linearize_terms(Xl, ul)
        A_c = np.zeros((6, 6))
        A_c[0, 3] = A_c[1, 4] = A_c[2, 5] = 1.0
        A_c[3:6, 0:3] = dA
        A_c[3:6, 3:6] = dV
        B_c = np.zeros((6, 4))
        B_c[3:6] = Bl
        return A_c, B_c, np.array(Xl[3:] + a)

    def _linearize_terms(self, X, u):
        """
        Scalar core of :meth:`linearize`: the lower blocks of A_c and B_c, and a.

        In C where built (:attr:`accelerated`), else :meth:`_py_linearize_terms`;
        the same floats either way, and a state the C path cannot take goes to
        the Python path (which raises its error). Parameters and returns:
        :meth:`_py_linearize_terms`.
        """
        c = self._c
        if c is not None:
            r = c.linearize(X, u)
            if r is not None:
                return r
        return self._py_linearize_terms(X, u)

    def _py_linearize_terms(self, X, u):
        r"""
        Scalar core of :meth:`linearize` on Python floats (the reference of the C path).

        Parameters
        ----------
        X : list of 6 floats [m, m, rad, m/s, m/s, rad/s]
            The state (y, ydot).
        u : list of 4 floats [N m]
            The drive torques.

        Returns
        -------
        dA : list of 3 lists of 3 floats
            da/dy (row i: the acceleration a_i, column k: y_k) [1/s^2].
        dV : list of 3 lists of 3 floats
            da/dydot [1/s].
        B : list of 3 lists of 4 floats
            B(y) = (R^T M R)^{-1} R^T T, eq. (8) [m/(N m s^2), rad/(N m s^2)].
        a : list of 3 floats
            yddot = f(y, ydot) + B(y) u [m/s^2, rad/s^2].

        Notes
        -----
        Eq. (1) as the balance of generalised forces, leg by leg, on the body
        coordinates q (drive: proximal arm plus rotor, inertia I_a about the
        axis), D (distal centre of mass, m_d) and phi (distal angle, I_d):

        .. math::

            \Phi(y, \dot y, a) = \sum_i \big[J_{q,i}(u_i + g_{q,i} - I_a\ddot q_i)
            + J_{D,i}^T m_d (g - \ddot D_i) - J_{\phi,i}^T I_d \ddot\phi_i\big]
            + m_E g - M_E a = 0,

        with :math:`g_{q,i} = (l_1/2) m_p\, u_p\cdot g` (the proximal arm's weight,
        its centre at A + (l1/2) u). Then :math:`\bar M\,\partial a/\partial y_k =
        \partial\Phi/\partial y_k` and :math:`\bar M\,\partial a/\partial\dot y_j =
        \partial\Phi/\partial\dot y_j` at fixed a, where per leg

        * :math:`\partial_k J^T F` terms: all second-derivative forms of the leg
          reduce to the one of q, :math:`H_q(e_k, e_j) = (-\delta_{k2}\delta_{j2}
          w\cdot r + l_1 (w\cdot u) J_k J_j + w_k'\cdot w_j')/den` (w_k' = dw/dy_k),
          because :math:`H_B = l_1(u_p H_q - u J J^T)`, :math:`H_C = -r` at
          (psi, psi) only and :math:`H_\phi = e_p\cdot(H_C - H_B)/l_2`;
        * the body accelerations' own derivatives at fixed (ydot, a):
          :math:`\partial_k \ddot q = H_q(e_k, a) + \partial_k H_q(\dot y, \dot y)`,
          the latter from :math:`H_q(\dot y, \dot y) = N/den` differentiated,
          then :math:`\partial_k\ddot B`, :math:`\partial_k\ddot C`,
          :math:`\partial_k\ddot\phi` by the chain rule;
        * :math:`\partial/\partial\dot y_j` of the body accelerations:
          :math:`2 H_q(\dot y, e_j)` and the same chain.

        The same quantities as the polarisation identities of
        :meth:`_linearize_numpy`, evaluated in closed form instead of along 22
        directions; the tests compare both (to round-off) and both against
        finite differences of the forward dynamics.

        """
        y, v = X[:3], X[3:]
        v0, v1, v2 = v
        legs = []
        Jq, Mv, h, G = self._py_fast_terms(y, v, legs)
        (a0_, a1_, a2_), (b0_, b1_, b2_), (c0_, c1_, c2_), (d0_, d1_, d2_) = Jq
        u0, u1, u2, u3 = u
        # Mbar^{-1} (symmetric) from the Cholesky factor, applied to 11 vectors below.
        n00, n01, n02, n11, n12, n22 = _inv_sym3(Mv)
        r0 = a0_ * u0 + b0_ * u1 + c0_ * u2 + d0_ * u3 + G[0] - h[0]
        r1 = a1_ * u0 + b1_ * u1 + c1_ * u2 + d1_ * u3 + G[1] - h[1]
        r2 = a2_ * u0 + b2_ * u1 + c2_ * u2 + d2_ * u3 + G[2] - h[2]
        a0 = n00 * r0 + n01 * r1 + n02 * r2
        a1 = n01 * r0 + n11 * r1 + n12 * r2
        a2 = n02 * r0 + n12 * r1 + n22 * r2
        l1, l2 = self.l1, self.l2
        il2 = 1.0 / l2
        il2sq = il2 * il2
        Ia, md, Id = self._I_axis, self.m_d, self.I_d
        qmd = 0.25 * md
        qmdl = qmd * l1 * l1                    # (m_d l1/2) (l1/2)
        gx, gy = self._gravity_xy
        hmp = 0.5 * l1 * self.m_p
        p2 = v2 * v2
        # Sums over legs of dPhi/dy_k (Y{k}{i}) and dPhi/dydot_j (V{j}{i}).
        Y00 = Y01 = Y02 = Y10 = Y11 = Y12 = Y20 = Y21 = Y22 = 0.0
        V00 = V01 = V02 = V10 = V11 = V12 = V20 = V21 = V22 = 0.0
        for (rx, ry, wx, wy, cq, sq, den), (j0, j1, j2), ui in zip(legs, Jq, u):
            idn = 1.0 / den
            l1s = l1 * sq
            l1c = l1 * cq
            # w_k' = dw/dy_k = dC/dy_k - l1 u_p J_k, u_p = (-sin q, cos q).
            w0x = 1.0 + l1s * j0
            w0y = -l1c * j0
            w1x = l1s * j1
            w1y = 1.0 - l1c * j1
            w2x = -ry + l1s * j2
            w2y = rx - l1c * j2
            wu = wx * cq + wy * sq                  # w . u
            cwu = l1 * wu
            # H_q(e_k, e_j), symmetric.
            H00 = (cwu * j0 * j0 + w0x * w0x + w0y * w0y) * idn
            H01 = (cwu * j0 * j1 + w0x * w1x + w0y * w1y) * idn
            H02 = (cwu * j0 * j2 + w0x * w2x + w0y * w2y) * idn
            H11 = (cwu * j1 * j1 + w1x * w1x + w1y * w1y) * idn
            H12 = (cwu * j1 * j2 + w1x * w2x + w1y * w2y) * idn
            H22 = (cwu * j2 * j2 + w2x * w2x + w2y * w2y - (wx * rx + wy * ry)) * idn
            # H_q(e_k, ydot), H_q(e_k, a), H_q(ydot, ydot); qdot; wdot.
            Hv0 = H00 * v0 + H01 * v1 + H02 * v2
            Hv1 = H01 * v0 + H11 * v1 + H12 * v2
            Hv2 = H02 * v0 + H12 * v1 + H22 * v2
            Hvv = Hv0 * v0 + Hv1 * v1 + Hv2 * v2
            Ha0 = H00 * a0 + H01 * a1 + H02 * a2
            Ha1 = H01 * a0 + H11 * a1 + H12 * a2
            Ha2 = H02 * a0 + H12 * a1 + H22 * a2
            qd = j0 * v0 + j1 * v1 + j2 * v2
            q2 = qd * qd
            wdx = w0x * v0 + w1x * v1 + w2x * v2
            wdy = w0y * v0 + w1y * v1 + w2y * v2
            # Body accelerations of the actual motion (ydot, a).
            qdd = j0 * a0 + j1 * a1 + j2 * a2 + Hvv
            Bddx = l1 * (-sq * qdd - cq * q2)
            Bddy = l1 * (cq * qdd - sq * q2)
            Cddx = a0 - a2 * ry - p2 * rx
            Cddy = a1 + a2 * rx - p2 * ry
            Wx = Cddx - Bddx                        # wddot
            Wy = Cddy - Bddy
            epx = -wy * il2
            epy = wx * il2
            phidd = (epx * Wx + epy * Wy) * il2
            # Residual forces: on q (with the proximal weight), on D, on phi.
            Fq = ui + hmp * (cq * gy - sq * gx) - Ia * qdd
            FDx = md * (gx - 0.5 * (Bddx + Cddx))
            FDy = md * (gy - 0.5 * (Bddy + Cddy))
            Fp = -Id * phidd
            # d(J^T F)/dy_k at fixed F = alpha H_q + beta J J^T + gamma (psi, psi).
            alpha = Fq + 0.5 * l1 * (cq * FDy - sq * FDx) - Fp * l1 * wu * il2sq
            beta = (-0.5 * l1 * (cq * FDx + sq * FDy) - Fp * den * il2sq
                    - hmp * (cq * gx + sq * gy))
            gamma = -0.5 * (rx * FDx + ry * FDy) - Fp * (wx * ry - wy * rx) * il2sq
            # Generalised force of a perturbation of the leg's body accelerations
            # (xq, xB, xC, xphi), D = (B + C)/2: J_q (I_a xq + (m_d l1/2) u_p . xD)
            # + (m_d/2) dC/dy^T xD + I_d J_phi xphi. Every perturbation below has
            # xB = l1 (u_p s1 - u s2) (+ xC) and xphi = (cross - l1 (w . u) s1 - den s2)/l2^2
            # (+ e_p . xC / l2), so its force is linear in (xq, s1, s2, cross):
            # with s1 = xq - q2 J_k it is xq GS + s2 G2 + cross Gp - q2 J_k G1.
            kk = cwu * il2                          # l1 e_p . u_p
            Idf0 = Id * (epx - kk * j0) * il2       # I_d J_phi
            Idf1 = Id * (epy - kk * j1) * il2
            Idf2 = Id * (epy * rx - epx * ry - kk * j2) * il2
            c1 = cwu * il2sq
            c2 = den * il2sq
            ql = qmd * l1
            rup = rx * cq + ry * sq                 # r x u_p
            ru = rx * sq - ry * cq                  # r x u
            G10 = qmdl * j0 - ql * sq - c1 * Idf0
            G11 = qmdl * j1 + ql * cq - c1 * Idf1
            G12 = qmdl * j2 + ql * rup - c1 * Idf2
            GS0 = Ia * j0 + G10
            GS1 = Ia * j1 + G11
            GS2 = Ia * j2 + G12
            G20 = -ql * cq - c2 * Idf0
            G21 = -ql * sq - c2 * Idf1
            G22 = -ql * ru - c2 * Idf2
            Gp0 = Idf0 * il2sq
            Gp1 = Idf1 * il2sq
            Gp2 = Idf2 * il2sq
            # alpha H_q(e_k, .) + beta J_k J plus the -q2 J_k G1 part of the force.
            BJ0 = beta * j0 + q2 * G10
            BJ1 = beta * j1 + q2 * G11
            BJ2 = beta * j2 + q2 * G12
            # d/dy_k of H_q(ydot, ydot) = N / den: dN_k and d den_k (k = 0, 1, 2);
            # w_k' . u = dC_k . u, w_k' . u_p = dC_k . u_p - l1 J_k.
            wup = den / l1                          # w . u_p
            cq2 = 2.0 * cwu * qd - 2.0 * l1 * (wdy * cq - wdx * sq)
            l1qd2 = 2.0 * l1 * qd * (wdx * cq + wdy * sq)
            l1q2 = l1 * q2
            p2rx, p2ry = p2 * rx, p2 * ry
            dN0 = -(w0x * p2rx + w0y * p2ry) + l1q2 * (cq + wup * j0) + cq2 * Hv0 + l1qd2 * j0
            dN1 = -(w1x * p2rx + w1y * p2ry) + l1q2 * (sq + wup * j1) + cq2 * Hv1 + l1qd2 * j1
            dN2 = (-(w2x * p2rx + w2y * p2ry) + l1q2 * (ru + wup * j2)
                   + cq2 * Hv2 + l1qd2 * j2
                   + p2 * (wx * ry - wy * rx) - 2.0 * v2 * (wdx * rx + wdy * ry))
            lw = l1 + wu
            qd2 = 2.0 * qd
            # k = 0, 1, 2: S = d/dy_k of the body accelerations at fixed (ydot, a):
            # S_q = H_q(e_k, a) + d/dy_k H_q(ydot, ydot), s2 = J_k qdd + 2 qdot H_q(e_k, ydot).
            Sq = Ha0 + (dN0 + Hvv * l1 * (sq + lw * j0)) * idn
            s2 = j0 * qdd + qd2 * Hv0
            cr = w0x * Wy - w0y * Wx
            Y00 += alpha * H00 + j0 * BJ0 - Sq * GS0 - s2 * G20 - cr * Gp0
            Y01 += alpha * H01 + j0 * BJ1 - Sq * GS1 - s2 * G21 - cr * Gp1
            Y02 += alpha * H02 + j0 * BJ2 - Sq * GS2 - s2 * G22 - cr * Gp2
            Sq = Ha1 + (dN1 - Hvv * l1 * (cq - lw * j1)) * idn
            s2 = j1 * qdd + qd2 * Hv1
            cr = w1x * Wy - w1y * Wx
            Y10 += alpha * H01 + j1 * BJ0 - Sq * GS0 - s2 * G20 - cr * Gp0
            Y11 += alpha * H11 + j1 * BJ1 - Sq * GS1 - s2 * G21 - cr * Gp1
            Y12 += alpha * H12 + j1 * BJ2 - Sq * GS2 - s2 * G22 - cr * Gp2
            Sq = Ha2 + (dN2 - Hvv * l1 * (rup - lw * j2)) * idn
            s2 = j2 * qdd + qd2 * Hv2
            cr = w2x * Wy - w2y * Wx
            # psi moves C too: S_C = dC''/dpsi = (-a2 rx + p2 ry, -a2 ry - p2 rx).
            SCx = p2ry - a2 * rx
            SCy = -a2 * ry - p2rx
            e = ql * (cq * SCy - sq * SCx)          # (m_d l1/4) u_p . S_C
            f = (epx * SCx + epy * SCy) * il2       # e_p . S_C / l2
            Y20 += (alpha * H02 + j2 * BJ0 - Sq * GS0 - s2 * G20 - cr * Gp0
                    - e * j0 - qmd * SCx - Idf0 * f)
            Y21 += (alpha * H12 + j2 * BJ1 - Sq * GS1 - s2 * G21 - cr * Gp1
                    - e * j1 - qmd * SCy - Idf1 * f)
            Y22 += (alpha * H22 + j2 * BJ2 - Sq * GS2 - s2 * G22 - cr * Gp2
                    - e * j2 - qmd * (rx * SCy - ry * SCx) - Idf2 * f + gamma)
            # j = 0, 1, 2: d/dydot_j of the body accelerations: xq = 2 H_q(ydot, e_j),
            # s1 = xq, s2 = 2 qdot J_j, cross = 0; for psi also x_C = -2 psidot r.
            x0 = 2.0 * Hv0
            s0 = qd2 * j0
            V00 -= x0 * GS0 + s0 * G20
            V01 -= x0 * GS1 + s0 * G21
            V02 -= x0 * GS2 + s0 * G22
            x0 = 2.0 * Hv1
            s0 = qd2 * j1
            V10 -= x0 * GS0 + s0 * G20
            V11 -= x0 * GS1 + s0 * G21
            V12 -= x0 * GS2 + s0 * G22
            x0 = 2.0 * Hv2
            s0 = qd2 * j2
            m2v = -2.0 * v2
            e = ql * m2v * (cq * ry - sq * rx)      # (m_d l1/4) u_p . x_C
            f = m2v * (epx * rx + epy * ry) * il2   # e_p . x_C / l2
            V20 -= x0 * GS0 + s0 * G20 + e * j0 + qmd * m2v * rx + Idf0 * f
            V21 -= x0 * GS1 + s0 * G21 + e * j1 + qmd * m2v * ry + Idf1 * f
            V22 -= x0 * GS2 + s0 * G22 + e * j2 + Idf2 * f
        # Mbar^{-1} times the columns: row i of each result, n_i. = row i of Mbar^{-1}.
        dA, dV, B = [], [], []
        for m0, m1, m2 in ((n00, n01, n02), (n01, n11, n12), (n02, n12, n22)):
            dA.append([m0 * Y00 + m1 * Y01 + m2 * Y02, m0 * Y10 + m1 * Y11 + m2 * Y12,
                       m0 * Y20 + m1 * Y21 + m2 * Y22])
            dV.append([m0 * V00 + m1 * V01 + m2 * V02, m0 * V10 + m1 * V11 + m2 * V12,
                       m0 * V20 + m1 * V21 + m2 * V22])
            B.append([m0 * a0_ + m1 * a1_ + m2 * a2_, m0 * b0_ + m1 * b1_ + m2 * b2_,
                      m0 * c0_ + m1 * c1_ + m2 * c2_, m0 * d0_ + m1 * d1_ + m2 * d2_])
        return dA, dV, B, [a0, a1, a2]

    def _linearize_numpy(self, X, u):
        """
        Evaluate :meth:`linearize` in the batched numpy formulation (reference of the scalar path).

        Returns the same (A_c (6, 6), B_c (6, 4), xdot (6,)) as :meth:`linearize`.

        Notes
        -----
        With a = yddot, F_s = T u + g - M (R a + Rdot ydot) the residual body
        forces (R^T F_s = 0), and H, T3 the second and third derivative forms of
        s(y):

        * (R^T M R) da/dy_k = (dR/dy_k)^T F_s - R^T M (T3(e_k, ydot, ydot) + H(e_k, a)),
        * (R^T M R) da/dydot_j = -2 R^T M H(ydot, e_j).

        H and T3 come from the acceleration and jerk kinematics by the exact
        polarisation identities H(a, b) = (Q(a+b) - Q(a-b))/4 and
        T3(a, b, b) = (P(b+a) - P(b-a) - 2 P(a))/6, Q(v) and P(v) being s'' and
        s''' along y(t) with y' = v, y'' = y''' = 0.

        """
        X = _as_vector(X, 6, 'X')
        u = _as_vector(u, 4, 'u')
        y, yd = X[:3], X[3:]
        legs = []
        Jq_l, Mv, h, G = self._fast_terms(y.tolist(), yd.tolist(), legs)
        Jq = np.array(Jq_l)
        geo = _LegArrays(np.array(legs), self.l2)
        m00, m01, m02, m11, m12, m22 = Mv
        Mbar = np.array([[m00, m01, m02], [m01, m11, m12], [m02, m12, m22]])
        a = np.linalg.solve(Mbar, Jq.T @ u + np.subtract(G, h))
        # One batch of (ydot, yddot) directions for the polarisation identities;
        # the last row is the actual motion (ydot, a) for the residual forces.
        V = self._lin_V.copy()          # copies: linearize() is thread safe
        V[3:6] = yd + self._eye3
        V[6:9] = yd - self._eye3
        V[15:18] = self._eye3 + a
        V[18:21] = self._eye3 - a
        V[21] = yd
        Acc = np.zeros((22, 3))
        Acc[21] = a
        sd, sdd, sddd = self._body_derivatives(geo, V, Acc, order=3)
        n = V.shape[0]
        sd = sd.reshape(n, 24)
        sdd = sdd.reshape(n, 24)
        sddd = sddd.reshape(n, 24)
        lw = self._lw24
        Rw = sd[0:3] * lw                            # (3, 24): rows of R^T M (legs)
        # H(e_k, e_j), (3, 3, 24); symmetric.
        H = np.empty((3, 3, 24))
        H[0, 0], H[1, 1], H[2, 2] = sdd[0], sdd[1], sdd[2]
        Hoff = 0.25 * (sdd[9:12] - sdd[12:15])       # pairs (0,1), (0,2), (1,2)
        H[0, 1] = H[1, 0] = Hoff[0]
        H[0, 2] = H[2, 0] = Hoff[1]
        H[1, 2] = H[2, 1] = Hoff[2]
        dQ_dyd = 0.5 * (sdd[3:6] - sdd[6:9])         # 2 H(ydot, e_j)
        H_ea = 0.25 * (sdd[15:18] - sdd[18:21])      # H(e_k, a)
        T3 = (sddd[3:6] - sddd[6:9] - 2.0 * sddd[0:3]) * (1.0 / 6.0)   # T3(e_k, yd, yd)
        # Residual body forces on the legs, F_s = T u + g - M sdd (the platform
        # coordinates are y itself: their H and T3 vanish).
        F = self._F_const - lw * sdd[21]
        F[2::6] += u
        dM_y = H @ F - (T3 + H_ea) @ Rw.T          # row k: Mbar da/dy_k
        dM_yd = -(dQ_dyd @ Rw.T)                     # row j: Mbar da/dydot_j
        sol = np.linalg.solve(Mbar, np.hstack([dM_y.T, dM_yd.T, Jq.T]))
        A_c = np.zeros((6, 6))
        A_c[0:3, 3:6] = self._eye3
        A_c[3:6, 0:3] = sol[:, 0:3]
        A_c[3:6, 3:6] = sol[:, 3:6]
        B_c = np.zeros((6, 4))
        B_c[3:6] = sol[:, 6:10]
        xdot = np.concatenate([yd, a])
        return A_c, B_c, xdot

    def df_dX(self, X):
        """Analytic Jacobian of f(X) (6, 6) of eq. (2) with respect to X."""
        return self.linearize(X, np.zeros(4))[0]

    def dgu_dX(self, X, u):
        """Analytic Jacobian of g(X) u (6, 6) with respect to X, for torques u (4,)."""
        return self.linearize(X, u)[0] - self.df_dX(X)

    def kinetic_energy(self, pose, velocity):
        """Kinetic energy [J] of all bodies, 1/2 ydot^T R^T M R ydot; pose, velocity (3,) SI."""
        v = _as_vector(velocity, 3, 'velocity')
        return 0.5 * v @ self.mass_matrix(pose) @ v

    def potential_energy(self, pose):
        """
        Gravitational potential energy [J] at ``pose`` (3,) [m, m, rad]: -g . sum(m_i r_i).

        r_i the bodies' CoM positions [m] in the base frame, so the energy is zero
        with every CoM at the base frame's origin (and always zero without gravity).
        """
        s = self.s(pose)
        legs = s[:24].reshape(4, 6)
        mr = (self.m_p * legs[:, 0:2].sum(0) + self.m_d * legs[:, 3:5].sum(0)
              + self.m_E * s[24:26])
        return -float(self.gravity @ mr)


class _LegArrays:
    """The parts of :class:`Geometry` that _body_derivatives reads, from scalars."""

    __slots__ = ('r', 'w', 'u', 'ep', 'den')

    def __init__(self, legs, l2):
        # legs: (4, 7) rows (rx, ry, wx, wy, cos q, sin q, den)
        self.r = legs[:, 0:2]
        self.w = legs[:, 2:4]
        self.u = legs[:, 4:6]
        ep = np.empty((4, 2))
        ep[:, 0] = -legs[:, 3] / l2
        ep[:, 1] = legs[:, 2] / l2
        self.ep = ep
        self.den = legs[:, 6]


def min_norm_solve(Bm, b):
    """
    Minimum-norm solution u (n,) of the underdetermined B u = b, B (m, n), m < n.

    Orthogonal-triangular decomposition (Lawson & Hanson, ch. 13): B^T = Q R,
    so B = R^T Q^T, u = Q z with R^T z = b. Raises ModelError when B is rank
    deficient.
    """
    Q, Rt = np.linalg.qr(Bm.T)
    diag = np.abs(np.diag(Rt))
    if diag.min() <= 1e-12 * max(diag.max(), 1e-300):
        raise ModelError('the input matrix is rank deficient: the pose is singular')
    z = _solve_lower(Rt.T, b)
    return Q @ z


def _solve_lower(L, b):
    """Forward substitution for a small lower-triangular L (m, m)."""
    m = L.shape[0]
    z = np.empty(m)
    for i in range(m):
        z[i] = (b[i] - L[i, :i] @ z[:i]) / L[i, i]
    return z


def null_vector(Bm):
    """
    Return the unit vector (n,) spanning the null space of a full-rank B (n-1, n).

    Taken from the complete QR decomposition of B^T (its last column of Q);
    the sign makes the largest-magnitude entry positive.
    """
    Q, _ = np.linalg.qr(Bm.T, mode='complete')
    n = Q[:, -1]
    if n[np.argmax(np.abs(n))] < 0:
        n = -n
    return n


def _chol3(Mv):
    """
    Cholesky factor L (M = L L^T) of a symmetric positive definite 3x3 matrix.

    ``Mv`` = (m00, m01, m02, m11, m12, m22); returns (L00, L10, L20, L11, L21, L22).
    A matrix that is not positive definite raises ValueError (math domain error).
    """
    m00, m01, m02, m11, m12, m22 = Mv
    L00 = sqrt(m00)
    L10 = m01 / L00
    L20 = m02 / L00
    L11 = sqrt(m11 - L10 * L10)
    L21 = (m12 - L20 * L10) / L11
    L22 = sqrt(m22 - L20 * L20 - L21 * L21)
    return L00, L10, L20, L11, L21, L22


def _chol_solve3(L, r0, r1, r2):
    """Solve M x = r with the factor L of :func:`_chol3`; a tuple of 3 floats."""
    L00, L10, L20, L11, L21, L22 = L
    z0 = r0 / L00
    z1 = (r1 - L10 * z0) / L11
    z2 = (r2 - L20 * z0 - L21 * z1) / L22
    x2 = z2 / L22
    x1 = (z1 - L21 * x2) / L11
    return ((z0 - L10 * x1 - L20 * x2) / L00, x1, x2)


def _lstsq3(J, r):
    """
    Return the least-squares x (3 floats) of ``J x = r`` by the normal equations.

    J: rows of 3 floats, r: as many floats; x from the normal equations
    ``(J^T J) x = J^T r`` (J of full column rank).
    """
    n00 = n01 = n02 = n11 = n12 = n22 = g0 = g1 = g2 = 0.0
    for (a, b, c), v in zip(J, r):
        n00 += a * a; n01 += a * b; n02 += a * c  # noqa: E702
        n11 += b * b; n12 += b * c; n22 += c * c  # noqa: E702
        g0 += a * v; g1 += b * v; g2 += c * v  # noqa: E702
    return _solve_sym3((n00, n01, n02, n11, n12, n22), g0, g1, g2)


def _solve_sym3(Mv, r0, r1, r2):
    """
    Solve the symmetric positive definite 3x3 system M x = r by Cholesky.

    ``Mv`` = (m00, m01, m02, m11, m12, m22); returns a tuple of 3 floats.
    """
    return _chol_solve3(_chol3(Mv), r0, r1, r2)


def _inv_sym3(Mv):
    """
    Inverse of the symmetric positive definite 3x3 ``Mv`` = (m00, m01, m02, m11, m12, m22).

    By Cholesky, M = L L^T and M^{-1} = L^{-T} L^{-1}; returns the inverse's
    (i00, i01, i02, i11, i12, i22), floats. The mass matrix of the working
    region has cond ~1e2-1e3 (psi in rad, x and y in m): applying the inverse
    instead of two triangular solves costs ~1e-16 relative.
    """
    m00, m01, m02, m11, m12, m22 = Mv
    L00 = sqrt(m00)
    L10 = m01 / L00
    L20 = m02 / L00
    L11 = sqrt(m11 - L10 * L10)
    L21 = (m12 - L20 * L10) / L11
    L22 = sqrt(m22 - L20 * L20 - L21 * L21)
    # L^{-1} (lower triangular).
    k00 = 1.0 / L00
    k11 = 1.0 / L11
    k22 = 1.0 / L22
    k10 = -L10 * k00 * k11
    k21 = -L21 * k11 * k22
    k20 = -(L20 * k00 + L21 * k10) * k22
    return (k00 * k00 + k10 * k10 + k20 * k20, k10 * k11 + k20 * k21, k20 * k22,
            k11 * k11 + k21 * k21, k21 * k22, k22 * k22)
