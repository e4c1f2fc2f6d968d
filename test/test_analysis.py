"""
Tests of redpar_ros.analysis (``redpar-analyze``).

The recordings are made here from offline runs (``redpar_ros.sim.run``) with the
recording core, stamped the way the ROS nodes stamp them (every topic at the
sample time t_k; the joint state at t_k carries the torque applied over
[t_{k-1}, t_k)), so the figures of merit must equal redpar-sim's. When
``redpar_ros.simrecord`` exists, the ``run.mcap`` that ``redpar-sim --out``
writes itself is checked against its ``metrics.json`` too.
"""

from __future__ import annotations

import json
from pathlib import Path
import shutil
import struct

import numpy as np
from PIL import Image
import pytest
from redpar_ros import analysis
from redpar_ros import recording as R
from redpar_ros.metrics import METRIC_KEYS
from redpar_ros.sim import run, SimConfig

JS = R.TOPIC_TYPES[R.TOPIC_JOINT_STATES]
JT = R.TOPIC_TYPES[R.TOPIC_REFERENCE]
DIAG = R.TOPIC_TYPES[R.TOPIC_DIAGNOSTICS]
MS = 1_000_000
EXACT = 1e-12          # relative tolerance of figures computed from the same samples
PNG_MAGIC = b'\x89PNG\r\n\x1a\n'
RUN_CONFIGS = {        # the runs of the multi-run analysis
    'idc': SimConfig(strategy='idc'),
    'smc': SimConfig(strategy='smc'),
    'idc_ab': SimConfig(strategy='idc', redundancy='anti_backlash', preload=1.0),
}


def record_result(result, path: Path, *, effort_lag: int = 1, diagnostics_every: int = 0):
    """
    Write the offline run ``result`` (a SimResult) to ``path`` as the ROS nodes publish it.

    Returns ``path``.

    Every topic is stamped t_k = k dt. ``effort_lag=1`` (the plant node's and
    simrecord's convention): the joint state at t_k carries the torque applied over
    [t_{k-1}, t_k) (zero at k = 0); ``effort_lag=0``: the one applied over
    [t_k, t_{k+1}). ``diagnostics_every=N`` publishes the controller's compute
    times on /diagnostics every N steps, as a list of per-step values [us].
    """
    cfg = result.config
    dt_ns = int(round(result.dt * 1e9))
    order = [3, 0, 2, 1]  # joint names out of order: the reader matches them by name
    names = [R.DRIVE_NAMES[i] for i in order]
    with R.McapRecorder(path) as rec:
        ids = {t: rec.add_channel(t, R.TOPIC_TYPES[t]) for t in R.RUN_TOPICS}
        rec.add_metadata(R.METADATA_NAME, {'strategy': cfg.strategy,
                                           'redundancy': cfg.redundancy,
                                           'preload': cfg.preload})

        def put(topic, msg, t_ns):
            rec.write(ids[topic], R.encode(R.TOPIC_TYPES[topic], msg), t_ns)

        prev = np.zeros(4)
        for k in range(len(result.t)):
            t_ns = k * dt_ns
            put(R.TOPIC_REFERENCE, R.reference_msg(t_ns, result.ref[k], result.ref_vel[k],
                                                   result.ref_acc[k]), t_ns)
            put(R.TOPIC_PLATFORM_STATE, R.joint_state_msg(
                t_ns, R.COORDINATE_NAMES, result.pose[k], result.velocity[k]), t_ns)
            put(R.TOPIC_COMMAND, R.joint_state_msg(t_ns, R.DRIVE_NAMES,
                                                   effort=result.command[k]), t_ns)
            eff = prev if effort_lag else result.applied[k]
            put(R.TOPIC_JOINT_STATES, R.joint_state_msg(
                t_ns, names, result.q[k][order], result.qdot[k][order], eff[order]), t_ns)
            prev = result.applied[k]
        if diagnostics_every:
            ch = rec.add_channel(R.TOPIC_DIAGNOSTICS, DIAG)
            us = result.step_time * 1e6
            for k0 in range(0, len(us), diagnostics_every):
                chunk = us[k0:k0 + diagnostics_every]
                t_ns = (k0 + len(chunk)) * dt_ns
                msg = {'header': {'stamp': R.time_msg(t_ns)}, 'status': [{
                    'level': 0, 'name': 'redpar: controller', 'message': 'ok',
                    'values': [{'key': 'step_time_us',
                                'value': ','.join(repr(float(v)) for v in chunk)}]}]}
                rec.write(ch, R.encode(DIAG, msg), t_ns)
    return path


