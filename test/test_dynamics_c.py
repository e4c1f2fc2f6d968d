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
    """Check the offline closed loop with and without the C path: the same metrics."""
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
