"""
Skipped periods and late answers: the gap fallback of ControlLoop (IDC.held_step).

A real-time loop that skips periods holds the last torque over them; the paper's
laws assume one period between two states. Offline runs miss states on purpose
(``SimConfig.stalls``, ``miss_fraction``) and compare the loop with and without
its gap fallback: torques, tracking, and that nothing changes without a gap.
"""

import json

import numpy as np
import pytest
from redpar_ros.controllers import CONTROLLERS, make_controller, ParameterError
from redpar_ros.loop import ControlLoop, GAP_PERIODS
from redpar_ros.model import RobotModel
from redpar_ros.plant import Plant
from redpar_ros.sim import answered_steps, main, run, SimConfig
from redpar_ros.trajectory import Trajectory

MODEL = RobotModel.default()
DT = MODEL.dt_default
LIMIT = float(np.max(MODEL.torque_limit))
#: From step 1500 (accelerating into the lead-in line) for 0.1 s the controller answers
#: every 10th state only: the drives hold each torque for 10 ms.
STALL = ((1500, 100, 10),)


@pytest.fixture(scope='module')
def traj():
    return Trajectory.default(dt=DT)


def near_state(traj, k, seed=0):
    """Return a state (6,) near the reference of sample k, and the window there."""
    w = traj.window(k, 10)
    rng = np.random.default_rng(seed)
    X = np.concatenate([w.y[0] + rng.normal(0, 2e-5, 3), w.ydot[0] + rng.normal(0, 1e-3, 3)])
    return X, w


def test_held_step_is_the_law_for_holds_up_to_one_over_kd(traj):
    """
    Check that held_step is step for short holds and the law with scaled gains beyond.

    Up to T = 1 / max K_D (2.5 ms at Tab. 1's gains) held_step is step, bit for bit;
    for a 10 ms hold it is the law with K_D / 4 and K_P / 16 (a second IDC built so).
    """
    idc = make_controller('idc', MODEL, DT)
    X, w = near_state(traj, 1500)
    for hold in (DT, 2 * DT, 1.0 / 400.0):
        assert np.array_equal(idc.held_step(X, w, hold), idc.step(X, w)), hold
    scaled = make_controller('idc', MODEL, DT, kp=18000.0 / 16, kd=400.0 / 4)
    u = idc.held_step(X, w, 0.010)
    np.testing.assert_allclose(u, scaled.step(X, w), rtol=1e-12, atol=1e-12)
    assert not np.allclose(u, idc.step(X, w), rtol=1e-3)


@pytest.mark.parametrize('strategy', sorted(CONTROLLERS))
def test_a_stall_costs_micrometres_with_the_fallback_and_saturates_without(strategy):
    """
    Check that a stall costs micrometres with the fallback and saturates without.

    0.1 s at a tenth of the rate: without the fallback every law drives the robot at
    the torque limit, 0.5 mm or more off the path (SMC 5 mm, and it does not recover
    in the run); with it, every law stays within 20 um and far from the limit.
    """
    on = run(SimConfig(strategy=strategy, stalls=STALL)).metrics
    off = run(SimConfig(strategy=strategy, stalls=STALL, gap_fallback=False)).metrics
    print(f"\n{strategy}: with the fallback RMS {on['rms_position_error_m'] * 1e6:.2f} um, max "
          f"{on['max_position_error_m'] * 1e6:.2f} um, |u| {on['max_abs_torque_nm']:.2f} N m; "
          f"without RMS {off['rms_position_error_m'] * 1e6:.1f} um, max "
          f"{off['max_position_error_m'] * 1e6:.1f} um, |u| {off['max_abs_torque_nm']:.2f} N m")
    assert on['missed_steps'] == off['missed_steps'] == 90
    assert on['fallback_steps'] == 10 and off['fallback_steps'] == 0
    assert on['max_position_error_m'] < 20e-6
    assert on['rms_position_error_m'] < 5e-6
    assert on['max_abs_torque_nm'] < 0.2 * LIMIT
    assert on['saturated_steps'] == 0
    assert off['max_abs_torque_nm'] == pytest.approx(LIMIT)
    assert off['max_position_error_m'] > 500e-6