def assert_metrics_equal(got: dict, want: dict, skip=('step_time_us',)):
    for key in METRIC_KEYS:
        if key in skip:
            continue
        g, w = got[key], want[key]
        if isinstance(w, float):
            assert g == pytest.approx(w, rel=EXACT, abs=1e-300), key
        elif isinstance(w, list) and w and isinstance(w[0], float):
            np.testing.assert_allclose(g, w, rtol=EXACT, atol=0, err_msg=key)
        else:
            assert g == w, key


def assert_png(path: Path, min_bytes: int = 20_000):
    assert path.is_file(), path
    assert path.read_bytes()[:8] == PNG_MAGIC, path
    assert path.stat().st_size > min_bytes, (path, path.stat().st_size)
    with Image.open(path) as im:
        im.verify()
    with Image.open(path) as im:
        assert im.format == 'PNG'
        w, h = im.size
        assert w >= 800 and h >= 500, (path, im.size)
        # Not blank: a figure has many colours.
        assert len(im.convert('RGB').getcolors(maxcolors=1 << 20) or ()) > 20, path


# --------------------------------------------------------------------------------------
# Fixtures: the recordings (one run each, module scope)
# --------------------------------------------------------------------------------------


@pytest.fixture(scope='module')
def sim_results():
    """Return name -> SimResult of RUN_CONFIGS (computed once)."""
    return {name: run(cfg) for name, cfg in RUN_CONFIGS.items()}


@pytest.fixture(scope='module')
def recorded(sim_results, tmp_path_factory):
    """Return name -> (SimResult, path of its recording ``<name>/run.mcap``)."""
    root = tmp_path_factory.mktemp('runs')
    out = {}
    for name, result in sim_results.items():
        path = root / name / 'run.mcap'
        path.parent.mkdir()
        kw = {'diagnostics_every': 250} if name == 'smc' else {}
        out[name] = (result, record_result(result, path, **kw))
    return out


@pytest.fixture(scope='module')
def multi(recorded, tmp_path_factory):
    """analyze() of all recordings into one folder."""
    out = tmp_path_factory.mktemp('analysis')
    paths = [recorded[n][1] for n in RUN_CONFIGS]
    return analysis.analyze(paths, out), out


# --------------------------------------------------------------------------------------
# Metrics
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize('name', list(RUN_CONFIGS))
def test_metrics_equal_those_of_the_offline_run(recorded, name):
    result, path = recorded[name]
    run_ = analysis.load_run(path)
    assert run_.effort_lag == 1 and run_.notes == []
    assert run_.metrics['steps'] == len(result.t)
    assert_metrics_equal(run_.metrics, result.metrics)
    np.testing.assert_array_equal(run_.torque, result.applied)
    np.testing.assert_array_equal(run_.pose, result.pose)


def test_one_file_writes_the_single_object_of_redpar_sim(recorded, tmp_path, capsys):
    result, path = recorded['idc']
    assert analysis.main([str(path), '--out', str(tmp_path)]) == 0
    data = json.loads((tmp_path / 'metrics.json').read_text())
    assert list(data) == list(METRIC_KEYS)
    assert_metrics_equal(data, result.metrics)
    assert data['step_time_us'] == {'median': None, 'p99': None}
    out = capsys.readouterr()
    assert 'metrics.json' in out.out and out.err == ''
    # No anti-backlash run: no Fig. 9; one strategy: aberrations_<strategy>.png.
    assert {p.name for p in tmp_path.glob('*.png')} == {
        'desired_path.png', 'kinematics.png', 'torques.png', 'u4_zoom.png',
        'aberrations_idc.png'}
    assert (tmp_path / 'comparison.md').is_file()


