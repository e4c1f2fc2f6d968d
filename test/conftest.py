"""
Shared fixtures and the tolerances of the model and plant tests, in one place.

Every tolerance below is either a rounding bound (``EXACT``-like, a few hundred
ulps of the quantities compared) or the truncation error of a finite-difference
formula at the step given next to it.
"""

import os
from types import SimpleNamespace

import numpy as np
import pytest
from redpar_ros import config_path
from redpar_ros.model import RobotModel
from redpar_ros.trajectory import Trajectory

# --------------------------------------------------------------- tolerances
TOL = SimpleNamespace(
    # Quantities that are equal up to rounding (relative to their scale).
    exact=1e-12,
    # Two formulations of the same arithmetic (scalar path vs numpy path).
    formulation=1e-12,
    # Forward kinematics round trip [m, rad].
    fk=1e-12,
    # First derivatives by central differences, step FD_STEP: truncation
    # ~ h^2 |s'''| ~ 1e-12, rounding ~ eps |s| / h ~ 1e-10 (relative).
    fd_step=1e-6,
    fd_rtol=1e-7,
    # Second difference of s along a line, step FD2_STEP, with one Richardson
    # extrapolation (h and h/2): truncation ~ h^4, rounding ~ eps / h^2.
    fd2_step=1e-3,
    fd2_rtol=1e-7,
    # Directional derivative of R(y) ydot (first difference, analytic R).
    fd_dir_rtol=1e-8,
    # Linearisation against central differences (the brief's 1e-6 relative).
    lin_step=1e-6,
    lin_rtol=1e-6,
    # Kinetic energy from finite-differenced body velocities (own IK).
    ke_rtol=1e-8,
    # Energy drift of a tight DOP853 integration (relative to the energy scale).
    energy_rtol=1e-9,
    # Null-space torque: change of the acceleration [m/s^2, rad/s^2].
    null_abs=1e-12,
    # Plant RK4 at 1 ms against DOP853: per second of motion [m] / [rad].
    plant_err_per_s=1e-9,
    # Encoder noise std: relative statistical tolerance (8000 samples give ~0.8 %).
    noise_std_rtol=0.05,
)

# ------------------------------------------------------------ test states
SEED = 20240611
N_POSES = 5
MAX_RADIUS = 0.08     # |E| <= 0.08 m
MAX_PSI = 0.15        # |psi| <= 0.15 rad
MAX_SPEED = 0.3       # [m/s]
MAX_PSI_RATE = 1.0    # [rad/s]
GRAVITY = (0.0, -9.81)


def random_states(n=N_POSES, seed=SEED):
    """``n`` seeded poses (uniform in the disc |E| <= 0.08, |psi| <= 0.15) and velocities."""
    rng = np.random.default_rng(seed)
    r = MAX_RADIUS * np.sqrt(rng.uniform(0.0, 1.0, n))
    a = rng.uniform(-np.pi, np.pi, n)
    poses = np.stack([r * np.cos(a), r * np.sin(a), rng.uniform(-MAX_PSI, MAX_PSI, n)], 1)
    vel = np.concatenate([rng.uniform(-MAX_SPEED, MAX_SPEED, (n, 2)),
                          rng.uniform(-MAX_PSI_RATE, MAX_PSI_RATE, (n, 1))], 1)
    torque = rng.uniform(-5.0, 5.0, (n, 4))
    acc = np.concatenate([rng.uniform(-2.0, 2.0, (n, 2)), rng.uniform(-10.0, 10.0, (n, 1))], 1)
    return poses, vel, torque, acc


POSES, VELOCITIES, TORQUES, ACCELERATIONS = random_states()
STATE_IDS = [f'state{i}' for i in range(N_POSES)]
VARIANTS = ('reference', 'gravity')


@pytest.fixture(scope='session')
def reference_model():
    return RobotModel.default()


@pytest.fixture(scope='session')
def gravity_model(reference_model):
    return reference_model.with_gravity(GRAVITY)


@pytest.fixture(scope='session', params=VARIANTS)
def any_model(request, reference_model, gravity_model):
    """Give the reference robot (no gravity) and its vertical variant (g = (0, -9.81))."""
    return reference_model if request.param == 'reference' else gravity_model


@pytest.fixture(scope='session')
def robot_yaml_path():
    return config_path('robot.yaml')


@pytest.fixture(scope='session')
def tol():
    return TOL


# ------------------------------------------------- the robot and its trajectory
# Module-scoped: each test file gets its own (a test that changes one changes
# nothing in another file), built once per file.
@pytest.fixture(scope='module')
def model():
    """Return the reference robot, ``config/robot.yaml``."""
    return RobotModel.default()


@pytest.fixture(scope='module')
def traj():
    """Return the default trajectory, ``config/trajectory.yaml``, sampled at 1 ms."""
    return Trajectory.default(dt=0.001)


# ------------------------------------------------- tests of the loop's timing
# A test marked ``realtime`` judges how this shared machine runs a 1 kHz loop of
# separate processes: rates, latencies, stalls, what the transport loses. Its
# failure is run once more, as ``colcon test --retest-until-pass 2`` does
# (colcon passes it to pytest-rerunfailures as ``--reruns``); the summary names
# every rerun (``R``, ``-rR``), with the first failure's figures. A defect of the
# package fails both runs; a stall of the VM (a bare 1 kHz sleep loop here wakes
# late in 0.03-9 % of its periods, minute to minute) seldom hits both.
# REDPAR_REALTIME_RERUNS=0 runs each once (to hunt for what fails).
REALTIME_RERUNS = int(os.environ.get('REDPAR_REALTIME_RERUNS', '1'))


def pytest_configure(config):
    config.addinivalue_line(
        'markers', "realtime: judges the shared machine's 1 kHz loop (rates, latencies, "
        'stalls, transport losses); rerun once on failure (REDPAR_REALTIME_RERUNS)')


def pytest_collection_modifyitems(config, items):
    if REALTIME_RERUNS <= 0 or not config.pluginmanager.hasplugin('rerunfailures'):
        return
    for item in items:
        if item.get_closest_marker('realtime') and not item.get_closest_marker('flaky'):
            item.add_marker(pytest.mark.flaky(reruns=REALTIME_RERUNS, reruns_delay=2))


_RERUNS = []


def pytest_runtest_logreport(report):
    """Keep why a ``realtime`` test failed before its rerun (its figures)."""
    if report.outcome == 'rerun':
        crash = getattr(report.longrepr, 'reprcrash', None)
        _RERUNS.append((report.nodeid, crash.message if crash else str(report.longrepr)))


def pytest_terminal_summary(terminalreporter):
    if _RERUNS:
        terminalreporter.section("why the reruns ran (the first run's failure)")
        for nodeid, message in _RERUNS:
            terminalreporter.line(f"{nodeid}: {' '.join(message.split())[:2000]}")
