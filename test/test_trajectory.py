"""Tests of redpar_ros.trajectory: geometry, timing, sampling, windows, validation."""

import ast
import copy
import math
from pathlib import Path

import numpy as np
import pytest
from redpar_ros.trajectory import ReferenceWindow, Trajectory, TrajectoryError
import yaml

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / 'config' / 'trajectory.yaml'

# Tolerances, in one place.
FD_STEP = 1e-6          # finite-difference step [s]
FD_RTOL = 1e-5          # relative to the largest value of the derivative compared
EXACT = 1e-12           # for quantities that are exact up to rounding
SPEED_TOL = 1e-9        # [m/s]
V_DEFAULT = 0.2         # [m/s]


@pytest.fixture()
def desc():
    with open(CONFIG) as fh:
        return yaml.safe_load(fh)


def simple(**overrides):
    """Return the dict of a small relative path: line, CCW arc, CW arc, line."""
    d = {
        'start': {'position': [-0.05, 0.0], 'heading': 0.0},
        'speed': 0.2, 'ramp_time': 0.2,
        'psi': {'type': 'sine', 'amplitude': 0.05, 'cycles': 1.0},
        'segments': [
            {'type': 'line', 'length': 0.03},
            {'type': 'arc', 'radius': 0.03, 'angle': math.pi / 2},
            {'type': 'arc', 'radius': 0.03, 'angle': -math.pi / 2},
            {'type': 'line', 'length': 0.03},
        ],
    }
    d.update(overrides)
    return d


def path_speed(t):
    return np.linalg.norm(t.velocities[:, :2], axis=1)


# --------------------------------------------------------------------- derivatives
def test_derivatives_match_finite_differences_of_sample(traj):
    h = FD_STEP
    times = np.linspace(0.01, traj.duration - 0.01, 157)
    jt = traj.junction_times
    times = [t for t in times if np.min(np.abs(jt - t)) > 10 * h]
    vmax = np.abs(traj.velocities).max(axis=0)
    amax = np.abs(traj.accelerations).max(axis=0)
    for t in times:
        y0, yd0, ydd0 = traj.sample(t)
        yp, ydp, _ = traj.sample(t + h)
        ym, ydm, _ = traj.sample(t - h)
        np.testing.assert_allclose((yp - ym) / (2 * h), yd0, rtol=0,
                                   atol=FD_RTOL * vmax.max(), err_msg=f'ydot at t={t}')
        np.testing.assert_allclose((ydp - ydm) / (2 * h), ydd0, rtol=0,
                                   atol=FD_RTOL * amax.max(), err_msg=f'yddot at t={t}')


def test_path_parameter_derivatives_match_finite_differences(traj):
    h = FD_STEP
    t = np.linspace(0.0, traj.duration, 301)
    s, sd, sdd = traj.path_parameter(t)
    sp, sdp, _ = traj.path_parameter(t + h)
    sm, sdm, _ = traj.path_parameter(t - h)
    inside = (t > h) & (t < traj.duration - h)
    np.testing.assert_allclose(((sp - sm) / (2 * h))[inside], sd[inside], atol=1e-8)
    np.testing.assert_allclose(((sdp - sdm) / (2 * h))[inside], sdd[inside], atol=1e-6)