def test_several_files_write_an_object_keyed_by_run_name(multi, recorded):
    res, out = multi
    data = json.loads((out / 'metrics.json').read_text())
    assert list(data) == list(RUN_CONFIGS)      # folder names: the files are all run.mcap
    for name, (result, _path) in recorded.items():
        assert_metrics_equal(data[name], result.metrics)
    assert res['metrics'] == data


def test_step_time_is_taken_from_diagnostics(recorded):
    result, path = recorded['smc']
    m = analysis.load_run(path).metrics
    st = result.step_time * 1e6
    assert m['step_time_us']['median'] == pytest.approx(np.median(st), rel=1e-12)
    assert m['step_time_us']['p99'] == pytest.approx(np.percentile(st, 99), rel=1e-12)
    # Same as redpar-sim's own figure, then.
    assert m['step_time_us'] == pytest.approx(result.metrics['step_time_us'], rel=1e-12)


def test_effort_stamped_with_the_period_it_is_applied_over(recorded, tmp_path):
    result = recorded['idc'][0]
    path = record_result(result, tmp_path / 'lag0.mcap', effort_lag=0)
    r = analysis.load_run(path)
    assert r.effort_lag == 0 and r.notes == []
    assert_metrics_equal(r.metrics, result.metrics)
    np.testing.assert_array_equal(r.torque, result.applied)


def test_redpar_sim_recording_gives_its_metrics(tmp_path):
    """
    Check that redpar-sim's recording gives the same figures as its metrics.json.

    redpar-sim --out DIR writes DIR/run.mcap (redpar_ros.simrecord) and
    DIR/metrics.json: the recording must give the same figures.
    """
    pytest.importorskip('redpar_ros.simrecord')
    from redpar_ros.sim import main as sim_main

    assert sim_main(['--strategy', 'idc', '--redundancy', 'anti_backlash',
                     '--out', str(tmp_path)]) == 0
    want = json.loads((tmp_path / 'metrics.json').read_text())
    r = analysis.load_run(tmp_path / 'run.mcap')
    assert r.notes == []
    assert (r.strategy, r.redundancy, r.preload) == ('idc', 'anti_backlash', 1.0)
    skip = ('step_time_us',) if r.metrics['step_time_us']['median'] is None else ()
    assert_metrics_equal(r.metrics, want, skip=skip)


def write_synthetic(path: Path, n: int = 50, *, t0_ns: int = 1_700_000_000 * 10**9,
                    skip_effort_at=(), diagnostics=None, metadata=True, parameter_events=(),
                    nan_at=None):
    """
    Write a short hand-made recording with epoch stamps to ``path``.

    The platform lags a straight reference by 1 um in x; torques u_i = i + k / n
    (joint states at t_k carry the torque from t_k on). ``nan_at=(topic, k)`` writes
    a NaN in the first value of that topic's message ``k`` (the reference's
    position, the platform's pose, the command's or the joint state's effort).
    Returns the arrays written.
    """
    k = np.arange(n)
    ref = np.stack([1e-3 * k, np.zeros(n), np.zeros(n)], 1)
    pose = ref - np.array([1e-6, 0.0, 0.0])
    u = np.arange(1, 5)[None, :] + (k / n)[:, None]
    with R.McapRecorder(path) as rec:
        ids = {t: rec.add_channel(t, R.TOPIC_TYPES[t]) for t in R.RUN_TOPICS}
        if metadata:
            rec.add_metadata(R.METADATA_NAME, {'strategy': 'idc', 'redundancy': 'min_energy'})

        def put(topic, msg, t):
            rec.write(ids[topic], R.encode(R.TOPIC_TYPES[topic], msg), t)

        def value(topic, i, row):
            if nan_at != (topic, i):
                return row
            row = np.array(row, float)
            row[0] = np.nan
            return row

        for i in k:
            t = t0_ns + int(i) * MS
            put(R.TOPIC_REFERENCE, R.reference_msg(t, value(R.TOPIC_REFERENCE, i, ref[i]),
                                                   [1.0, 0, 0], [0, 0, 0]), t)
            put(R.TOPIC_PLATFORM_STATE, R.joint_state_msg(
                t, R.COORDINATE_NAMES, value(R.TOPIC_PLATFORM_STATE, i, pose[i]),
                [1.0, 0, 0]), t)
            put(R.TOPIC_COMMAND, R.joint_state_msg(
                t, R.DRIVE_NAMES, effort=value(R.TOPIC_COMMAND, i, u[i])), t)
            if i not in skip_effort_at:
                put(R.TOPIC_JOINT_STATES, R.joint_state_msg(
                    t, R.DRIVE_NAMES, np.zeros(4), np.zeros(4),
                    value(R.TOPIC_JOINT_STATES, i, u[i])), t)
        if diagnostics:
            ch = rec.add_channel(R.TOPIC_DIAGNOSTICS, DIAG)
            for j, values in enumerate(diagnostics):
                t = t0_ns + j * 10 * MS
                msg = {'header': {'stamp': R.time_msg(t)}, 'status': [{
                    'name': 'redpar: controller',
                    'values': [{'key': key, 'value': v} for key, v in values.items()]}]}
                rec.write(ch, R.encode(DIAG, msg), t)
        if parameter_events:
            pe = R.TOPIC_TYPES[R.TOPIC_PARAMETER_EVENTS]
            ch = rec.add_channel(R.TOPIC_PARAMETER_EVENTS, pe)
            for j, (node, kind, params) in enumerate(parameter_events):
                t = t0_ns + j * 10 * MS
                msg = {'stamp': R.time_msg(t), 'node': node, kind: [
                    {'name': name, 'value': ({'type': 4, 'string_value': v}
                                             if isinstance(v, str) else
                                             {'type': 3, 'double_value': float(v)})}
                    for name, v in params.items()]}
                rec.write(ch, R.encode(pe, msg), t)
    return ref, pose, u