@pytest.mark.parametrize('strategy', sorted(CONTROLLERS))
def test_states_missed_at_random_leave_every_law_at_its_accuracy(strategy):
    """
    Check that every law keeps its accuracy with 10 % of the states missed at random.

    10 % of the states missed at random (seeded): with the fallback every law tracks
    within 0.5 um RMS (paper-level); SMC without it tracks at ~0.1 mm (its perturbation
    estimate (26) compares the state with a one-period prediction).
    """
    on = run(SimConfig(strategy=strategy, miss_fraction=0.1)).metrics
    assert 300 < on['missed_steps'] < 400
    assert on['fallback_steps'] > 0.8 * on['missed_steps']  # (two missed in a row: one)
    assert on['rms_position_error_m'] < 0.5e-6, on['rms_position_error_m']
    if strategy == 'smc':
        off = run(SimConfig(strategy=strategy, miss_fraction=0.1, gap_fallback=False)).metrics
        assert off['rms_position_error_m'] > 20e-6, off['rms_position_error_m']


@pytest.mark.parametrize('strategy', sorted(CONTROLLERS))
def test_without_a_gap_the_fallback_changes_nothing(strategy):
    """
    Check that without a gap the fallback changes nothing.

    Every state answered (every offline and lockstep run): the same torques and
    poses, bit for bit, with the fallback on and off, and it never answers.
    """
    on = run(SimConfig(strategy=strategy))
    off = run(SimConfig(strategy=strategy, gap_fallback=False))
    assert on.metrics['fallback_steps'] == 0 and on.metrics['missed_steps'] == 0
    assert np.array_equal(on.command, off.command)
    assert np.array_equal(on.pose, off.pose)
    assert on.answered.all()


def _gpc_through_a_gap(traj):
    """Return a GPC loop stepped at k = 0, 1, 2 and then at k = 5 (3 periods skipped)."""
    loop = ControlLoop(MODEL, DT, 'gpc', initial_pose=traj.initial_pose)
    for k in (0, 1, 2):
        X, w = near_state(traj, 1000 + k, seed=k)
        loop.step(X, w, t=k * DT)
        assert not loop.last_info.get('fallback')
    X5, w5 = near_state(traj, 1005, seed=5)
    return loop, X5, w5, loop.step(X5, w5, t=5 * DT)


def test_the_law_resumes_bumpless_after_the_fallback(traj):
    """
    Check that the law resumes bumpless after the fallback.

    The state of k = 5, after 3 skipped periods, is the fallback's (IDC with the
    gap's gains; last_info says so). k = 6 is GPC again, from the fallback's cycle: with
    the drives reporting another torque than the fallback's (it came late, say), the
    torque a fresh GPC computes after reset(X(5), u applied), as at a switch.
    """
    loop, X5, w5, u5 = _gpc_through_a_gap(traj)
    assert loop.last_info['fallback'] and loop.fallbacks == 1
    np.testing.assert_array_equal(
        u5, make_controller('idc', MODEL, DT).held_step(X5, w5, 3 * DT))
    assert loop.longest_gap == pytest.approx(3 * DT)
    X6, w6 = near_state(traj, 1006, seed=6)
    applied = np.clip(u5, -LIMIT, LIMIT) * 0.9
    u6 = loop.step(X6, w6, u_applied=applied, t=6 * DT)
    assert not loop.last_info.get('fallback') and loop.fallbacks == 1
    fresh = make_controller('gpc', MODEL, DT)
    fresh.reset(X5, applied)
    np.testing.assert_allclose(u6, fresh.step(X6, w6), rtol=1e-12, atol=1e-12)


def test_after_the_fallback_the_law_prepares_its_next_step(traj):
    """
    Check that after the fallback the law prepares its next step.

    Prepared after the fallback's step (its torque in time), GPC resumes there from
    that cycle (Controller.resume: linearised at its state and torque) and prepares:
    the next step, the drives having applied the fallback's torque, is a prepared one,
    the full step's to second order (a fresh GPC reset to the same cycle, full step).
    Without ``law`` (the torque late) nothing is prepared, and the step resumes.
    """
    loop, X5, w5, u5 = _gpc_through_a_gap(traj)
    w6 = traj.window(1006, 10)
    assert loop.prepare(w6, t=6 * DT) is True and loop.prepared_for(w6)
    plant = Plant(MODEL, dt=DT)  # (X(6): the robot one period on from X(5) under u(5))
    plant.reset(X5[:3], X5[3:])
    plant.step(u5)
    X6 = plant.state
    u6 = loop.step(X6, w6, u_applied=u5, t=6 * DT)
    assert loop.last_info['prepared'] and not loop.last_info.get('fallback')
    fresh = make_controller('gpc', MODEL, DT)
    fresh.reset(X5, u5)
    np.testing.assert_allclose(u6, fresh.step(X6, w6), atol=1e-6)   # [N m]
    loop, X5, w5, u5 = _gpc_through_a_gap(traj)
    assert loop.prepare(w6, t=6 * DT, law=False) is False and not loop.prepared_for(w6)
    loop.step(X6, w6, u_applied=u5, t=6 * DT)
    assert not loop.last_info['prepared'] and not loop.last_info.get('fallback')


