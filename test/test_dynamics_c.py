"""
Tests of the C twin of the model's hot path (``redpar_ros._dynamics``) against the Python.

The C path is the Python's expressions in the same order, built without fused
multiply-add, so the two give the same floats: every comparison here is ``==``,
not a tolerance. Where the C path cannot take a state (outside the workspace)
the Python path raises its named error, as it always did.
"""

import copy
import pickle
import shutil
import sysconfig

import numpy as np
import pytest
from redpar_ros import model as model_module
from redpar_ros.controllers import gpc as gpc_module
from redpar_ros.model import model_path, ModelError, PURE_PYTHON_ENV, RobotModel
from redpar_ros.plant import Plant, PlantError
from redpar_ros.sim import run, SimConfig
from redpar_ros.trajectory import Trajectory

N_STATES = 4000
SEED = 20261216

needs_c = pytest.mark.skipif(model_module._dynamics is None,
                             reason='redpar_ros._dynamics is not built (no C compiler)')


def states(n=N_STATES, seed=SEED, radius=0.3, psi=0.3):
    """Return ``n`` seeded (pose, velocity, torque) as lists of floats, some outside reach."""
    rng = np.random.default_rng(seed)
    poses = np.column_stack([rng.uniform(-radius, radius, (n, 2)), rng.uniform(-psi, psi, n)])
    vel = rng.normal(0.0, 0.5, (n, 3))
    torque = rng.normal(0.0, 5.0, (n, 4))
    return [(p.tolist(), v.tolist(), u.tolist()) for p, v, u in zip(poses, vel, torque)]


@pytest.fixture(scope='module', params=('reference', 'gravity', 'rotor'))
def models(request):
    """Give the same robot twice, (C, Python): the reference, with gravity, with rotor inertia."""
    base = RobotModel.default()
    if request.param == 'gravity':
        base = base.with_gravity((0.0, -9.81))
    elif request.param == 'rotor':
        base = base.with_rotor_inertia(2e-4)
    pure = base.with_payload()              # the same robot
    pure._c = None
    return base, pure


def test_the_extension_is_built_where_a_compiler_is():
    """Check that a machine with a C compiler built the C path (setup.py: optional)."""
    cc = (sysconfig.get_config_var('CC') or 'cc').split()[0]
    if shutil.which(cc) is None:
        pytest.skip(f'no C compiler ({cc}): the Python path runs')
    assert model_module._dynamics is not None, 'setup.py did not build redpar_ros._dynamics'
    assert RobotModel.default().accelerated


def test_the_environment_variable_selects_the_python_path(monkeypatch):
    """Check that REDPAR_PURE_PYTHON=1 gives models without the C path, and 0 with it."""
    monkeypatch.setenv(PURE_PYTHON_ENV, '1')
    pure = RobotModel.default()
    assert not pure.accelerated
    monkeypatch.setenv(PURE_PYTHON_ENV, '0')
    default = RobotModel.default()
    assert default.accelerated is (model_module._dynamics is not None)
    # what the nodes' start-up lines say
    if default.accelerated:
        assert model_path(default) == 'model in C (redpar_ros._dynamics)'
        assert model_path(pure) == f'model in Python ({PURE_PYTHON_ENV} set)'
    else:
        assert model_path(default) == 'model in Python (redpar_ros._dynamics not built)'


@needs_c
def test_terms_and_accelerations_are_the_same_floats(models):
    """Check Jq, M, h, G, the legs' geometry, yddot and the linearisation, C against Python."""
    c, py = models
    assert c.accelerated and not py.accelerated
    compared = outside = 0
    for pose, vel, u in states():
        try:
            want = py._py_fast_terms(pose, vel, legs_py := [])
        except ModelError:
            assert c._c.terms(pose, vel) is None
            assert c._c.accel(pose, vel, u) is None
            assert c._c.linearize(pose + vel, u) is None
            outside += 1
            continue
        got = c._c.terms(pose, vel, legs_c := [])
        assert got == want and legs_c == legs_py
        assert c._c.accel(pose, vel, u) == py._py_fast_accel(pose, vel, u)
        assert c._fast_accel(pose, vel, u) == py._fast_accel(pose, vel, u)
        X = pose + vel
        assert c._c.linearize(X, u) == py._py_linearize_terms(X, u)
        assert c._linearize_terms(X, u) == py._linearize_terms(X, u)
        compared += 1
    assert compared > 500 and outside > 500       # both kinds were seen