def test_a_recorder_file_is_described_by_the_controllers_parameters(tmp_path):
    """
    Check that a recording without ``redpar`` metadata takes the controller's parameters.

    No ``redpar`` metadata (the recorder node writes none): strategy,
    redundancy and preload come from the controller's /parameter_events and
    its /diagnostics, switches in order; other nodes' parameters are ignored.
    """
    path = tmp_path / 'recorder.mcap'
    write_synthetic(path, metadata=False, diagnostics=[
        {'strategy': 'idc', 'compute median [ms]': '0.25'},
        {'strategy': 'smc', 'compute median [ms]': '0.125'}], parameter_events=[
        ('/controller', 'new_parameters', {'strategy': 'idc', 'redundancy': 'min_energy',
                                           'preload': 1.0}),
        ('/plant_simulator', 'new_parameters', {'redundancy': 'nonsense'}),
        ('/controller', 'changed_parameters', {'redundancy': 'anti_backlash',
                                               'preload': 2.5})])
    r = analysis.load_run(path)
    assert (r.strategy, r.redundancy, r.preload) == ('idc->smc', 'anti_backlash', 2.5)
    assert r.metrics['strategy'] == 'idc->smc'
    assert r.metrics['step_time_us']['median'] == pytest.approx(125.0)  # the node's own key
    plain = tmp_path / 'plain.mcap'
    write_synthetic(plain, metadata=False)
    r = analysis.load_run(plain)
    assert (r.strategy, r.redundancy, r.preload) == ('', '', None)
    # only the diagnostics of the controller node (as it publishes them now)
    diag = tmp_path / 'diag.mcap'
    write_synthetic(diag, metadata=False, diagnostics=[
        {'strategy': 'gpc', 'redundancy': 'anti_backlash', 'preload [N m]': '1.5',
         'compute median [ms]': '0.2'}])
    r = analysis.load_run(diag)
    assert (r.strategy, r.redundancy, r.preload) == ('gpc', 'anti_backlash', 1.5)