def test_a_late_step_is_the_fallbacks_and_counted(traj):
    """
    Check that a late step is the fallback's and is counted.

    ``late`` (the torque a period late): the fallback answers, also without a gap;
    with gap_fallback off the law does, and the late step is counted either way.
    """
    for on in (True, False):
        loop = ControlLoop(MODEL, DT, 'smc', initial_pose=traj.initial_pose, gap_fallback=on)
        X, w = near_state(traj, 1000)
        loop.step(X, w, t=0.0, late=True)  # (the first step is the law's: it starts it)
        X, w = near_state(traj, 1001, seed=1)
        loop.step(X, w, t=DT, late=True)
        assert loop.late_steps == 2
        assert bool(loop.last_info.get('fallback')) is on
        assert loop.fallbacks == int(on)


def test_the_fallback_keeps_the_anti_backlash_preload():
    """
    Check that the fallback keeps the anti-backlash preload through a stall.

    Anti-backlash SMC through a stall: the fallback resolves the redundancy as the
    law does, so every drive keeps at least the preload all along.
    """
    m = run(SimConfig(strategy='smc', redundancy='anti_backlash', preload=1.0,
                      stalls=STALL)).metrics
    assert m['fallback_steps'] == 10
    assert min(m['min_abs_torque_nm']) >= 1.0 - 1e-9, m['min_abs_torque_nm']
    assert m['max_position_error_m'] < 20e-6


def test_gap_fallback_is_a_bool():
    with pytest.raises(ParameterError, match='gap_fallback'):
        ControlLoop(MODEL, DT, 'idc', gap_fallback='yes')
    loop = ControlLoop(MODEL, DT, 'idc')
    with pytest.raises(ParameterError, match='gap_fallback'):
        loop.gap_fallback = 1
    assert loop.gap_fallback is True
    loop.gap_fallback = False
    assert loop.gap_fallback is False
    assert GAP_PERIODS == 1.5


def test_answered_steps_are_seeded_and_checked():
    a = answered_steps(SimConfig(miss_fraction=0.2, seed=3), 1000)
    assert np.array_equal(a, answered_steps(SimConfig(miss_fraction=0.2, seed=3), 1000))
    assert not np.array_equal(a, answered_steps(SimConfig(miss_fraction=0.2, seed=4), 1000))
    assert a[0] and 150 < (~a).sum() < 250
    s = answered_steps(SimConfig(stalls=((10, 7, 3),)), 30)
    assert np.flatnonzero(~s).tolist() == [11, 12, 14, 15]
    for bad in ({'miss_fraction': 0.95}, {'miss_fraction': -0.1}, {'miss_fraction': 'x'},
                {'stalls': ((0, 5, 2),)}, {'stalls': ((5, 0, 2),)}, {'stalls': ((5, 5, 0),)},
                {'stalls': ((5, 5),)}, {'stalls': ((5, 5, 2.5),)}):
        with pytest.raises(ParameterError):
            answered_steps(SimConfig(**bad), 100)


def test_redpar_sim_stall_options_and_the_recording(tmp_path, capsys):
    """
    Check the ``redpar-sim --stall`` option, its summary, metrics.json and recording.

    ``redpar-sim --stall``: the summary and metrics.json count the missed states and
    the fallback's answers; the MCAP has a state for every period and a command for
    every state answered (read back by rosbags, an independent reader); a bad --stall
    is an error before the run.
    """
    from rosbags.highlevel import AnyReader
    out = tmp_path / 'run'
    assert main(['--strategy', 'smc', '--stall', '1500:100:10', '--out', str(out)]) == 0
    text = capsys.readouterr().out
    assert '90 states missed, 10 answered by the gap fallback' in text
    m = json.loads((out / 'metrics.json').read_text())
    assert m['missed_steps'] == 90 and m['fallback_steps'] == 10
    with AnyReader([out / 'run.mcap']) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
    assert counts['/redpar/joint_states'] == m['steps']
    assert counts['/redpar/command'] == m['steps'] - 90
    assert main(['--stall', '1:2', '--no-record', '--out', str(tmp_path / 'bad')]) == 2
    assert '--stall takes K:N:EVERY' in capsys.readouterr().err
    assert main(['--miss-fraction', '2', '--no-record', '--out', str(tmp_path / 'bad')]) == 2
    assert 'miss_fraction must be' in capsys.readouterr().err