@needs_c
def test_the_kinematics_are_the_same_floats(models):
    """Check the drive angles and dq/dy rows (``_fast_kin``), C against Python."""
    c, py = models
    compared = outside = 0
    for pose, _, _ in states():
        try:
            want = py._py_fast_kin(pose)
        except ModelError as exc:
            assert c._c.kin(pose) is None
            with pytest.raises(ModelError) as got:
                c._fast_kin(pose)                      # the Python path's named error
            assert str(got.value) == str(exc)
            outside += 1
            continue
        assert c._c.kin(pose) == want and c._fast_kin(pose) == want
        compared += 1
    assert compared > 500 and outside > 500


def _fit_or_error(model, *args, **kw):
    try:
        return model._pose_fit(*args, **kw)
    except (ModelError, ValueError, ZeroDivisionError) as exc:
        return type(exc), str(exc)


@needs_c
def test_the_pose_fit_is_the_same_floats(models):
    """
    Check the forward kinematics' fit (``_pose_fit``) and the velocity fit, C against Python.

    From near and far starts, with the kinematics computed ahead, with angles
    wrapped by 2 pi, inconsistent angles and too few iterations: the same pose,
    Jacobian and named error.
    """
    c, py = models
    rng = np.random.default_rng(SEED)
    kinds = {'fit': 0, 'error': 0, 'no J': 0}
    for pose, vel, _ in states(1500, radius=0.12, psi=0.2):
        try:
            q, J = py._py_fast_kin(pose)
        except ModelError:
            continue
        assert c._velocity_fit(J, vel + [0.1]) == py._velocity_fit(J, vel + [0.1])
        near = [pose[0] + rng.normal(0, 1e-4), pose[1] + rng.normal(0, 1e-4),
                pose[2] + rng.normal(0, 1e-3)]
        far = [pose[0] + rng.normal(0, 0.05), pose[1] + rng.normal(0, 0.05),
               pose[2] + rng.normal(0, 0.3)]
        wrapped = [a + 2.0 * np.pi * k for a, k in zip(q, (1, -1, 0, 2))]
        bad = [q[0] + 0.2] + q[1:]
        cases = [((q, near), {}), ((q, far), {}), ((wrapped, near), {}), ((bad, near), {}),
                 ((q, near), {'max_iter': 1}), ((q, near), {'max_iter': 0}),
                 ((q, near), {'kin': py._py_fast_kin(near)} if _reach(py, near) else {}),
                 ((q, near), {'tol': 0.0, 'max_iter': 3})]
        for args, kw in cases:
            got, want = _fit_or_error(c, *args, **kw), _fit_or_error(py, *args, **kw)
            assert got == want, (args, kw)
            if isinstance(want[0], type):
                kinds['error'] += 1
            else:
                kinds['fit' if want[1] is not None else 'no J'] += 1
    assert all(n > 20 for n in kinds.values()), kinds


@needs_c
def test_a_rank_deficient_least_squares_is_left_to_the_python_error():
    """Check that lstsq3 gives None where model._lstsq3 raises (J not of full column rank)."""
    J, r = [(1.0, 2.0, 0.0), (2.0, 4.0, 0.0), (0.0, 0.0, 1.0), (1.0, 2.0, 1.0)], [1.0] * 4
    assert model_module._dynamics.lstsq3(J, r) is None
    with pytest.raises((ValueError, ZeroDivisionError)):
        model_module._lstsq3(J, r)
    J[1] = (2.0, 4.5, 0.0)
    assert model_module._dynamics.lstsq3(J, r) == model_module._lstsq3(J, r)