def test_synthetic_recording_with_epoch_stamps(tmp_path):
    path = tmp_path / 'synthetic.mcap'
    ref, pose, u = write_synthetic(path, skip_effort_at=(7,), diagnostics=[
        {'step_time_median_us': '100', 'step_time_p99_us': '300'},
        {'step_time_median_ms': '0.125', 'step_time_p99_ms': '0.5', 'other': 'x'}])
    r = analysis.load_run(path)
    assert r.effort_lag == 0
    assert r.t[0] == 0.0 and r.t[-1] == pytest.approx(0.049, abs=1e-12)
    assert r.dt == 1e-3
    np.testing.assert_array_equal(r.torque, u)   # sample 7: its (unsaturated) command
    assert any('saturated command' in note for note in r.notes)
    m = r.metrics
    assert m['rms_position_error_m'] == pytest.approx(1e-6, rel=1e-9)
    assert m['torque_sign_changes'] == [0, 0, 0, 0]
    assert m['torque_effort'] == pytest.approx(np.sum(u ** 2) * 1e-3, rel=EXACT)
    # Only summaries published: the last ones.
    assert m['step_time_us'] == pytest.approx({'median': 125.0, 'p99': 500.0})
    assert len(r.junction_times) == 0              # a straight line
    # Figures of a short run (nothing in the u4 zoom window) are still written.
    figs = analysis.figures([r], tmp_path / 'figs')
    assert len(figs) == 5 and all(p.stat().st_size > 10_000 for p in figs.values())


def test_junctions_found_where_the_trajectory_has_them(recorded):
    from redpar_ros.trajectory import Trajectory

    result, path = recorded['idc']
    r = analysis.load_run(path)
    want = Trajectory.default(dt=result.dt).junction_times
    assert len(r.junction_times) == len(want)
    np.testing.assert_allclose(r.junction_times, want, atol=1.5 * result.dt)


def test_run_names_are_unique():
    assert analysis.run_names(['a/x.mcap', 'b/y.mcap']) == ['x', 'y']
    assert analysis.run_names(['a/run.mcap', 'b/run.mcap']) == ['a', 'b']
    assert analysis.run_names(['a/run.mcap', 'a/run.mcap']) == ['run', 'run#2']


# --------------------------------------------------------------------------------------
# Figures and comparison table
# --------------------------------------------------------------------------------------


def test_all_figures_are_written_as_png(multi):
    res, out = multi
    expected = {'desired_path.png', 'kinematics.png', 'torques.png', 'u4_zoom.png',
                'anti_backlash_torques.png', 'aberrations_smc.png',
                'aberrations_idc_min_energy.png', 'aberrations_idc_anti_backlash.png'}
    assert set(res['figures']) == expected
    for name in expected:
        assert_png(out / name)


def test_u4_zoom_has_one_line_per_run(multi):
    res, _ = multi
    runs = list(res['runs'].values())
    fig = analysis.plot_u4_zoom(runs)
    ax = fig.axes[0]
    lines = [ln for ln in ax.get_lines() if not ln.get_label().startswith('_')
             and ln.get_label() != 'segment junction']
    assert len(lines) == len(runs)
    assert sorted(ln.get_label() for ln in lines) == sorted(r.label for r in runs)
    assert {'IDC (min. energy)', 'SMC (min. energy)', 'IDC (anti-backlash)'} == {
        ln.get_label() for ln in lines}
    for ln in lines:
        x = np.asarray(ln.get_xdata())
        assert len(x) > 200 and x.min() >= 2.0 - 1e-9 and x.max() <= 2.25 + 1e-9
    assert ax.get_xlim() == pytest.approx(analysis.U4_ZOOM_WINDOW_S)


def test_anti_backlash_figure_shades_the_preload_band(multi):
    res, _ = multi
    ab = [r for r in res['runs'].values() if r.redundancy == 'anti_backlash']
    fig = analysis.plot_anti_backlash_torques(ab)
    for ax in fig.axes:
        labels = [p.get_label() for p in ax.patches]
        assert any('preload = 1 N m' in lab for lab in labels)
    # The anti-backlash torques keep out of the band.
    assert np.min(np.abs(ab[0].torque)) >= 1.0 - 1e-9


def test_comparison_has_a_row_per_run(multi):
    res, out = multi
    text = (out / 'comparison.md').read_text()
    rows = [ln for ln in text.splitlines() if ln.startswith('| ')]
    header, body = rows[0], rows[1:]
    assert '[µm]' in header and '[N m]' in header and '[µs]' in header
    assert len(body) == len(RUN_CONFIGS)
    for name, row in zip(RUN_CONFIGS, body):
        assert row.startswith(f'| {name} |')
        m = res['metrics'][name]
        assert f"{m['rms_position_error_m'] * 1e6:.4g}" in row
    ncols = header.count(' | ') + 1
    assert all(row.count(' | ') + 1 == ncols for row in body)