# ------------------------------------------------- the real-time loop's timing, emulated
#: Every answer 1.1 ms after its state's stamp: after the plant's next tick, so that each
#: is applied a period late (the real-time failure of SMC and GPC on this VM).
LATE = 0.0011


def schedule(n, answer, dt=DT):
    """
    Re-derive the emulation's schedule for a fixed answer time with no fallback.

    The emulation's schedule re-derived here, independently of sim._Timing, for a
    fixed answer time with no fallback: (states answered, the step each one's command
    is applied from).
    """
    free, states, applied_from = 0.0, [], []
    j = 0
    while True:
        start = max(free, j * dt)
        j = int(np.floor(start / dt + 1e-9))
        if j >= n:
            return states, applied_from
        states.append(j)
        free = start + answer
        applied_from.append(max(int(np.floor(free / dt + 1e-9)), j))
        j += 1


@pytest.mark.parametrize('strategy', sorted(CONTROLLERS))
def test_answers_within_the_period_are_lockstep_bit_for_bit(strategy):
    """
    Check that answers within the period are the lockstep run, bit for bit.

    Each answer 0.6 ms after its stamp (in time, the fallback's IDC at 0.3 ms): the
    emulated real-time loop is the lockstep run, bit for bit.
    """
    lock = run(SimConfig(strategy=strategy))
    timed = run(SimConfig(strategy=strategy, answer_times={strategy: (6e-4, 6e-4),
                                                           'idc': (3e-4, 3e-4)}))
    assert np.array_equal(lock.pose, timed.pose) and np.array_equal(lock.applied, timed.applied)
    m = timed.metrics
    assert m['missed_steps'] == m['fallback_steps'] == m['late_commands'] == 0


def test_the_emulated_schedule_is_the_one_derived_by_hand():
    """
    Check the emulated schedule against the one derived by hand.

    Every answer 1.1 ms late, no fallback: the controller skips one state in 11 (it is
    busy when it comes), each command is applied from the period after its state's, and
    the plant holds each from the step it arrived before until the next: against the
    schedule re-derived in this test and the commands the run recorded.
    """
    r = run(SimConfig(strategy='idc', answer_times={'idc': (LATE, LATE)}, gap_fallback=False))
    n = len(r.t)
    states, applied_from = schedule(n, LATE)
    assert np.flatnonzero(r.answered).tolist() == states
    assert r.metrics['missed_steps'] == n - len(states) and n // 12 < n - len(states) < n // 10
    applied = sum(m < n for m in applied_from)  # (the last may come after the run)
    assert r.metrics['late_commands'] == applied              # every one a period late
    assert r.metrics['superseded_commands'] == 0
    held = np.zeros(4)
    expected = np.empty((n, 4))
    by_step = dict(zip(applied_from, states))
    for m in range(n):
        if m in by_step:
            held = r.command[by_step[m]]
        expected[m] = held
    np.testing.assert_array_equal(r.applied, np.clip(expected, -LIMIT, LIMIT))