@needs_c
def test_the_minimum_norm_torque_and_null_vector_are_the_same_floats(models):
    """
    Check IDC's and SMC's redundancy split (``min_norm_and_null_floats``), C against Python.

    At the input matrices of the seeded states and at random ones, bit for bit; a rank-
    deficient matrix gives the Python path's LinAlgError; the laws take the C path on an
    accelerated model only.
    """
    from redpar_ros.controllers import make_controller, redundancy
    c, py = models
    rng = np.random.default_rng(SEED)
    compared = 0
    for pose, vel, _ in states(2000):
        try:
            Jq = py._py_fast_terms(pose, vel)[0]
        except ModelError:
            continue
        A, b = [list(r) for r in zip(*Jq)], rng.normal(0.0, 5.0, 3).tolist()
        assert model_module._dynamics.min_norm_null(A, b) == \
            redundancy.min_norm_and_null_floats(A, b)
        compared += 1
    for _ in range(2000):
        A, b = rng.normal(0.0, 1.0, (3, 4)).tolist(), rng.normal(0.0, 1.0, 3).tolist()
        assert model_module._dynamics.min_norm_null(A, b) == \
            redundancy.min_norm_and_null_floats(A, b)
    assert compared > 500
    A = [[1.0, 2.0, 3.0, 4.0], [2.0, 4.0, 6.0, 8.0], [0.0, 1.0, 0.0, 1.0]]
    assert model_module._dynamics.min_norm_null(A, [1.0, 2.0, 3.0]) is None
    with pytest.raises(np.linalg.LinAlgError, match='rank deficient'):
        redundancy._min_norm_and_null_c(A, [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match='A must have 3 rows'):
        model_module._dynamics.min_norm_null(A[:2], [1.0, 2.0, 3.0])
    for law in ('idc', 'smc'):
        assert make_controller(law, c, 0.001)._min_norm is redundancy._min_norm_and_null_c
        assert make_controller(law, py, 0.001)._min_norm is redundancy.min_norm_and_null_floats


def _reach(model, pose):
    try:
        model._py_fast_kin(pose)
    except ModelError:
        return False
    return True


@needs_c
def test_numpy_input_gives_the_same_floats(models):
    """Check that arrays and numpy scalars (what some callers pass) give the same result."""
    c, py = models
    pose, vel, u = states(1, radius=0.05, psi=0.1)[0]
    arr = np.array(pose), np.array(vel), np.array(u)
    assert c._fast_terms(arr[0], arr[1]) == py._fast_terms(pose, vel)
    assert c._fast_accel(*arr) == py._fast_accel(pose, vel, u)
    assert c._fast_terms(tuple(arr[0]), list(arr[1])) == py._fast_terms(pose, vel)


@needs_c
def test_outside_the_workspace_the_named_error_is_raised():
    """Check that a pose out of reach raises the Python path's named error through the C one."""
    c = RobotModel.default()
    with pytest.raises(ModelError) as from_c:
        c._fast_terms([0.5, 0.0, 0.0], [0.0, 0.0, 0.0])
    c._c = None
    with pytest.raises(ModelError) as from_py:
        c._fast_terms([0.5, 0.0, 0.0], [0.0, 0.0, 0.0])
    assert type(from_c.value) is type(from_py.value) and str(from_c.value) == str(from_py.value)


@needs_c
@pytest.mark.parametrize(('value', 'error', 'match'), [
    ([0.0, 0.0], ValueError, 'pose must have 3 entries, got 2'),
    ([0.0, 0.0, 0.0, 0.0], ValueError, 'pose must have 3 entries, got 4'),
    (['a', 0.0, 0.0], TypeError, 'must be real number'),
    (None, TypeError, 'pose'),
])
def test_bad_arguments_raise_a_clear_error(value, error, match):
    """Check that a wrong length or type raises at once, naming the argument."""
    c = RobotModel.default()._c
    with pytest.raises(error, match=match):
        c.terms(value, [0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match='torque must have 4 entries'):
        c.accel([0.0] * 3, [0.0] * 3, [0.0] * 3)
    with pytest.raises(ValueError, match='X must have 6 entries'):
        c.linearize([0.0] * 3, [0.0] * 4)
    with pytest.raises(error, match=match):
        c.kin(value)
    with pytest.raises(ValueError, match='qm must have 4 entries'):
        c.pose_fit([0.0] * 3, [0.0] * 3, 1e-13, 30)
    with pytest.raises(TypeError, match='kin must be'):
        c.pose_fit([0.0] * 4, [0.0] * 3, 1e-13, 30, [0.0] * 4)
    with pytest.raises(ValueError, match='J must have 1 to 16 rows'):
        model_module._dynamics.lstsq3([], [])
    with pytest.raises(ValueError, match='r must have 2 entries'):
        model_module._dynamics.lstsq3([(1.0, 0.0, 0.0), (0.0, 1.0, 1.0)], [1.0])


@needs_c
@pytest.mark.parametrize(('friction', 'substeps'), [(0.0, 1), (0.05, 1), (0.0, 3)])
def test_the_plant_steps_to_the_same_states(models, friction, substeps):
    """
    Check 1500 plant steps (RK4) under random torques: the same states, bit for bit.

    With gravity the platform falls out of the workspace: both plants then raise the
    same error at the same step.
    """
    c, py = models
    plants = [Plant(m, joint_friction=friction, substeps=substeps) for m in (c, py)]
    rng = np.random.default_rng(SEED)
    for p in plants:
        p.reset([0.01, -0.02, 0.03], [0.05, 0.02, -0.1])
    for _ in range(1500):
        u = rng.normal(0.0, 0.3, 4)
        errors = []
        for p in plants:
            try:
                p.step(u)
                errors.append(None)
            except PlantError as exc:
                errors.append(str(exc))
        assert errors[0] == errors[1]
        assert plants[0]._y == plants[1]._y and plants[0]._yd == plants[1]._yd
        if errors[0] is not None:
            break
    assert plants[0].time == plants[1].time and plants[0].steps == plants[1].steps > 100
    assert np.abs(plants[0].pose - [0.01, -0.02, 0.03]).max() > 1e-3      # it moved


@needs_c
def test_a_plant_that_leaves_the_workspace_fails_as_before():
    """Check that the C step gives the Python step's PlantError and leaves the state as it was."""
    errors = []
    for accelerated in (True, False):
        m = RobotModel.default()
        if not accelerated:
            m._c = None
        p = Plant(m)
        p.reset([0.0, 0.0, 0.0], [400.0, 0.0, 0.0])      # 400 m/s: out of reach in 1 ms
        before = (list(p._y), list(p._yd), p.steps)
        with pytest.raises(PlantError) as exc:
            p.step([0.0] * 4)
        assert (p._y, p._yd, p.steps) == before
        errors.append(str(exc.value))
    assert errors[0] == errors[1] and 'left the workspace' in errors[0]


@needs_c
@pytest.mark.parametrize(('strategy', 'redundancy', 'extra'), [
    ('gpc', 'min_energy', {}),
    ('idc', 'anti_backlash', {'noise': 1e-7}),
    ('smc', 'min_energy', {'friction': 0.02, 'mismatch': 0.1}),
])
def test_the_closed_loop_gives_the_same_run(monkeypatch, strategy, redundancy, extra):
    """
    Check the offline closed loop with and without the C path: the same metrics.

    GPC's own C linear algebra (``redpar_ros._gpc``, the same to round-off, not bit
    for bit: test_gpc_c.py) is left out here, so that the model's two paths are compared.
    """
    monkeypatch.setattr(gpc_module, '_gpc', None)
    traj = Trajectory.default(dt=0.001)
    config = SimConfig(strategy=strategy, redundancy=redundancy, **extra)
    results = []
    for pure in ('0', '1'):
        monkeypatch.setenv(PURE_PYTHON_ENV, pure)      # every model the run makes
        res = run(config, model=RobotModel.default(), trajectory=traj)
        results.append({k: v for k, v in res.metrics.items()
                        if not k.endswith('_us') and k != 'realtime_factor'})
    assert results[0] == results[1]
    assert results[0]['rms_position_error_m'] > 0.0


def test_a_copied_or_pickled_model_computes_the_same():
    """Check that deepcopy and pickle keep a model whole, the C path made anew."""
    m = RobotModel.default().with_gravity((0.0, -9.81))
    pose, vel, u = states(1, radius=0.05, psi=0.1)[0]
    for other in (copy.deepcopy(m), pickle.loads(pickle.dumps(m))):
        assert other.accelerated is m.accelerated
        assert other._c is not m._c or m._c is None
        assert other._fast_accel(pose, vel, u) == m._fast_accel(pose, vel, u)


@needs_c
@pytest.mark.parametrize('platform_mass', [-50.0, None])
def test_a_mass_matrix_that_is_not_positive_definite_fails_as_in_python(platform_mass):
    """Check that a negative (or zero-pivot) mass matrix gives the Python's error through C."""
    m = RobotModel.default()
    # past the constructor's checks: a platform mass that makes R^T M R indefinite,
    # or all inertia zero (a zero pivot)
    if platform_mass is None:
        m.m_E = m.I_E = m.m_d = m.I_d = m._I_axis = 0.0
    else:
        m.m_E = platform_mass
    m._c = m._c_model()
    pose, vel, u = states(1, radius=0.05, psi=0.1)[0]
    assert m._c.accel(pose, vel, u) is None and m._c.linearize(pose + vel, u) is None
    errors = []
    for c in (m._c, None):
        m._c = c
        with pytest.raises((ValueError, ZeroDivisionError)) as exc:
            m._fast_accel(pose, vel, u)
        errors.append((type(exc.value), str(exc.value)))
    assert errors[0] == errors[1]