# --------------------------------------------------------------------------------------
# Errors: exit code 2, one line on stderr, no traceback
# --------------------------------------------------------------------------------------


def _fails(capsys, argv, match):
    code = analysis.main(argv)
    err = capsys.readouterr().err
    assert code == 2
    assert 'Traceback' not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith('redpar-analyze: error: ')
    assert match in lines[0], lines[0]
    return lines[0]


def test_text_file_is_rejected(tmp_path, capsys):
    p = tmp_path / 'notes.mcap'
    p.write_text('this is not a recording\n')
    _fails(capsys, [str(p), '--out', str(tmp_path / 'o')], 'not an MCAP file')
    assert not (tmp_path / 'o' / 'metrics.json').exists()


def test_truncated_file_is_rejected(recorded, tmp_path, capsys):
    src = recorded['idc'][1]
    data = src.read_bytes()
    p = tmp_path / 'half.mcap'
    p.write_bytes(data[: len(data) // 2])
    line = _fails(capsys, [str(p), '--out', str(tmp_path / 'o')], 'truncated')
    assert 'redpar-replay --recover IN OUT' in line  # the command that salvages it


def test_a_directory_is_rejected_as_one(tmp_path, capsys):
    folder = tmp_path / 'runs'
    folder.mkdir()
    _fails(capsys, [str(folder), '--out', str(tmp_path / 'o')],
           f'{folder}: is a directory, not a recording (MCAP file)')


@pytest.mark.parametrize('topic, what', [
    (R.TOPIC_REFERENCE, 'non-finite positions (x_E = nan)'),
    (R.TOPIC_PLATFORM_STATE, 'non-finite position (x_E = nan)'),
    (R.TOPIC_COMMAND, 'non-finite effort (drive_1 = nan)'),
])
def test_a_non_finite_value_is_rejected_by_topic_and_stamp(tmp_path, capsys, topic, what):
    """No "RMS nan": the message is named, nothing is written."""
    p = tmp_path / 'poisoned.mcap'
    t0 = 1_700_000_000 * 10**9
    write_synthetic(p, nan_at=(topic, 7))
    line = _fails(capsys, [str(p), '--out', str(tmp_path / 'o')], 'non-finite')
    assert f'{topic}: message at stamp {t0 + 7 * MS} ns has {what}' in line, line
    assert not (tmp_path / 'o').exists()


def test_a_non_finite_joint_state_is_reported_and_left_out(tmp_path):
    """A feedback with a NaN (the controller node rejects it): its sample takes its command."""
    p = tmp_path / 'glitch.mcap'
    t0 = 1_700_000_000 * 10**9
    ref, pose, u = write_synthetic(p, nan_at=(R.TOPIC_JOINT_STATES, 7))
    r = analysis.load_run(p)
    assert any(f'1 {R.TOPIC_JOINT_STATES} message(s) with a non-finite value (the first at '
               f'stamp {t0 + 7 * MS} ns' in note for note in r.notes), r.notes
    np.testing.assert_array_equal(r.torque, u)  # sample 7: its (unsaturated) command
    assert r.metrics['rms_position_error_m'] == pytest.approx(1e-6, rel=1e-9)


def test_a_platform_state_without_positions_is_rejected(tmp_path, capsys):
    p = tmp_path / 'no_pose.mcap'
    with R.McapRecorder(p) as rec:
        ids = {t: rec.add_channel(t, R.TOPIC_TYPES[t]) for t in R.RUN_TOPICS}
        for k in range(10):
            t = k * MS
            for topic, msg in (
                    (R.TOPIC_REFERENCE, R.reference_msg(t, [0, 0, 0], [0, 0, 0], [0, 0, 0])),
                    (R.TOPIC_PLATFORM_STATE, R.joint_state_msg(t, R.COORDINATE_NAMES)),
                    (R.TOPIC_JOINT_STATES, R.joint_state_msg(t, R.DRIVE_NAMES, np.zeros(4),
                                                             np.zeros(4), np.ones(4)))):
                rec.write(ids[topic], R.encode(R.TOPIC_TYPES[topic], msg), t)
    _fails(capsys, [str(p), '--out', str(tmp_path / 'o')],
           f'{R.TOPIC_PLATFORM_STATE}: message at stamp 0 ns has no position')


def test_missing_topics_are_rejected(tmp_path, capsys):
    p = tmp_path / 'ref_only.mcap'
    with R.McapRecorder(p) as rec:
        cid = rec.add_channel(R.TOPIC_REFERENCE, JT)
        for k in range(10):
            rec.write(cid, R.encode(JT, R.reference_msg(k * MS, [0, 0, 0], [0, 0, 0],
                                                        [0, 0, 0])), k * MS)
    line = _fails(capsys, [str(p), '--out', str(tmp_path / 'o')], 'missing')
    assert R.TOPIC_PLATFORM_STATE in line and R.TOPIC_JOINT_STATES in line


def test_missing_file_is_rejected(tmp_path, capsys):
    _fails(capsys, [str(tmp_path / 'nope.mcap'), '--out', str(tmp_path / 'o')],
           'no such file')


def test_one_bad_file_among_good_ones_fails_before_writing(recorded, tmp_path, capsys):
    bad = tmp_path / 'bad.mcap'
    bad.write_bytes(b'\x89MCAP0\r\n' + struct.pack('<Q', 123))
    good = tmp_path / 'good.mcap'
    shutil.copy(recorded['idc'][1], good)
    _fails(capsys, [str(good), str(bad), '--out', str(tmp_path / 'o')], 'bad.mcap')
    assert not (tmp_path / 'o').exists()


def test_realtime_run_reference_is_interpolated_at_the_state_stamps(sim_results, tmp_path):
    """
    Check that a realtime run's reference is interpolated at the platform-state stamps.

    A realtime run's reference and plant timers are not in step: the analysis
    interpolates the (analytic) reference at the platform-state stamps.
    """
    from redpar_ros.trajectory import Trajectory

    result = sim_results['idc']
    traj = Trajectory.default(dt=result.dt)
    dt_ns = int(round(result.dt * 1e9))
    off_ns = dt_ns // 2 + 37_000                    # reference 0.537 ms after the state
    path = tmp_path / 'realtime.mcap'
    with R.McapRecorder(path) as rec:
        ids = {t: rec.add_channel(t, R.TOPIC_TYPES[t]) for t in R.RUN_TOPICS}
        for k in range(len(result.t)):
            t_ns = k * dt_ns
            y, v, a = traj.sample((t_ns + off_ns) / 1e9)
            rec.write(ids[R.TOPIC_REFERENCE], R.encode(R.TOPIC_TYPES[R.TOPIC_REFERENCE],
                      R.reference_msg(t_ns + off_ns, y, v, a)), t_ns + off_ns)
            for topic, msg in (
                    (R.TOPIC_PLATFORM_STATE, R.joint_state_msg(
                        t_ns, R.COORDINATE_NAMES, result.pose[k], result.velocity[k])),
                    (R.TOPIC_COMMAND, R.joint_state_msg(t_ns, R.DRIVE_NAMES,
                                                        effort=result.command[k])),
                    (R.TOPIC_JOINT_STATES, R.joint_state_msg(
                        t_ns, R.DRIVE_NAMES, result.q[k], result.qdot[k],
                        result.applied[k]))):
                rec.write(ids[topic], R.encode(R.TOPIC_TYPES[topic], msg), t_ns)
    got = analysis.load_run(path)
    assert any('interpolated' in note for note in got.notes)
    # Interpolation leaves the aberration figures unchanged (the sample before the
    # first reference is dropped).
    want = result.metrics['rms_position_error_m']
    assert got.metrics['rms_position_error_m'] == pytest.approx(want, rel=1e-3)
    assert got.metrics['max_position_error_m'] == pytest.approx(
        result.metrics['max_position_error_m'], rel=1e-2)