@pytest.mark.parametrize('strategy', ['smc', 'gpc'])
def test_late_answers_cost_micrometres_with_the_fallback(strategy):
    """
    Check that late answers cost micrometres with the fallback.

    Every answer of the law 1.1 ms late (IDC's in time): without the fallback SMC and GPC
    track 20 um RMS or worse (GPC at the torque limit: its near dead-beat plan applied a
    period late rings); with it, within 1 um RMS and 0.2 x the limit, the active law
    judged late by the node's own estimate (loop.LawTimes) and tried again as it decays.
    (A law always late is then always overtaken: the fallback's answer to the next state
    reaches the drives before the same tick, and the plant applies the newest.)
    """
    times = {strategy: (LATE, LATE), 'idc': (3e-4, 3e-4)}
    on = run(SimConfig(strategy=strategy, answer_times=times)).metrics
    off = run(SimConfig(strategy=strategy, answer_times=times, gap_fallback=False)).metrics
    print(f"{strategy}: {on['rms_position_error_m'] * 1e6:.3f} um RMS with the fallback "
          f"({on['fallback_steps']} of its answers), {off['rms_position_error_m'] * 1e6:.1f} "
          f"um without ({off['max_abs_torque_nm']:.2f} N m)")
    assert off['rms_position_error_m'] > 20e-6
    if strategy == 'gpc':
        assert off['max_abs_torque_nm'] >= LIMIT - 1e-9
    assert on['rms_position_error_m'] < 1e-6 and on['max_abs_torque_nm'] < 0.2 * LIMIT
    assert on['late_steps'] > 0 and on['fallback_steps'] >= on['late_steps']
    assert on['late_commands'] < 10 < on['superseded_commands']
    assert off['late_commands'] > 0.8 * off['steps'] and off['superseded_commands'] == 0


def test_answer_times_are_seeded_and_checked():
    """
    Check that the answer-time draws are seeded and bad answer times refused.

    The draws are the seed's (the same run twice is the same; another seed, another
    run); a bad answer time, or one combined with missed states, stalls or prepare, is
    refused before the run.
    """
    times = {'smc': (6e-4, 1.6e-3)}
    a = run(SimConfig(strategy='smc', answer_times=times, seed=3))
    b = run(SimConfig(strategy='smc', answer_times=times, seed=3))
    c = run(SimConfig(strategy='smc', answer_times=times, seed=4))
    assert np.array_equal(a.pose, b.pose) and np.array_equal(a.answered, b.answered)
    assert not np.array_equal(a.answered, c.answered)
    assert a.metrics['late_commands'] > 0
    for bad in ({'foo': (1e-3, 1e-3)}, {'idc': (1e-3, 5e-4)}, {'idc': (float('nan'),) * 2},
                {'idc': (-1e-3, 1e-3)}, {'idc': (0.5, 1.0)}, {'idc': 1e-3}):
        with pytest.raises(ParameterError):
            run(SimConfig(answer_times=bad))
    for extra in ({'stalls': STALL}, {'miss_fraction': 0.1}, {'prepare': True}):
        with pytest.raises(ParameterError, match='not with'):
            run(SimConfig(answer_times={'idc': (1e-3, 1e-3)}, **extra))


def test_redpar_sim_answer_time_option_and_the_recording(tmp_path, capsys):
    """
    Check the ``redpar-sim --answer-time`` option, its summary and the recording.

    ``redpar-sim --answer-time``: the summary counts the late commands; the MCAP (read
    back by rosbags) has a command for every state answered and the answer times in its
    metadata; a bad option is an error before the run.
    """
    from rosbags.highlevel import AnyReader
    out = tmp_path / 'run'
    assert main(['--strategy', 'smc', '--answer-time', 'smc=1.1', '--answer-time',
                 'idc=0.3:0.3', '--no-gap-fallback', '--out', str(out)]) == 0
    text = capsys.readouterr().out
    m = json.loads((out / 'metrics.json').read_text())
    assert (f"({m['late_commands']} commands applied a period or more late, "
            f"{m['superseded_commands']} overtaken by a newer one)") in text
    assert m['late_commands'] > 0 and m['missed_steps'] > 0
    with AnyReader([out / 'run.mcap']) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
    assert counts['/redpar/joint_states'] == m['steps']
    assert counts['/redpar/command'] == m['steps'] - m['missed_steps']
    from mcap.reader import make_reader
    with open(out / 'run.mcap', 'rb') as fh:
        meta = {r.name: r.metadata for r in make_reader(fh).iter_metadata()}['redpar']
    assert json.loads(meta['answer_times']) == {'idc': [3e-4, 3e-4], 'smc': [1.1e-3, 1.1e-3]}
    assert meta['gap_fallback'] == 'false'
    for bad, why in ((['--answer-time', 'idc'], '--answer-time takes'),
                     (['--answer-time', 'idc=x'], '--answer-time takes'),
                     (['--answer-time', 'idc=2:1'], '0 <= median <= p99'),
                     (['--answer-time', 'idc=1', '--stall', '10:5:2'], 'not with')):
        assert main(bad + ['--no-record', '--out', str(tmp_path / 'bad')]) == 2
        assert why in capsys.readouterr().err