def test_sampled_arrays_equal_analytic_samples(traj):
    for k in [0, 1, 17, 800, 1799, 1800, traj.n_samples // 2, traj.n_samples - 1]:
        y, yd, ydd = traj.sample(k * traj.dt)
        np.testing.assert_allclose(traj.positions[k], y, atol=EXACT)
        np.testing.assert_allclose(traj.velocities[k], yd, atol=EXACT)
        np.testing.assert_allclose(traj.accelerations[k], ydd, atol=EXACT)
    np.testing.assert_allclose(traj.times, np.arange(traj.n_samples) * traj.dt, atol=EXACT)


def test_positions_follow_the_segments(traj):
    """Each segment starts where the previous one ends, with the same heading."""
    for a, b in zip(traj.segments[:-1], traj.segments[1:]):
        np.testing.assert_allclose(a.end, b.start, atol=EXACT)
        assert math.isclose(math.cos(a.end_heading - b.heading), 1.0, abs_tol=EXACT)
    for seg in traj.segments:
        if seg.kind == 'arc':   # every point of an arc is at its radius from the centre
            u = np.linspace(0.0, seg.length, 50)
            p, dp, ddp = seg.evaluate(u)
            normal = np.array([-math.sin(seg.heading), math.cos(seg.heading)])
            centre = np.asarray(seg.start) + normal / seg.curvature
            np.testing.assert_allclose(np.linalg.norm(p - centre, axis=1), seg.radius,
                                       atol=EXACT)
            np.testing.assert_allclose(np.linalg.norm(dp, axis=1), 1.0, atol=EXACT)
            np.testing.assert_allclose(np.linalg.norm(ddp, axis=1), 1.0 / seg.radius,
                                       rtol=EXACT)


# ------------------------------------------------------------------------ windows
def test_window_shape_and_rows(traj):
    w = traj.window(100, 10)
    assert isinstance(w, ReferenceWindow)
    assert w.t.shape == (11,)
    assert w.y.shape == w.ydot.shape == w.yddot.shape == (11, 3)
    np.testing.assert_allclose(w.t, (100 + np.arange(11)) * traj.dt, atol=EXACT)
    np.testing.assert_array_equal(w.y, traj.positions[100:111])
    np.testing.assert_array_equal(w.yddot, traj.accelerations[100:111])
    assert traj.window(5, 0).y.shape == (1, 3)


def test_window_is_a_read_only_slice(traj):
    w = traj.window(1000, 10)
    assert np.shares_memory(w.y, traj.positions)
    with pytest.raises(ValueError):
        w.y[0, 0] = 1.0


def test_window_tail_holds_the_final_pose_at_rest(traj):
    N, n = traj.n_samples, 10
    w = traj.window(N - 3, n)
    assert w.y.shape == (n + 1, 3)
    np.testing.assert_allclose(w.t, (N - 3 + np.arange(n + 1)) * traj.dt, atol=EXACT)
    np.testing.assert_array_equal(w.y[:3], traj.positions[N - 3:])
    for row in range(2, n + 1):
        np.testing.assert_array_equal(w.y[row], traj.final_pose)
        np.testing.assert_array_equal(w.ydot[row], np.zeros(3))
        np.testing.assert_array_equal(w.yddot[row], np.zeros(3))
    far = traj.window(N + 500, 4)
    np.testing.assert_array_equal(far.y, np.tile(traj.final_pose, (5, 1)))
    assert not far.ydot.any() and not far.yddot.any()
    with pytest.raises(ValueError, match='k >= 0'):
        traj.window(-1, 3)


def test_sample_outside_the_motion_holds_rest(traj):
    y, yd, ydd = traj.sample(-1.0)
    np.testing.assert_array_equal(y, traj.initial_pose)
    assert not yd.any() and not ydd.any()
    y, yd, ydd = traj.sample(traj.duration + 2.0)
    np.testing.assert_allclose(y, traj.final_pose, atol=EXACT)
    assert not yd.any() and not ydd.any()


# ------------------------------------------------------------------------ timing
def test_speed_is_constant_in_the_cruise_and_zero_at_the_ends(traj):
    v = path_speed(traj)
    t = traj.times
    cruise = (t >= traj.ramp_time) & (t <= traj.duration - traj.ramp_time)
    assert cruise.sum() > 0.5 * traj.n_samples
    assert traj.speed == V_DEFAULT
    np.testing.assert_allclose(v[cruise], V_DEFAULT, atol=SPEED_TOL)
    assert v[0] == 0.0 and v[-1] == 0.0
    assert not traj.velocities[0].any() and not traj.velocities[-1].any()
    assert not traj.accelerations[0].any() and not traj.accelerations[-1].any()
    assert traj.times[-1] >= traj.duration
    assert np.all(v <= V_DEFAULT + SPEED_TOL)


def test_ramp_is_c1_with_bounded_path_acceleration(traj):
    t = np.linspace(-0.1, traj.duration + 0.1, 20001)
    s, sd, sdd = traj.path_parameter(t)
    a_max = math.pi * traj.speed / (2 * traj.ramp_time)
    assert np.max(np.abs(sdd)) <= a_max * (1 + 1e-12)
    assert np.max(np.abs(sdd)) == pytest.approx(a_max, rel=1e-3)
    # speed and path acceleration are continuous: no step larger than slope * spacing
    step = t[1] - t[0]
    assert np.max(np.abs(np.diff(sd))) <= a_max * step * 1.001
    jerk = a_max * math.pi / traj.ramp_time
    assert np.max(np.abs(np.diff(sdd))) <= jerk * step * 1.001
    assert s[0] == 0.0 and s[-1] == pytest.approx(traj.length, abs=EXACT)
    assert np.all(np.diff(s) >= 0.0)


def test_duration_formula_and_sampling_period():
    d = simple()
    t = Trajectory.from_dict(d, dt=0.002)
    assert t.dt == 0.002
    assert t.duration == pytest.approx(t.length / 0.2 + 0.2)
    assert t.n_samples == math.ceil(t.duration / 0.002 - 1e-9) + 1
    d['sampling_period'] = 0.004
    assert Trajectory.from_dict(d).dt == 0.004
    assert Trajectory.from_dict(d, dt=0.001).dt == 0.001
    assert Trajectory.from_yaml(CONFIG, dt=0.002).dt == 0.002


def test_centripetal_acceleration_jumps_at_the_junctions(traj):
    """The paper's Fig. 6-7 jumps: |a| = V^2/r on arcs and 0 on lines in the cruise."""
    t, a = traj.times, np.linalg.norm(traj.accelerations[:, :2], axis=1)
    cruise = (t >= traj.ramp_time) & (t <= traj.duration - traj.ramp_time)
    for seg in traj.segments:
        on = cruise & (traj.segment_ids == seg.index)
        expected = 0.0 if seg.kind == 'line' else V_DEFAULT ** 2 / seg.radius
        np.testing.assert_allclose(a[on], expected, atol=1e-9)
    for tj, (a_seg, b_seg) in zip(traj.junction_times, zip(traj.segments, traj.segments[1:])):
        _, _, before = traj.sample(tj - 1e-9)
        _, _, after = traj.sample(tj + 1e-9)
        jump = np.linalg.norm(after[:2] - before[:2])
        v2 = traj.path_parameter(tj)[1] ** 2
        assert jump == pytest.approx(v2 * abs(b_seg.curvature - a_seg.curvature), rel=1e-4)


# ------------------------------------------------------------- the default path
def test_default_has_the_required_segments_and_junctions(traj):
    kinds = [s.kind for s in traj.segments]
    assert kinds.count('line') >= 2 and kinds.count('arc') >= 2
    junctions = set()
    for a, b in zip(traj.segments, traj.segments[1:]):
        if a.kind == 'arc' and b.kind == 'arc':
            junctions.add('arc-arc reversing' if a.curvature * b.curvature < 0 else 'arc-arc')
        else:
            junctions.add(f'{a.kind}-{b.kind}')
    assert {'line-arc', 'arc-line', 'arc-arc reversing'} <= junctions
    assert min(s.radius for s in traj.segments) >= 0.03


def test_default_duration_and_working_region(traj):
    assert 3.0 <= traj.duration <= 6.0
    radius = np.hypot(traj.positions[:, 0], traj.positions[:, 1])
    assert radius.max() <= 0.09
    psi = traj.positions[:, 2]
    assert np.abs(psi).max() <= 0.1
    assert psi.max() - psi.min() >= 2 * 0.05        # amplitude >= 0.05 rad
    traj.validate()                                 # robot.yaml's working region


def test_psi_rests_with_the_path(traj):
    assert traj.velocities[0, 2] == 0.0 and traj.velocities[-1, 2] == 0.0
    s = traj.path_parameter(traj.times)[0]
    np.testing.assert_allclose(traj.positions[:, 2], 0.08 * np.sin(2 * np.pi * s / traj.length),
                               atol=EXACT)


def test_default_passes_the_real_model(traj):
    model_mod = pytest.importorskip('redpar_ros.model')
    model = model_mod.RobotModel.default()
    traj.validate(model)


def test_working_region_of_the_real_model_is_used():
    model_mod = pytest.importorskip('redpar_ros.model')
    with open(ROOT / 'config' / 'robot.yaml') as fh:
        robot = yaml.safe_load(fh)
    robot['working_region']['max_radius'] = 0.05
    small = model_mod.RobotModel.from_dict(robot)
    with pytest.raises(TrajectoryError, match=r'segment 0 \(line\) at t = 0.0000 s: \|E\| = '
                                              r'0.0816\d* m leaves the working region \|E\| <= '
                                              r'0.05 m'):
        Trajectory.default().validate(small)


def test_too_fast_path_exceeds_the_real_torque_limit(desc):
    model_mod = pytest.importorskip('redpar_ros.model')
    model = model_mod.RobotModel.default()
    desc.update(speed=2.0, ramp_time=0.05)
    fast = Trajectory.from_dict(desc)
    with pytest.raises(TrajectoryError,
                       match=r'segment \d \((line|arc)\) at t = [\d.]+ s: drive_\d needs '
                             r'-?[\d.]+ N m, more than its torque limit 20 N m'):
        fast.validate(model)


# ------------------------------------------------------------ absolute segments
def test_absolute_segments_equal_the_relative_form():
    rel = Trajectory.from_dict(simple())
    seg = rel.segments
    d = simple(segments=[
        {'type': 'line', 'to': list(seg[0].end)},
        {'type': 'arc', 'center': [-0.02, 0.03], 'angle': math.pi / 2},
        {'type': 'arc', 'center': [0.04, 0.03], 'angle_deg': -90.0, 'from': list(seg[2].start)},
        {'type': 'line', 'length': 0.03},
    ])
    d['start'] = {'position': [-0.05, 0.0]}         # heading from the first line
    ab = Trajectory.from_dict(d)
    np.testing.assert_allclose(ab.positions, rel.positions, atol=1e-12)
    np.testing.assert_allclose(ab.accelerations, rel.accelerations, atol=1e-9)


def test_non_tangent_line_is_rejected_naming_the_segment():
    d = simple()
    d['segments'][3] = {'type': 'line', 'to': [0.1, 0.1]}
    with pytest.raises(TrajectoryError, match=r'segment 3 \(line\): heading jumps by '
                                              r'-?[\d.]+ rad at its start'):
        Trajectory.from_dict(d)


def test_non_tangent_arc_is_rejected_naming_the_segment():
    d = simple()
    d['segments'][1] = {'type': 'arc', 'center': [-0.02, -0.03], 'angle': 1.0}
    with pytest.raises(TrajectoryError, match=r'segment 1 \(arc\): heading jumps by'):
        Trajectory.from_dict(d)


def test_tangent_tolerance_is_applied():
    d = simple()
    d['segments'][0] = {'type': 'line', 'to': [-0.02, 0.0005]}   # 0.0167 rad off heading 0
    with pytest.raises(TrajectoryError, match=r'segment 0 \(line\): heading jumps'):
        Trajectory.from_dict(d)
    d['tangent_tolerance'] = 0.02
    d['segments'][1]['radius'] = 0.03
    Trajectory.from_dict(d)


def test_gap_at_a_from_point_is_rejected():
    d = simple()
    d['segments'][2]['from'] = [0.5, 0.5]
    with pytest.raises(TrajectoryError, match=r"segment 2 \(arc\): 'from' .* away from the "
                                              r'end of segment 1'):
        Trajectory.from_dict(d)


# ------------------------------------------------------------------ validation
def test_path_leaving_the_radius_is_rejected_naming_the_segment():
    d = simple()
    d['segments'][3] = {'type': 'line', 'length': 0.2}
    t = Trajectory.from_dict(d)
    with pytest.raises(TrajectoryError, match=r'segment 3 \(line\) at t = [\d.]+ s: \|E\| = '
                                              r'[\d.]+ m leaves the working region'):
        t.validate()
    with pytest.raises(TrajectoryError, match=r'segment 3 \(line\)'):
        t.validate(working_region={'max_radius': 0.10, 'max_abs_psi': 0.2})


def test_psi_leaving_the_region_is_rejected():
    t = Trajectory.from_dict(simple(psi={'type': 'sine', 'amplitude': 0.3, 'cycles': 0.5}))
    with pytest.raises(TrajectoryError, match=r'segment \d \((line|arc)\) at t = [\d.]+ s: '
                                              r'psi = [\d.]+ rad leaves the working region'):
        t.validate()


def test_region_is_taken_from_the_model():
    t = Trajectory.from_dict(simple())
    t.validate(working_region={'max_radius': 0.10, 'max_abs_psi': 0.2})
    small = FakeModel(limit=1e3)
    small.working_region = {'max_radius': 0.03, 'max_abs_psi': 0.2}
    with pytest.raises(TrajectoryError, match=r'segment 0 \(line\) at t = 0.0000 s'):
        t.validate(small)


class FakeModel:
    """A point mass 2 kg with inertia 0.01 kg m^2 and four drives sharing the load."""

    drive_names = ('drive_1', 'drive_2', 'drive_3', 'drive_4')

    def __init__(self, limit):
        self.torque_limit = np.full(4, float(limit))
        self.working_region = {'max_radius': 0.10, 'max_abs_psi': 0.20}
        self.calls = 0

    def inverse_dynamics(self, pose, vel, acc):
        self.calls += 1
        fx, fy, tau = 2.0 * acc[0], 2.0 * acc[1], 0.01 * acc[2]
        return np.array([fx + tau, fy + tau, -fx + tau, -fy + tau])


def test_torque_limit_violation_is_detected_with_a_fake_model():
    t = Trajectory.from_dict(simple())
    ok = FakeModel(limit=100.0)
    t.validate(ok)
    assert ok.calls == t.n_samples
    # largest |2 a| is 2 V^2 / r = 2.67 on the arcs and pi V / (2 T_r) * 2 = 3.14 in the ramps
    with pytest.raises(TrajectoryError, match=r'segment \d \((line|arc)\) at t = [\d.]+ s: '
                                              r'drive_\d needs -?[\d.]+ N m, more than its '
                                              r'torque limit 2 N m'):
        t.validate(FakeModel(limit=2.0))


def test_torque_error_names_the_arc_where_the_centripetal_load_is_too_high():
    # the ramps need at most 2 * pi * 0.2 / (2 * 0.4) = 1.57 N m, the arcs 2 * 0.2^2 / 0.03 = 2.67
    t = Trajectory.from_dict(simple(ramp_time=0.4))
    assert t.max_path_acceleration * 2.0 < 2.6
    with pytest.raises(TrajectoryError, match=r'segment 1 \(arc\) at t = [\d.]+ s: drive_\d'):
        t.validate(FakeModel(limit=2.6))


def test_negative_torque_beyond_the_limit_is_detected():
    class Pushing(FakeModel):
        drive_names = None                          # falls back to drive_1 .. drive_4

        def inverse_dynamics(self, pose, vel, acc):
            return np.array([1.0, -1.0, -5.0, 0.0])

    with pytest.raises(TrajectoryError, match=r'segment 0 \(line\) at t = 0.0000 s: drive_3 '
                                              r'needs -5 N m, more than its torque limit 4'):
        Trajectory.from_dict(simple()).validate(Pushing(limit=4.0))


def test_infeasible_pose_from_the_model_names_the_segment():
    class Singular(FakeModel):
        def inverse_dynamics(self, pose, vel, acc):
            if pose[0] > 0.0:
                raise ValueError('leg 2 cannot reach')
            return super().inverse_dynamics(pose, vel, acc)

    with pytest.raises(TrajectoryError, match=r'segment \d \(arc\) at t = .*not feasible: '
                                              r'leg 2 cannot reach'):
        Trajectory.from_dict(simple()).validate(Singular(limit=100.0))


# ------------------------------------------------------------------- bad input
@pytest.mark.parametrize('change, match', [
    (lambda d: d['segments'].append({'type': 'spline', 'length': 1}),
     r"segment 4: unknown segment type 'spline'"),
    (lambda d: d['segments'][1].update(radius=-0.03), r'segment 1 \(arc\): radius: expected a '
                                                      r'positive number, got -0.03'),
    (lambda d: d['segments'][0].update(length=0.0), r'segment 0 \(line\): length: expected a '
                                                    r'positive number'),
    (lambda d: d['segments'][1].pop('radius'), r'segment 1 \(arc\): give exactly one of '
                                               r"'radius' or 'center'"),
    (lambda d: d['segments'][2].pop('angle'), r"segment 2 \(arc\): missing key 'angle'"),
    (lambda d: d['segments'][2].update(angle=0.0), r'segment 2 \(arc\): angle must be non-zero'),
    (lambda d: d['segments'][1].update(radius=float('nan')), r'segment 1 \(arc\): radius: '
                                                             r'expected a finite number'),
    (lambda d: d['segments'][0].update(lenght=0.1), r'segment 0 \(line\): unknown key\(s\) '
                                                    r"'lenght'"),
    (lambda d: d['segments'][0].update(to=[0.0, 0.0]), r'segment 0 \(line\): give exactly one'),
    (lambda d: d.pop('segments'), r"trajectory: missing key 'segments'"),
    (lambda d: d.update(segments=[]), r'segments: expected a non-empty list'),
    (lambda d: d['start'].pop('heading'), r"start: missing key 'heading'"),
    (lambda d: d['start'].pop('position'), r"start: missing key 'position'"),
    (lambda d: d['start'].update(position=[0.0]), r'start.position: expected a point'),
    (lambda d: d['start'].update(heading_deg=10.0), r"start: give only one of 'heading' or "
                                                    r"'heading_deg'"),
    (lambda d: d.update(speed=float('inf')), r'speed: expected a finite number'),
    (lambda d: d.update(speed='fast'), r"speed: expected a number, got 'fast'"),
    (lambda d: d.update(ramp_time=-1.0), r'ramp_time: expected a positive number'),
    (lambda d: d.update(ramp_time=10.0), r'ramp_time: the two ramps need'),
    (lambda d: d.update(spead=0.3), r"trajectory: unknown key\(s\) 'spead'"),
    (lambda d: d.update(psi={'type': 'square'}), r"psi: unknown type 'square'"),
    (lambda d: d.update(psi={'type': 'sine'}), r"psi \(sine\): missing key 'amplitude'"),
    (lambda d: d.update(sampling_period=0.0), r'sampling_period: expected a positive number'),
    (lambda d: d.update(tangent_tolerance='1e-3'), r'tangent_tolerance: expected a number, got '
                                                   r"the string '1e-3' \(write exponents"),
])
def test_bad_descriptions_are_rejected(change, match):
    d = copy.deepcopy(simple())
    change(d)
    with pytest.raises(TrajectoryError, match=match):
        Trajectory.from_dict(d)


def test_bad_yaml_files_are_rejected(tmp_path):
    bad = tmp_path / 'bad.yaml'
    bad.write_text('segments: [ {type: line, length: .nan} ]\nstart: {position: [0, 0], '
                   'heading: 0}\n')
    with pytest.raises(TrajectoryError, match=r'bad.yaml: segment 0 \(line\): length: '
                                              r'expected a finite number'):
        Trajectory.from_yaml(bad)
    bad.write_text('segments: [ {type: line, length: 0.1\n')
    with pytest.raises(TrajectoryError, match=r'bad.yaml: not valid YAML'):
        Trajectory.from_yaml(bad)
    bad.write_text('- 1\n- 2\n')
    with pytest.raises(TrajectoryError, match=r'expected a mapping, got list'):
        Trajectory.from_yaml(bad)
    with pytest.raises(ValueError):                 # TrajectoryError is a ValueError
        Trajectory.from_dict({'segments': 'line'})
    with pytest.raises(TrajectoryError, match=r'dt: expected a positive number'):
        Trajectory.from_dict(simple(), dt=-0.001)


def test_a_file_that_is_not_utf8_is_named(tmp_path):
    bad = tmp_path / 'bad.yaml'
    bad.write_bytes(b'\xff\xfe\x00\x01garbage')
    with pytest.raises(TrajectoryError, match=r'bad\.yaml: not UTF-8 text \(.*byte 0xff'):
        Trajectory.from_yaml(bad)
    bad.write_text('start: 2020-13-45\n')              # (yaml's own ValueError: a bad date)
    with pytest.raises(TrajectoryError, match=r'bad\.yaml: not valid YAML: month must be'):
        Trajectory.from_yaml(bad)


# ------------------------------------------------------------------ module rules
def test_module_imports_no_ros():
    src = (ROOT / 'redpar_ros' / 'trajectory.py').read_text()
    names = set()
    for node in ast.walk(ast.parse(src)):
        if isinstance(node, ast.Import):
            names.update(a.name.split('.')[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module.split('.')[0])
    assert not names & {'rclpy', 'std_msgs', 'sensor_msgs', 'trajectory_msgs',
                        'geometry_msgs', 'builtin_interfaces'}


def test_degrees_and_radians_agree():
    a = Trajectory.from_dict(simple())
    d = simple()
    d['start'] = {'position': [-0.05, 0.0], 'heading_deg': 0.0}
    d['segments'][1] = {'type': 'arc', 'radius': 0.03, 'angle_deg': 90.0}
    np.testing.assert_allclose(Trajectory.from_dict(d).positions, a.positions, atol=EXACT)
